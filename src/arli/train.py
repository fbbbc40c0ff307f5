"""Online finetuning of a frozen flow policy with noise-space SAC under simulated latency: the
imperative shell around the loop's pure programs (`arli.loop`).

The loop's per-seed programs are vmapped over runs and jitted once: the seeds of a method, and with
`finetune_batch` several methods of equal shapes (`batch_groups`: e.g. dsrl with dsrl_rtc, whose RTC
guidance is a per-run scale of 0 or 1). `finetune` / `finetune_batch` run them: warm-up, training
blocks, periodic evaluation, metrics JSONL, atomic checkpoints and resume, one run directory per method.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from arli import checkpoint, mdp, presets
from arli.agents import dsrl
from arli.config import ConfigError
from arli.envs import registry
from arli.envs.base import Env, is_host, seen_dim
from arli.loop import (TrainState, block_programs, init_state, sac_config, start_mode,
                       updates_per_cycle)
from arli.mdp import RolloutSpec
from arli.methods import get_method
from arli.metrics import successes_per_hour
from arli.policies import flow


RESUMABLE_CHANGES = ("env_steps", "keep_checkpoints")
"""Config fields a resumed run may change (extending its budget); everything else must match."""


def rollout_spec(cfg: presets.FinetuneConfig, policy_meta: dict | None = None) -> RolloutSpec:
    """The static rollout description of a config's method (`policy_meta`: the base policy's file
    metadata, which holds the varying observation features `rl_obs="varying"` keeps)."""
    return mdp.method_spec(
        cfg.method, cfg.timing, rtc=cfg.rtc, noise=cfg.noise, reward=cfg.reward, gamma=cfg.gamma,
        b_w=sac_config(cfg).b_w, residual_gamma=cfg.residual_gamma,
        rl_features=mdp.rl_features(cfg.rl_obs, policy_meta, cfg.base_policy or cfg.env),
    )


def setup(cfg: presets.FinetuneConfig) -> tuple[Env, RolloutSpec, flow.FlowPolicy]:
    """Environment, rollout spec and frozen base policy of a config."""
    return setup_batch([cfg])[:3]


def base_policy_digest(cfg: presets.FinetuneConfig, policy: Any = None) -> str:
    """SHA-256 of the base policy file a config names (a run must resume on the same weights); for
    a served base (`base_server`), of what the server says it serves (`policy`'s metadata)."""
    import hashlib

    if cfg.base_server:
        meta = policy.metadata.to_dict()
        return hashlib.sha256(json.dumps(meta, sort_keys=True).encode()).hexdigest()
    return hashlib.sha256(registry.base_policy_path(cfg.env, cfg.base_policy).read_bytes()).hexdigest()


def start_noise_description(cfg: presets.FinetuneConfig) -> str:
    """The noise distribution of `start_mode`, in words (recorded beside the base success)."""
    if get_method(cfg.method).residual:
        return f"{cfg.noise.kind} {dsrl.base_noise_name(cfg.noise)}, zero residual"
    n, b_w = cfg.noise, sac_config(cfg).b_w
    clip = f", clipped to +-{n.warmup_clip}" if n.warmup_clip is not None else ""
    return f"{n.kind} N(0, {n.warmup_sigma:g}^2){clip}, clipped to +-{dsrl.SUPPORT_MARGIN} b_w = +-{dsrl.SUPPORT_MARGIN * b_w:g}"


def batch_groups(cfg: presets.FinetuneConfig, methods) -> list[list[str]]:
    """`methods` grouped so that each group can run as one compiled program: their rollouts and
    agents have equal shapes and differ at most in RTC guidance (e.g. dsrl with dsrl_rtc, arli with
    arli_rtc). Order is kept within and across groups."""
    groups: dict[RolloutSpec, list[str]] = {}
    for m in methods:
        c = dataclasses.replace(cfg, method=m, rl_obs="all")
        spec = dataclasses.replace(rollout_spec(c), rtc=None)
        groups.setdefault((spec, sac_config(c)), []).append(m)
    return list(groups.values())


def setup_batch(cfgs) -> tuple[Env, RolloutSpec, flow.FlowPolicy, jax.Array, jax.Array]:
    """Environment, shared rollout spec and base policy of configs that run as one program, and
    per run (each config's seeds, config after config) its seed and RTC scale (1 or 0); a
    ConfigError says what differs when they cannot."""
    cfgs = list(cfgs)
    rest = {json.dumps(dataclasses.asdict(dataclasses.replace(c, method="*")), sort_keys=True, default=str) for c in cfgs}
    if len(rest) > 1:
        raise ConfigError("configs batched into one program must differ only in `method`; run them separately")
    env = registry.make_env(cfgs[0].env, cfgs[0].env_action_noise, cfgs[0].env_dense_reward)
    policy, meta = load_base_policy(cfgs[0], env)
    specs = [dataclasses.replace(rollout_spec(c, meta), noise_dim=base_noise_dim(policy)) for c in cfgs]
    plain = {dataclasses.replace(s, rtc=None) for s in specs}
    if len(plain) > 1 or len({sac_config(c) for c in cfgs}) > 1:
        raise ConfigError(
            f"methods {[c.method for c in cfgs]} have rollouts or agents of different shapes and cannot share "
            "one program; group them with arli.train.batch_groups"
        )
    rtc_cfg = next((s.rtc for s in specs if s.rtc is not None), None)
    spec = dataclasses.replace(plain.pop(), rtc=rtc_cfg)
    seeds = jnp.asarray([seed for c in cfgs for seed in c.seeds], jnp.int32)
    rtc_scale = jnp.asarray([float(s.rtc is not None) for s, c in zip(specs, cfgs) for _ in c.seeds], jnp.float32)
    return env, spec, policy, seeds, rtc_scale


def load_base_policy(cfg: presets.FinetuneConfig, env: Env) -> tuple[Any, dict]:
    """The frozen base policy named by the config, checked against the environment: a flow policy
    from its file, or with `base_server` the served policy (`served_base`)."""
    if cfg.base_server:
        return served_base(cfg, env)
    path = registry.base_policy_path(cfg.env, cfg.base_policy)
    policy, meta = flow.load_policy(path)
    pc = policy.config
    if (pc.obs_dim, pc.action_dim, pc.H) != (seen_dim(env), env.action_dim, cfg.timing.H):
        raise ConfigError(
            f"base policy {path} has obs_dim={pc.obs_dim}, action_dim={pc.action_dim}, H={pc.H} but env "
            f"{cfg.env!r} has obs_dim={seen_dim(env)}, action_dim={env.action_dim} and the config has "
            f"H={cfg.timing.H}; pass a matching --base-policy or set --timing.H {pc.H}"
        )
    return policy, meta


def base_noise_dim(policy: Any) -> int | None:
    """One step of a served base's noise where a backend says it (a VLA's padded `max_action_dim`);
    None for a flow policy, whose noise is its action's."""
    m = getattr(policy, "metadata", None)
    return None if m is None else m.noise_shape[-1]


def served_base(cfg: presets.FinetuneConfig, env: Env) -> tuple[Any, dict]:
    """The base policy behind `cfg.base_server` as the host engine calls it: a feature-map policy (a
    VLA) fed the env's view vectors (`protocol.ViewBackend`), checked against the environment; its
    metadata stands in for a policy file's."""
    from arli.envs.base import view_image_shape
    from arli.policies import remote
    from arli.policies.protocol import as_view

    if not is_host(env):
        raise ConfigError(f"a served base policy runs on the host engine's step clock; {cfg.env!r} is a jitted env, "
                          f"use its host/ form or an image env such as aloha/transfer_cube")
    backend = as_view(remote.connect(cfg.base_server), view_image_shape(env))
    m = backend.metadata
    if (m.obs_shape, m.action_dim, m.H) != ((seen_dim(env),), env.action_dim, cfg.timing.H):
        raise ConfigError(f"{cfg.base_server} serves {m.name!r} with obs {m.obs_shape}, action_dim={m.action_dim}, "
                          f"H={m.H} but env {cfg.env!r} has obs ({seen_dim(env)},), action_dim={env.action_dim} and "
                          f"the config has H={cfg.timing.H}; serve a policy for this env or set --timing.H {m.H}")
    return backend, {"served": m.to_dict(), "server": cfg.base_server}


def finetune(cfg: presets.FinetuneConfig, run_dir: str | Path, resume: bool = False, progress: bool = True) -> dict:
    """Run (or resume) a finetuning run; returns the final summary (also in run_dir/summary.json)."""
    return finetune_batch([cfg], [run_dir], resume=resume, progress=progress)[0]


@dataclasses.dataclass
class _Run:
    """One method's run inside a batch: its config, files, history and rows of the batched state."""

    cfg: presets.FinetuneConfig
    dir: Path
    rows: slice
    history: list = dataclasses.field(default_factory=list)

    @property
    def ckpt(self) -> Path:
        return self.dir / "checkpoint.msgpack"

    @property
    def metrics(self) -> Path:
        return self.dir / "metrics.jsonl"

    def take(self, tree):
        """This run's rows of a batched pytree."""
        return jax.tree_util.tree_map(lambda x: x[self.rows], tree)

    def save(self, ts: TrainState, iteration: int, digest: str) -> None:
        """Checkpoint this run's rows, with only the filled rows of its replay buffers: the rest
        are zeros (`replay.create`) and `load` restores them as such, so a resume is exact."""
        part = self.take(ts)
        rows = int(np.asarray(part.buffer.size).max())
        data = jax.tree_util.tree_map(lambda x: x[:, :rows], part.buffer.data)
        meta = {"iteration": iteration, "base_policy_sha256": digest, "buffer_rows": rows}
        checkpoint.save(self.ckpt, part.replace(buffer=part.buffer.replace(data=data)), meta, config=self.cfg)
        if self.cfg.keep_checkpoints and iteration > 0:  # the actor after each evaluation
            checkpoint.save(checkpoint.kept_checkpoint_path(self.dir, iteration), part.agent.actor,
                            {"iteration": iteration, "env_steps": np.asarray(part.env_steps).tolist()}, config=self.cfg)

    def load(self, template: TrainState) -> tuple[TrainState, dict]:
        """Inverse of `save` into this run's rows of `template`."""
        full = self.take(template)

        def trimmed(meta):
            rows = meta.get("buffer_rows", full.buffer.capacity)
            return full.replace(buffer=full.buffer.replace(data=jax.tree_util.tree_map(lambda x: x[:, :rows], full.buffer.data)))

        part, meta = checkpoint.load(self.ckpt, trimmed, config=self.cfg, may_differ=RESUMABLE_CHANGES, from_meta=True)
        rows = meta.get("buffer_rows", full.buffer.capacity)
        data = jax.tree_util.tree_map(lambda z, x: z.at[:, :rows].set(x), full.buffer.data, part.buffer.data)
        return part.replace(buffer=part.buffer.replace(data=data)), meta


def _open_runs(runs: list[_Run], template: TrainState, resume: bool, digest: str) -> tuple[TrainState, int | None]:
    """Each run's checkpoint (resume) or fresh state, stacked into one batched state, and the
    iteration they stopped at (None: all fresh). Runs of one batch must stop at the same point."""
    parts, done = [], set()
    for r in runs:
        if resume and r.ckpt.exists():
            part, meta = r.load(template)
            if meta.get("base_policy_sha256", digest) != digest:
                now = (f"{r.cfg.base_server} serves now" if r.cfg.base_server else
                       f"{registry.base_policy_path(r.cfg.env, r.cfg.base_policy)} holds now")
                raise ConfigError(f"{r.dir} was trained on another base policy than {now}; pass the original "
                                  "with --base-policy / --base-server or start a new run directory")
            done.add(meta["iteration"])
            r.history = checkpoint.read_jsonl(r.metrics, max_iteration=meta["iteration"])
            if not r.history or r.history[-1].get("iteration") != meta["iteration"]:
                raise ConfigError(
                    f"{r.metrics} lacks the rows up to its checkpoint's iteration {meta['iteration']} (last row: "
                    f"{r.history[-1].get('iteration') if r.history else 'none'}); restore the file or start a new run directory"
                )
        else:
            if resume and r.dir.exists():
                print(f"no checkpoint in {r.dir}; starting a new run")
            elif r.ckpt.exists():
                raise ConfigError(f"{r.dir} already holds a run; pass --resume to continue it or choose another --run-dir")
            part = r.take(template)
            done.add(None)
        parts.append(part)
        r.dir.mkdir(parents=True, exist_ok=True)
        checkpoint.write_json(r.dir / "config.json", checkpoint.config_record(r.cfg))
    if len(done) > 1:
        raise ConfigError(
            f"runs {[str(r.dir) for r in runs]} stopped at different points ({sorted(map(str, done))}) and cannot "
            "continue as one batch; resume them separately (--no-batch-methods)"
        )
    # one fresh buffer per leaf (the training programs donate their state; no two leaves may alias)
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x).copy(), *parts), done.pop()


