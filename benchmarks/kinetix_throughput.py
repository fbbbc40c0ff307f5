"""Throughput of the finetuning loop on a Kinetix level, next to the raw environment and the FLOP limit.

    python benchmarks/kinetix_throughput.py [--level l/mjc_swimmer] [--presets cpu_kinetix paper_kinetix]

Writes results/kinetix/throughput.json. Per preset: environment steps/s and SAC gradient updates/s
of the jitted training block (rollout + updates, all seeds and the --methods batched), compile excluded, and
a second figure with the preset's evaluations and checkpoint writes counted in; the raw
`scan(vmap(step))` throughput of the same level in the same run; XLA's FLOP count of one update
and the matmul FLOP/s this CPU reaches, giving the update rate a pure-FLOP bound would allow.
The base policy is the level's shipped one unless --base-policy names another; its file also
carries the varying observation features the CPU preset keeps for pi_rl. `--processes 1 2` also
measures two pinned single-core processes running at once (how the local sweep runs the matrix on
two cores) and adds their rates; the FLOP limit is always that of the whole CPU.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from arli import checkpoint, loop, presets, train
from arli.agents import sac
from arli.envs import registry
from arli.checkpoint import machine


def timed(fn, *args, repeats=3):
    out = fn(*args)
    jax.block_until_ready(out)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn(*args)
        jax.block_until_ready(out)
        best = min(best, time.perf_counter() - t)
    return best, out


def raw_env_throughput(env, num_envs=256, num_steps=64) -> float:
    """Env steps/s of scan(vmap(step)) with random actions (one device)."""

    def run(key):
        states, obs = jax.vmap(env.reset)(jax.random.split(key, num_envs))

        def body(s, k):
            a = jax.random.uniform(k, (num_envs, env.action_dim), minval=-1, maxval=1)
            s, *_ = jax.vmap(env.step)(s, a, jax.random.split(k, num_envs))
            return s, None

        return jax.lax.scan(body, states, jax.random.split(key, num_steps))[0]

    dt, _ = timed(jax.jit(run), jax.random.PRNGKey(0))
    return num_envs * num_steps / dt


def matmul_flops_per_s(n=1024) -> float:
    """Achieved float32 matmul FLOP/s on this CPU (a practical peak)."""
    a = jnp.ones((n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    dt, _ = timed(f, a, repeats=5)
    return 2 * n**3 / dt


def update_flops(cfg, obs_dim, w_dim) -> float:
    agent = sac.create(jax.random.PRNGKey(0), cfg.sac, obs_dim, w_dim)
    batch = dict(
        obs=jnp.zeros((cfg.sac.batch_size, obs_dim)), actions=jnp.zeros((cfg.sac.batch_size, w_dim)),
        rewards=jnp.zeros(cfg.sac.batch_size), masks=jnp.ones(cfg.sac.batch_size),
        discounts=jnp.ones(cfg.sac.batch_size), next_obs=jnp.zeros((cfg.sac.batch_size, obs_dim)),
    )
    cost = sac.update.lower(agent, batch, jax.random.PRNGKey(1)).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost["flops"])


def loop_throughput(cfg, methods, iters: int, repeats: int = 2, before_timing=lambda: None) -> dict:
    """The training block of `methods` (equal shapes, one program) x the preset's seeds, and the
    same with the preset's evaluations (mean and, with eval_sampled, sampled noise over
    eval_episodes, every eval_every env steps) and checkpoint writes counted in."""
    cfgs = [dataclasses.replace(cfg, method=m) for m in methods]
    env, spec, policy, seeds, rtc = train.setup_batch(cfgs)
    num_updates = cfg.sac.utd * cfg.num_envs
    warm_j, train_j, eval_j = loop.jitted_programs(env, spec, num_updates, cfg.eval_episodes)
    ts = jax.vmap(lambda s: loop.init_state(cfg, env, spec, s))(seeds)
    ts = jax.tree_util.tree_map(lambda x: x.copy(), ts)
    ts = warm_j(policy, ts, rtc, cfg.warmup_transitions // cfg.num_envs)  # the buffer a run starts training from
    t = time.perf_counter()
    ts, _ = train_j(policy, ts, rtc, iters)
    jax.block_until_ready(ts)
    compile_s = time.perf_counter() - t
    before_timing()
    best = float("inf")
    for _ in range(repeats):  # the state is donated: each call continues from the last
        t = time.perf_counter()
        ts, _ = train_j(policy, ts, rtc, iters)
        jax.block_until_ready(ts)
        best = min(best, time.perf_counter() - t)
    runs = len(seeds)
    steps = iters * cfg.num_envs * spec.timing.cycle_length * runs
    modes = ["mean"] + (["policy"] if cfg.eval_sampled else [])
    eval_s = 0.0
    for mode in modes:
        keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), 7))(seeds)
        jax.block_until_ready(eval_j(policy, ts.agent, keys, rtc, mode))  # compile
        t = time.perf_counter()
        jax.block_until_ready(eval_j(policy, ts.agent, keys, rtc, mode))
        eval_s += time.perf_counter() - t
    import tempfile

    capacity = cfg.buffer_capacity  # (the vmapped buffer's leading axis is the runs')

    def save_time(rows):  # a checkpoint of runs whose buffers hold `rows` rows each
        with tempfile.TemporaryDirectory() as tmp:
            run = train._Run(cfgs[0], Path(tmp), slice(0, len(cfg.seeds)))
            full = ts.replace(buffer=ts.buffer.replace(size=jnp.full_like(ts.buffer.size, rows)))
            t = time.perf_counter()
            run.save(full, 0, "")
            return time.perf_counter() - t

    mid_rows = min(capacity, cfg.env_steps // spec.timing.cycle_length // 2)  # the fill halfway through a run
    save_s, save_full_s = save_time(mid_rows), save_time(capacity)
    per_eval = (eval_s + save_s * len(methods))  # one evaluation pair and each method's checkpoint
    block_steps_per_s = steps / best
    evals_per_step = 1.0 / (cfg.eval_every * runs)  # evaluations per env step of all runs
    with_eval = 1.0 / (1.0 / block_steps_per_s + per_eval * evals_per_step)
    return {
        "methods": list(methods), "runs": runs, "num_envs": cfg.num_envs, "utd": cfg.sac.utd, "num_critics": cfg.sac.num_critics,
        "rl_obs": cfg.rl_obs, "iterations_timed": iters, "first_call_s": compile_s,
        "env_steps_per_s": block_steps_per_s, "updates_per_s": iters * num_updates * runs / best,
        "eval_s": eval_s, "eval_modes": modes, "eval_episodes": cfg.eval_episodes, "eval_every": cfg.eval_every,
        "checkpoint_s": save_s, "checkpoint_rows": mid_rows, "checkpoint_full_capacity_s": save_full_s,
        "env_steps_per_s_with_eval": with_eval,
        "obs_dim": spec.rl_state_dim(env.obs_dim, env.action_dim), "w_dim": spec.w_dim(env.action_dim),
    }


def barrier(folder: Path, n: int, i: int) -> None:
    """Wait until all `n` worker processes have compiled, so that their timed blocks overlap."""
    (folder / f"ready{i}").touch()
    while len(list(folder.glob("ready*"))) < n:
        time.sleep(0.05)


def processes_throughput(args, preset: str, n: int) -> dict:
    """The loop of `preset` in `n` processes at once, process i pinned to core i (one XLA CPU client
    of one thread each, as the local sweep runs the matrix); their rates add up."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, __file__, "--level", args.level, "--presets", preset, "--methods", *args.methods,
               "--iters", str(args.iters), "--buffer-capacity", str(args.buffer_capacity)]
        cmd += ["--base-policy", args.base_policy] if args.base_policy else []
        procs = [subprocess.Popen(["taskset", "-c", str(i % os.cpu_count()), *cmd, "--worker", f"{tmp}:{i}:{n}"])
                 for i in range(n)]
        if any(proc.wait() for proc in procs):
            raise SystemExit("a worker process failed")
        parts = [json.loads((Path(tmp) / f"result{i}.json").read_text()) for i in range(n)]
    total = dict(parts[0], processes=n, runs=sum(r["runs"] for r in parts), per_process=parts)
    for k in ("env_steps_per_s", "updates_per_s", "env_steps_per_s_with_eval"):
        total[k] = sum(r[k] for r in parts)
    return total


