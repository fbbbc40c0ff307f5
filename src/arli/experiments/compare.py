"""Run several methods on one task and compare them (tables, summary JSON, plots)."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import numpy as np

from arli import checkpoint, presets, train
from arli.envs import registry
from arli.experiments import plots
from arli.rollout import simulate as sim


def machine() -> str:
    """A short description of the machine a result came from."""
    return f"{platform.machine()} {os.cpu_count()} cores, {platform.system()}, jax {jax.__version__} on {jax.default_backend()}"


def stderr(x) -> float:
    """Standard error of the mean over seeds (0 for one seed)."""
    return train._stderr(x)


def base_success_by_delay(cfg: presets.FinetuneConfig, delays, num_episodes: int, seed: int = 0) -> dict:
    """The base policy's success at each d (asynchronous naive, RTC, and synchronous execution)."""
    env = registry.make_env(cfg.env)
    policy, _ = train.load_base_policy(cfg, env)
    out: dict[str, dict[str, float]] = {}
    for d in delays:
        row = {}
        d_rl = min(cfg.timing.d_rl, d)
        for name, mode, rtc in [("async", "async", None), ("rtc", "async", cfg.rtc), ("sync", "sync", None)]:
            timing = dataclasses.replace(cfg.timing, d=d, d_rl=d_rl, mode=mode)
            spec = sim.RolloutSpec(timing=timing, rl_state="naive", rtc=rtc, noise=cfg.noise, b_w=cfg.sac.b_w)
            f = jax.jit(lambda p, k, spec=spec: sim.evaluate(env, spec, p, None, "base", k, num_episodes))
            row[name] = float(f(policy, jax.random.fold_in(jax.random.PRNGKey(seed), d)))
        out[str(d)] = row
    return out


def _exit_with_parent(parent: int) -> None:
    """Worker initializer: end this process when the parent is gone (killed, not just interrupted),
    so that no orphan keeps training; runs resume from their last checkpoint."""
    import threading

    def watch():
        while True:
            time.sleep(2.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _finetune_one(cfg: presets.FinetuneConfig, run_dir: str, resume: bool, progress: bool) -> dict:
    return train.finetune(cfg, run_dir, resume=resume, progress=progress)


def run_methods(
    cfg: presets.FinetuneConfig, methods, out_dir: Path, resume: bool = True, progress: bool = True, workers: int = 1,
    ray_address: str | None = None,
) -> dict:
    """Finetune every method (all seeds batched) under `out_dir/<method>`; returns their summaries.

    With `workers > 1` methods run in that many local processes (one XLA CPU client each); with
    `ray_address` ("auto", "ray://host:port", or "local" for a local Ray) they run as Ray tasks,
    one CPU per method (`out_dir` must then be on a file system the workers share).
    """
    configs = {m: dataclasses.replace(cfg, method=m) for m in methods}
    results = {}

    def report(m):
        f = results[m]["final_success"]
        print(f"  {m:<13} final success {np.mean(f):.3f} ± {stderr(f):.3f}  (base {np.mean(results[m]['base_success']):.3f})", flush=True)

    if ray_address is not None:
        import ray

        ray.init(address=None if ray_address == "local" else ray_address, ignore_reinit_error=True)
        task = ray.remote(num_cpus=1)(_finetune_one)
        refs = {m: task.remote(c, str(Path(out_dir).resolve() / m), resume, False) for m, c in configs.items()}
        for m, ref in refs.items():
            results[m] = ray.get(ref)
            report(m)
        return results
    if workers <= 1:
        for m, c in configs.items():
            results[m] = _finetune_one(c, str(out_dir / m), resume, progress)
            report(m)
        return results
    import concurrent.futures as cf
    import multiprocessing as mp

    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_exit_with_parent,
                                initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(_finetune_one, c, str(out_dir / m), resume, False): m for m, c in configs.items()}
        for fut in cf.as_completed(futures):
            results[futures[fut]] = fut.result()
            report(futures[fut])
    return {m: results[m] for m in methods}


def summarise(benchmark: str, cfg: presets.FinetuneConfig, results: dict, base_by_delay: dict | None) -> dict:
    """The benchmark summary record (schema of results/<benchmark>/summary.json)."""
    methods = {}
    for m, r in results.items():
        methods[m] = {
            "final_success_mean": float(np.mean(r["final_success"])),
            "final_success_stderr": stderr(r["final_success"]),
            "final_success_per_seed": [float(x) for x in r["final_success"]],
            "base_success": float(np.mean(r["base_success"])),
            "train_success_per_seed": [float(x) for x in r.get("train_success", [])],
            "curve": r["curve"],
        }
    return {
        "benchmark": benchmark,
        "command": " ".join(["arli" if i == 0 else a for i, a in enumerate(sys.argv)]),
        "machine": machine(),
        "seeds": list(cfg.seeds),
        "env_steps": cfg.env_steps,
        "d": cfg.timing.d,
        "d_rl": cfg.timing.d_rl,
        "config": json.loads(json.dumps(dataclasses.asdict(dataclasses.replace(cfg, method="*")))),
        "methods": methods,
        "base_success_by_delay": base_by_delay,
    }


def table(summary: dict) -> str:
    """A plain-text comparison table."""
    lines = [f"{'method':<14}{'base':>8}{'final success':>20}", "-" * 42]
    for m, r in summary["methods"].items():
        lines.append(f"{m:<14}{r['base_success']:>8.3f}{r['final_success_mean']:>12.3f} ± {r['final_success_stderr']:.3f}")
    return "\n".join(lines)


def plot(summary: dict, path: Path, title: str) -> None:
    """Success vs environment steps per method (mean over seeds), and base success vs delay."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    has_delay = bool(summary.get("base_success_by_delay"))
    fig, axes = plt.subplots(1, 2 if has_delay else 1, figsize=(11 if has_delay else 6, 4), squeeze=False)
    ax = axes[0, 0]
    for m, r in summary["methods"].items():
        c = np.asarray(r["curve"], float)
        ax.plot(c[:, 0], c[:, 1], label=m, lw=2 if m.startswith("arli") else 1.3)
    plots.style(ax, "environment steps", "success rate",
                f"{title}: d={summary['d']}, d_rl={summary['d_rl']}, {len(summary['seeds'])} seeds")
    if has_delay:
        ax = axes[0, 1]
        delays = sorted(summary["base_success_by_delay"], key=int)
        for k in ("async", "rtc", "sync"):
            ax.plot([int(d) for d in delays], [summary["base_success_by_delay"][d][k] for d in delays], "o-", label=k)
        plots.style(ax, "inference delay d (steps)", "base policy success", "base policy under delay")
    plots.save(fig, path)


def write_summary(summary: dict, out_dir: Path, title: str) -> None:
    """summary.json and summary.png under out_dir (atomic JSON)."""
    checkpoint.write_json(out_dir / "summary.json", summary)
    plot(summary, out_dir / "summary.png", title)