HOST_PROGRESS_CYCLES = 20
"""Decision cycles a host-engine training block runs between two progress updates (its JAX
counterpart is one compiled scan per evaluation interval)."""


def finetune_batch(cfgs, run_dirs, resume: bool = False, progress: bool = True) -> list[dict]:
    """Finetune several methods of equal shapes (`batch_groups`) and all their seeds in one compiled
    program; each method keeps its own run directory (config, metrics, checkpoint, summary), exactly
    as if it had run alone. Returns the methods' summaries in order."""
    cfgs = list(cfgs)
    cfg = cfgs[0]
    env, spec, policy, seeds, rtc_scale = setup_batch(cfgs)
    S = len(cfg.seeds)
    runs = [_Run(c, Path(d), slice(i * S, (i + 1) * S)) for i, (c, d) in enumerate(zip(cfgs, run_dirs))]
    num_updates = updates_per_cycle(sac_config(cfg).utd, cfg.num_envs * spec.transitions_per_cycle)
    warm_j, train_j, eval_j = block_programs(env, spec, policy, cfg.num_envs, num_updates, cfg.eval_episodes, seeds,
                                             rtc_scale)
    eval_key = lambda i: _eval_keys(seeds, i)
    digest = base_policy_digest(cfg, policy)
    template = jax.vmap(lambda s: init_state(cfg, env, spec, s))(seeds)

    def save(ts, it):
        for r in runs:
            r.save(ts, it, digest)

    ts, done_iters = _open_runs(runs, template, resume, digest)
    t_mark = time.time()
    if done_iters is None:
        done_iters = 0
        warm_cycles = math.ceil(cfg.warmup_transitions / (cfg.num_envs * spec.transitions_per_cycle))
        ts = warm_j(policy, ts, rtc_scale, warm_cycles)
        base = np.asarray(eval_j(policy, ts.agent, eval_key(0), rtc_scale, start_mode(spec)))
        # the base on its own noise (`dsrl.sample_base_noise`) beside it, unless the run starts from that (residual RL)
        normal = base if start_mode(spec) == "base" else np.asarray(eval_j(policy, ts.agent, eval_key(0), rtc_scale, "base"))
        for r in runs:
            b = base[r.rows].tolist()
            first = {"eval/success": b, "eval/base_success": b, "eval/base_success_normal": normal[r.rows].tolist(),
                     "time/wall_s": time.time() - t_mark}
            r.history = [_record(0, r.take(ts), first | ({"eval/success_sampled": b} if cfg.eval_sampled else {}),
                                 control_hz=cfg.control_hz)]
    for r in runs:
        checkpoint.write_jsonl(r.metrics, r.history)
    if done_iters == 0:
        save(ts, 0)  # a checkpoint always matches the last metrics row (the training programs donate `ts`)
    saved_iters = rows_at = done_iters

    L = spec.timing.cycle_length
    warm_steps = math.ceil(cfg.warmup_transitions / (cfg.num_envs * spec.transitions_per_cycle)) * cfg.num_envs * L
    total_iters = math.ceil(max(cfg.env_steps - warm_steps, 0) / (cfg.num_envs * L))
    block = max(1, math.ceil(cfg.eval_every / (cfg.num_envs * L)))
    name = "+".join(c.method for c in cfgs)
    from arli.progress import track

    t0 = time.time()
    with track(f"{name} finetune", total_iters, completed=done_iters, enabled=progress) as bar:
        try:
            while done_iters < total_iters:
                n = min(block, total_iters - done_iters)
                # a host engine's block is a Python loop: run it in pieces, one progress line each
                piece = max(1, min(n, HOST_PROGRESS_CYCLES)) if is_host(env) else n
                for start in range(0, n, piece):
                    ts, metrics = train_j(policy, ts, rtc_scale, min(piece, n - start))
                    if start + piece < n:
                        bar.update(advance=min(piece, n - start))
                done_iters += n
                succ = np.asarray(eval_j(policy, ts.agent, eval_key(done_iters), rtc_scale, "mean"))
                if cfg.eval_sampled:
                    sampled = np.asarray(eval_j(policy, ts.agent, eval_key(done_iters), rtc_scale, "policy"))
                now = time.time()
                for r in runs:
                    m = {k: np.asarray(v)[r.rows].tolist() for k, v in metrics.items()}
                    m["eval/success"] = succ[r.rows].tolist()
                    # wall time of the run so far, summed over the sessions that resumed it (unknown,
                    # and left out, for a run whose earlier rows predate it)
                    if "time/wall_s" in r.history[-1]:
                        m["time/wall_s"] = r.history[-1]["time/wall_s"] + now - t_mark
                    if cfg.eval_sampled:
                        m["eval/success_sampled"] = sampled[r.rows].tolist()
                    rec = _record(done_iters, r.take(ts), m, r.history[-1] if r.history else None, cfg.control_hz)
                    r.history.append(rec)
                    checkpoint.append_jsonl(r.metrics, rec)
                rows_at = done_iters  # every run's row of this block is written; `ts` is its state
                save(ts, done_iters)
                saved_iters = done_iters
                t_mark = now  # the checkpoint's writing counts towards the next row
                bar.update(completed=done_iters, info=f"env steps {float(np.asarray(ts.env_steps).mean()):.0f}, eval/success={succ.mean():.2f}")
        except KeyboardInterrupt:
            # saved only where the state is the one the last metrics rows describe: mid-block it is
            # ahead of them (or donated to the program that was running), and a resume reruns the
            # interrupted block exactly from the last checkpoint, which matches the last row
            if rows_at == done_iters > saved_iters:
                save(ts, done_iters)
                saved_iters = done_iters
            print(f"\ninterrupted: checkpoint at iteration {saved_iters}; continue with --resume")
            raise
    wall = time.time() - t0
    summaries = [_summary(r, [c.method for c in cfgs], digest, wall, num_updates) for r in runs]
    for r, summary in zip(runs, summaries):
        checkpoint.write_json(r.dir / "summary.json", summary)
    return summaries