def previous_figures(path: Path) -> dict:
    """The figures an earlier version of the loop reached, kept beside the new ones: the `before` record of
    `path` if it has one, else its presets' headline rates."""
    if not path.exists():
        return {}
    old = json.loads(path.read_text())
    if "before" in old:
        return old["before"]
    keys = ("env_steps_per_s", "updates_per_s", "updates_vs_flop_limit", "env_steps_vs_raw_env", "seeds", "num_envs")
    return {"command": old.get("command"), "machine": old.get("machine"), "raw_env_steps_per_s": old.get("raw_env_steps_per_s"),
            "presets": {n: {k: r[k] for k in keys if k in r} for n, r in old.get("presets", {}).items()}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--level", default="l/mjc_swimmer")
    p.add_argument("--presets", nargs="+", default=["cpu_kinetix", "paper_kinetix"])
    p.add_argument("--methods", nargs="+", default=["arli"],
                   help="methods of equal shapes measured as one program (e.g. arli arli_rtc)")
    p.add_argument("--iters", type=int, default=4)
    p.add_argument("--base-policy", default=None)
    p.add_argument("--out", default="results/kinetix/throughput.json")
    p.add_argument("--buffer-capacity", type=int, default=100_000,
                   help="replay capacity for the measurement (the paper preset's 1M rows of 1382-dim states "
                        "need ~11 GB; capacity does not change the per-step work)")
    p.add_argument("--processes", type=int, nargs="+", default=[1],
                   help="process counts to measure (e.g. 1 2): the loop runs in that many processes at once, each "
                        "pinned to one core, and their rates add up; the last count is the headline figure")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # DIR:INDEX:COUNT, a process of --processes
    args = p.parse_args()
    if args.worker:
        folder, i, n = args.worker.split(":")
        cfg = dataclasses.replace(presets.get_preset(args.presets[0]), env=f"kinetix/{args.level}",
                                  buffer_capacity=args.buffer_capacity, base_policy=args.base_policy)
        r = loop_throughput(cfg, args.methods, args.iters, before_timing=lambda: barrier(Path(folder), int(n), int(i)))
        checkpoint.write_json(Path(folder) / f"result{i}.json", r)
        return
    env_name = f"kinetix/{args.level}"
    before = previous_figures(Path(args.out))
    raw = raw_env_throughput(registry.make_env(env_name))
    peak = matmul_flops_per_s()
    out = {"benchmark": "kinetix_throughput", "command": "python " + " ".join(sys.argv), "machine": machine(),
           "level": args.level, "methods": args.methods, "buffer_capacity": args.buffer_capacity, "raw_env_steps_per_s": raw, "matmul_flops_per_s": peak, "presets": {}}
    if before:
        out["before"] = before
    for name in args.presets:
        cfg = dataclasses.replace(presets.get_preset(name), env=env_name,
                                  buffer_capacity=args.buffer_capacity, base_policy=args.base_policy)
        by_processes = {}
        for n in args.processes:
            r = processes_throughput(args, name, n) if n > 1 else loop_throughput(cfg, args.methods, args.iters)
            flops = update_flops(cfg, r["obs_dim"], r["w_dim"])
            r["update_flops"] = flops
            r["flop_limit_updates_per_s"] = peak / flops
            r["updates_vs_flop_limit"] = r["updates_per_s"] / r["flop_limit_updates_per_s"]
            r["env_steps_vs_raw_env"] = r["env_steps_per_s"] / raw
            by_processes[str(n)] = r
        r = dict(by_processes[str(args.processes[-1])])  # the headline: the last --processes count
        if len(by_processes) > 1:
            r["by_processes"] = by_processes
        out["presets"][name] = r
        print(name, {k: round(v, 3) if isinstance(v, float) else v for k, v in r.items()}, flush=True)
        checkpoint.write_json(Path(args.out), out)  # after every preset: a cut-short run keeps its results
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
