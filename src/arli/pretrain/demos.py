"""Demonstrations -> a behaviour-cloning dataset of (observation, action chunk) pairs.

The one chunker of the project: Kinetix expert demonstrations (below) and the toy task's scripted
ones (`arli.pretrain.toy`) are cut by `build_dataset`.

The RTC Kinetix pipeline (docs/design.md section 4): roll the RL expert's deterministic (mean) action in
many vmapped envs with Gaussian action noise 0.1 in the env (`KinetixConfig(action_noise=0.1)`),
and regress chunks of the expert's own (clean) actions: the chunk at step t holds the actions the
expert chose at t..t+H-1 in the same episode.

Episode ends (`DemoConfig.pad`):
- `pad=True` (default): every step of an episode starts a chunk; positions past the episode's last
  step hold `env.hold_action` (zeros for Kinetix) and are marked False in `mask`, which BC uses to
  leave them out of its loss (`arli.policies.flow.bc_loss`). States right before goal contact stay
  in the dataset and are trained on their real actions only.
- `pad=False`: windows that cross an episode end are dropped (`mask` is all True).
Windows that run past the end of the rollout while their episode is still going are always
dropped; with `successful_only=True` only episodes that ended in success within the rollout are
kept (an unfinished episode has no outcome yet).

    python -m arli.pretrain.demos --expert runs/experts/mjc_swimmer.msgpack --out runs/demos/mjc_swimmer.npz
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arli.checkpoint import atomic_write_bytes

FORMAT = "arli-demos"


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """How many expert steps to roll and how to cut them into chunks."""

    num_envs: int = 256
    """Parallel (vmapped) envs."""
    num_steps: int = 1024
    """Steps per env (num_envs * num_steps transitions; 256 x 4096 ~ RTC's 1M per level, ~2.8 GB of obs)."""
    H: int = 8
    """Chunk length."""
    action_noise: float = 0.0
    """Extra Gaussian noise on the executed action (labels stay the clean expert action). The RTC
    pipeline instead puts 0.1 in the env (`KinetixConfig.action_noise`), with the same effect."""
    successful_only: bool = True
    """Keep only episodes that ended in success within the rollout."""
    pad: bool = True
    """Pad chunks past an episode's end with the hold action (True) or drop such windows (False)."""

    def __post_init__(self):
        if self.H < 1 or self.num_envs < 1 or self.num_steps < self.H:
            raise ValueError(f"DemoConfig: need H >= 1, num_envs >= 1, num_steps >= H; got {self}")


def rollout_expert(env, expert, num_envs: int, num_steps: int, seed: int, action_noise: float = 0.0) -> dict:
    """Time-major numpy rollout of `expert.mean_action` with auto-reset: obs [T, N, O], actions
    [T, N, A] (the clean clipped expert action), done / success [T, N] (done[t] ends the episode
    after action t). An env with `current_obs(state)` (`arli.envs.delayed.DelayedObs`) shows the
    expert a delayed view, and the undelayed s_t is what is recorded."""
    low, high = float(getattr(env, "action_low", -1.0)), float(getattr(env, "action_high", 1.0))

    @jax.jit
    def run(expert, key):
        k0, key = jax.random.split(key)
        state, obs = jax.vmap(env.reset)(jax.random.split(k0, num_envs))

        def body(c, k):
            state, obs = c
            kn, ks, kr = jax.random.split(k, 3)
            a = expert.mean_action(obs, low, high)  # [N, A]
            executed = a + action_noise * jax.random.normal(kn, a.shape) if action_noise > 0 else a
            s2, o2, _, done, info = jax.vmap(env.step)(state, executed, jax.random.split(ks, num_envs))
            r_state, r_obs = jax.vmap(env.reset)(jax.random.split(kr, num_envs))
            sel = lambda x, y: jax.vmap(jnp.where)(done, x, y)
            recorded = jax.vmap(env.current_obs)(state) if hasattr(env, "current_obs") else obs
            state = jax.tree_util.tree_map(sel, r_state, s2)
            return (state, sel(r_obs, o2)), (recorded, a, done, info["success"])

        _, out = jax.lax.scan(body, (state, obs), jax.random.split(key, num_steps))
        return out

    obs, actions, done, success = jax.device_get(run(expert, jax.random.PRNGKey(seed)))
    return {"obs": np.asarray(obs), "actions": np.asarray(actions), "done": np.asarray(done),
            "success": np.asarray(success)}


def chunk_indices(done: np.ndarray, success: np.ndarray, H: int, pad: bool, successful_only: bool):
    """Which (t, n) start a chunk -> (t [M], n [M], src [M, H] action time index, mask [M, H], episode [M]).

    done, success [T, N] time-major. `src[m, k]` is the step whose action fills chunk position k
    (clamped to the episode's last step where `mask` is False). `episode` is a unique id per
    (env, episode) for splitting by episode.
    """
    T, N = done.shape
    end = np.empty((T, N), np.int64)  # end[t, n]: last step of the episode of (t, n); T if not finished
    nxt = np.full(N, T, np.int64)
    for t in range(T - 1, -1, -1):
        nxt = np.where(done[t], t, nxt)
        end[t] = nxt
    finished = end < T
    t_grid = np.broadcast_to(np.arange(T)[:, None], (T, N))
    last = t_grid + H - 1  # last step a full window needs
    if pad:
        keep = finished | (last <= T - 1)
    else:
        keep = (last <= end) & (last <= T - 1)
    if successful_only:
        ep_success = np.zeros((T, N), bool)
        ep_success[finished] = success[end[finished], np.nonzero(finished)[1]]
        keep &= ep_success
    ep_index = np.concatenate([np.zeros((1, N), np.int64), np.cumsum(done, 0)[:-1]], 0)  # [T, N]
    episode = np.arange(N)[None, :] * (T + 1) + ep_index
    t_idx, n_idx = np.nonzero(keep)
    order = np.lexsort((t_idx, n_idx))  # env-major, then time: episodes are contiguous
    t_idx, n_idx = t_idx[order], n_idx[order]
    pos = t_idx[:, None] + np.arange(H)[None, :]  # [M, H]
    mask = pos <= end[t_idx, n_idx][:, None]
    src = np.minimum(pos, np.minimum(end[t_idx, n_idx], T - 1)[:, None])
    return t_idx, n_idx, src, mask, episode[t_idx, n_idx]


def build_dataset(traj: dict, H: int, hold: np.ndarray, pad: bool = True, successful_only: bool = True) -> dict:
    """Time-major rollout (`rollout_expert`) -> {obs [M, O], actions [M, H, A], mask [M, H], episode [M]}."""
    t, n, src, mask, episode = chunk_indices(traj["done"], traj["success"], H, pad, successful_only)
    return {"obs": traj["obs"][t, n].astype(np.float32), "actions": gather_chunks(traj["actions"], n, src, mask, hold),
            "mask": mask, "episode": episode}


def gather_chunks(actions: np.ndarray, n: np.ndarray, src: np.ndarray, mask: np.ndarray, hold: np.ndarray) -> np.ndarray:
    """Chunks [M, H, A] from time-major actions [T, N, A] at `chunk_indices`' (n, src), `hold` where not `mask`."""
    chunks = actions[src, n[:, None]]
    return np.where(mask[..., None], chunks, np.asarray(hold, chunks.dtype)[None, None, :]).astype(np.float32)


def collect_demos(env, expert, config: DemoConfig = DemoConfig(), seed: int = 0) -> tuple[dict, dict]:
    """Roll the expert and cut the chunk dataset -> (dataset, stats incl. the expert's success rate)."""
    traj = rollout_expert(env, expert, config.num_envs, config.num_steps, seed, config.action_noise)
    hold = np.asarray(env.hold_action(env.reset(jax.random.PRNGKey(0))[0]), np.float32)
    data = build_dataset(traj, config.H, hold, config.pad, config.successful_only)
    done, success = traj["done"], traj["success"]
    episodes = int(done.sum())
    stats = {
        "episodes": episodes,
        "successes": int((done & success).sum()),
        "expert_success_rate": float((done & success).sum() / episodes) if episodes else float("nan"),
        "mean_episode_length": float(done.size / max(episodes, 1)),
        "transitions": int(done.size),
        "dataset_size": int(data["obs"].shape[0]),
        "H": config.H,
        "config": dataclasses.asdict(config),
        "seed": seed,
    }
    return data, stats


def save_demos(path: str | os.PathLike, data: dict, stats: dict) -> None:
    """Write the dataset and its stats (JSON in `meta`) to one `.npz`, atomically (tmp + os.replace)."""
    buf = io.BytesIO()
    np.savez(buf, **data, meta=np.array(json.dumps({"format": FORMAT, **stats})))
    atomic_write_bytes(path, buf.getvalue())


def load_demos(path: str | os.PathLike) -> tuple[dict, dict]:
    """Inverse of `save_demos` -> (dataset arrays, stats)."""
    with np.load(path, allow_pickle=False) as f:
        data = {k: f[k] for k in f.files if k != "meta"}
        stats = json.loads(str(f["meta"]))
    if stats.get("format") != FORMAT:
        raise ValueError(f"{path!r} is not an {FORMAT} file (written by save_demos)")
    return data, stats


@dataclasses.dataclass(frozen=True)
class DemoArgs:
    """Roll a saved PPO expert on its Kinetix level and save a BC chunk dataset."""

    expert: str
    """The expert file written by `python -m arli.pretrain.ppo`."""
    out: str
    """Where to write the dataset (.npz)."""
    level: str | None = None
    """Level to roll on; None: the expert's own level (from its file)."""
    env_action_noise: float = 0.1
    """Gaussian action noise inside the env (RTC pipeline: 0.1)."""
    demos: DemoConfig = DemoConfig()
    """Rollout and chunking."""
    seed: int = 0
    """Seed of the rollout keys."""


def _main() -> None:
    import tyro

    from arli.envs.kinetix import KinetixConfig, make_kinetix
    from arli.pretrain.ppo import load_expert

    args = tyro.cli(DemoArgs)
    expert, _, meta = load_expert(args.expert)
    saved_env: dict[str, Any] = meta.get("env", {})
    level = args.level or saved_env.get("level")
    if level is None:
        raise ValueError(f"{args.expert!r} records no level; pass --level")
    env = make_kinetix(KinetixConfig(level=level, dense_reward=False, action_noise=args.env_action_noise,
                                     max_steps=int(saved_env.get("max_steps", 256))))
    data, stats = collect_demos(env, expert, args.demos, args.seed)
    if stats["dataset_size"] == 0:
        raise SystemExit(
            f"no demonstrations kept: the expert solved {stats['successes']} of {stats['episodes']} episodes "
            "(successful_only is on); train the expert longer or pass --demos.no-successful-only"
        )
    stats |= {"level": level, "env_action_noise": args.env_action_noise, "expert": os.path.abspath(args.expert)}
    save_demos(args.out, data, stats)
    print(json.dumps({k: v for k, v in stats.items() if k != "config"}, indent=2))


if __name__ == "__main__":
    _main()


def varying_features(obs: np.ndarray) -> list[int]:
    """Indices of the observation features that take more than one value in `obs` [N, O].

    A fixed level's symbolic observation holds many entries that never change (padding slots,
    static geometry); the CPU presets drop them from pi_rl's input (docs/design.md section 9).
    """
    obs = np.asarray(obs)
    return np.nonzero((obs != obs[:1]).any(axis=0))[0].tolist()