def _summary(run: _Run, batch: list[str], digest: str, wall_s: float, num_updates: int) -> dict:
    """A run's final summary: last evaluation, base success, curves (summary.json); `wall_s` is the
    run's time over all the sessions that resumed it (`time/wall_s`), `session_wall_s` this session's."""
    h = run.history
    return {
        "method": run.cfg.method,
        "command": checkpoint.command_line(),
        "seeds": list(run.cfg.seeds),
        "env_steps": int(h[-1]["env_steps_mean"]),
        "final_success": h[-1]["eval/success"],
        "base_success": h[0]["eval/base_success"],
        "base_noise": start_noise_description(run.cfg),
        **({"base_success_normal": h[0]["eval/base_success_normal"]} if "eval/base_success_normal" in h[0] else {}),
        "base_policy_sha256": digest,
        "train_success": h[-1]["train/cumulative_episode_success"],
        "successes_per_hour": h[-1].get("train/successes_per_hour"),
        "curve": _curve(h, "eval/success"),
        "train_curve": _curve(h, "train/episode_success"),
        **({"final_success_sampled": h[-1]["eval/success_sampled"], "curve_sampled": _curve(h, "eval/success_sampled")}
           if "eval/success_sampled" in h[-1] else {}),
        "diagnostics": diagnostics(h),
        "batched_with": [m for m in batch if m != run.cfg.method],
        "wall_s": h[-1].get("time/wall_s"),  # None for a run whose metrics predate `time/wall_s`
        "session_wall_s": wall_s,
        "updates": int(h[-1]["iteration"]) * num_updates,  # SAC gradient steps per seed
    }


