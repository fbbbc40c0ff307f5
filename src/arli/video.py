"""Videos of evaluation episodes (`arli eval --video`): the host engine's step clock plays a policy
under the run's latency schedule, the env draws each state (`env.frame`: Kinetix's pixel renderer,
Aloha's `top` camera), and the frames go to an animated GIF (Pillow; no video codec needed)."""

from __future__ import annotations

import io
from pathlib import Path

import jax
import numpy as np

from arli.config import ConfigError


def record(env, spec, policy, agent, act_mode: str, key: jax.Array, episodes: int) -> tuple[list[list[np.ndarray]], list[bool]]:
    """Frames of `episodes` episodes (from the reset on) and whether each succeeded."""
    from arli.drivers.host import Engine, cycles
    from arli.loop import host_backend

    if not hasattr(env, "frame"):
        raise ConfigError(f"{type(env).__name__} cannot draw its states (no `frame`); videos need Kinetix or Aloha")
    frames: list[list[np.ndarray]] = [[]]
    successes: list[bool] = []
    for out in cycles(env, Engine(spec, host_backend(policy), agent, act_mode), key,
                      on_step=lambda state: frames[-1].append(np.asarray(env.frame(state)))):
        if out.episode_over:
            successes.append(bool(out.success))
            frames[-1], first = frames[-1][:-1], frames[-1][-1:]  # the reset's frame opens the next episode
            frames.append(first)
            if len(successes) == episodes:
                break
    return frames[:episodes], successes


def write_gif(episodes: list[list[np.ndarray]], path: str | Path, fps: float = 25.0, every: int = 2) -> Path:
    """Every `every`-th frame of the episodes, one after another, as a looping GIF at `fps`."""
    from PIL import Image

    from arli.checkpoint import atomic_write_bytes

    frames = [Image.fromarray(f) for ep in episodes for f in ep[::every]]
    if not frames:
        raise ValueError("no frames to write")
    buf = io.BytesIO()
    frames[0].save(buf, format="GIF", save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0,
                   optimize=True)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def run_videos(run_dir: str | Path, out: str | Path, episodes: int = 2, seed_index: int = 0) -> dict:
    """GIFs of a finetuning run's trained pi_rl (mean noise) at `out` and of its base policy (the
    noise the run starts from) beside it (`<stem>_base.gif`), on the same episodes' keys."""
    from arli import loop, train

    out = Path(out)
    cfg, env, spec, policy, _, _, ts, _ = train.open_run(run_dir)
    agent = jax.tree_util.tree_map(lambda x: x[seed_index], ts.agent)
    key = jax.random.fold_in(jax.random.PRNGKey(cfg.seeds[seed_index]), 0x51DE0)
    result = {}
    for name, mode, path in (("pi_rl", "mean", out), ("base", loop.start_mode(spec), out.with_name(f"{out.stem}_base{out.suffix}"))):
        frames, successes = record(env, spec, policy, agent, mode, key, episodes)
        write_gif(frames, path)  # every 2nd frame at 25 fps: real time at the 50 Hz control rate
        result[name] = {"path": str(path), "successes": successes, "frames": sum(map(len, frames))}
    return result