DIAGNOSTICS = ("actor/temperature", "actor/entropy", "critic/q_mean", "critic/q_ensemble_std", "critic/loss",
               "actor/loss", "actor/w_abs", "actor/w_saturation", "actor/mean_w_abs", "actor/mean_w_saturation")
"""SAC's diagnostics a summary keeps per evaluation point (each the mean over the block's last updates)."""


def diagnostics(history: list[dict]) -> dict[str, list[list[float]]]:
    """Per diagnostic, its [env_steps, mean, stderr] over seeds at each evaluation point that has it."""
    return {k: c for k in DIAGNOSTICS if (c := _curve(history, k))}


def _curve(history: list[dict], key: str) -> list[list[float]]:
    """[env_steps, mean, stderr] over seeds of the metric `key` per row, leaving out rows without
    it and seeds where it is None (`train/episode_success` where no episode ended)."""
    out = []
    for h in history:
        x = [v for v in h.get(key, []) if v is not None]
        if x:
            out.append([h["env_steps_mean"], float(np.mean(x)), _stderr(x)])
    return out


def _stderr(x) -> float:
    x = np.asarray(x, float)
    return float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0


def _successes_per_hour(ts: TrainState, control_hz: float) -> list[float]:
    """Per run, the paper's successes per hour over the last RECENT_EPISODES ended training episodes,
    their durations taken at the control rate `control_hz`."""
    size = np.asarray(ts.recent.size)
    steps, ok = np.asarray(ts.recent.data["steps"]), np.asarray(ts.recent.data["success"])
    return [successes_per_hour(steps[i, :n] / control_hz, ok[i, :n]) for i, n in enumerate(size)]


def _record(iteration: int, ts: TrainState, metrics: dict[str, Any], prev: dict | None = None,
            control_hz: float = 50.0) -> dict[str, Any]:
    """One metrics row per seed; `train/episode_success` is the success rate of the training
    episodes that ended since `prev` (the previous row), None for a seed where none ended;
    `train/successes_per_hour` the paper's throughput over the last 20 ended episodes."""
    steps, episodes, successes = (np.asarray(x) for x in (ts.env_steps, ts.episodes, ts.successes))
    prev_e = np.asarray((prev or {}).get("train/episodes", np.zeros_like(episodes)))
    prev_s = np.asarray((prev or {}).get("train/successes", np.zeros_like(successes)))
    window = episodes - prev_e
    rec = {
        "iteration": iteration,
        "env_steps": steps.tolist(),
        "env_steps_mean": float(steps.mean()),
        "train/transitions": np.asarray(ts.transitions).tolist(),
        "train/episodes": episodes.tolist(),
        "train/successes": successes.tolist(),
        "train/cumulative_episode_success": (successes / np.maximum(episodes, 1)).tolist(),
        "train/episode_success": [float(x) if w > 0 else None for x, w in zip((successes - prev_s) / np.maximum(window, 1), window)],
        "train/successes_per_hour": _successes_per_hour(ts, control_hz),
    }
    rec.update(metrics)
    return json.loads(json.dumps(rec, default=float))


def _eval_keys(seeds: jax.Array, iteration: int) -> jax.Array:
    """The evaluation keys of a run's evaluation after `iteration` training iterations, per seed."""
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(s), 99), iteration))(seeds)


def load_run_state(run_dir: str | Path, cfg: presets.FinetuneConfig, template: TrainState) -> tuple[TrainState, dict]:
    """A run directory's checkpointed state (all its seeds) in the shape of `template`, and its meta."""
    return _Run(cfg, Path(run_dir), slice(0, len(cfg.seeds))).load(template)


def run_config(run_dir: str | Path) -> presets.FinetuneConfig:
    """The config a finetuning run directory was trained with (its config.json)."""
    cfg_path = Path(run_dir) / "config.json"
    if not cfg_path.exists():
        raise FileNotFoundError(f"{run_dir} has no config.json; is it a finetuning run directory?")
    return presets.config_from_dict(json.loads(cfg_path.read_text())["config"])


def open_run(run_dir: str | Path):
    """A finetuning run's config, env, rollout spec, base policy, seeds, RTC scales and checkpointed
    state (all seeds) with its meta."""
    cfg = run_config(run_dir)
    env, spec, policy, seeds, rtc_scale = setup_batch([cfg])
    template = jax.vmap(lambda s: init_state(cfg, env, spec, s))(seeds)
    ts, meta = load_run_state(run_dir, cfg, template)
    return cfg, env, spec, policy, seeds, rtc_scale, ts, meta


def evaluate_run(run_dir: str | Path, episodes: int, reproduce: bool = False) -> dict:
    """Evaluate a saved run's pi_rl (mean and sampled noise) and its base policy on `episodes` fresh
    episodes per seed. `reproduce`: with the run's own keys and episode count of its last
    evaluation, which then gives exactly the numbers of the last metrics row."""
    run_dir = Path(run_dir)
    cfg, env, spec, policy, seeds, rtc_scale, ts, meta = open_run(run_dir)
    if reproduce:
        episodes = cfg.eval_episodes
        keys = _eval_keys(seeds, meta["iteration"])
    else:
        keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), 12345))(seeds)
    _, _, eval_j = block_programs(env, spec, policy, cfg.num_envs, 1, episodes, seeds, rtc_scale)
    trained = np.asarray(eval_j(policy, ts.agent, keys, rtc_scale, "mean"))
    sampled = np.asarray(eval_j(policy, ts.agent, keys, rtc_scale, "policy"))
    base = np.asarray(eval_j(policy, ts.agent, keys, rtc_scale, start_mode(spec)))
    return {
        "run_dir": str(run_dir), "method": cfg.method, "iteration": meta["iteration"], "episodes": episodes,
        "env_steps": np.asarray(ts.env_steps).tolist(), "eval/success": trained.tolist(),
        "eval/success_sampled": sampled.tolist(), "eval/base_success": base.tolist(),
    }
