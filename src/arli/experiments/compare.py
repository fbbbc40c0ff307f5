"""Run several methods on one task and compare them (tables, summary JSON, plots)."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path

import jax
import numpy as np

from arli import checkpoint, loop, mdp, presets, procs, train
from arli.envs import registry
from arli.experiments import plots


def stderr(x) -> float:
    """Standard error of the mean over seeds (0 for one seed)."""
    return train._stderr(x)


def base_success_by_delay(cfg: presets.FinetuneConfig, delays, num_episodes: int, seed: int = 0,
                          act_mode: mdp.ActMode = "warmup", executions=("async", "rtc", "sync")) -> dict:
    """The base policy's success at each d (asynchronous naive, RTC, and synchronous execution, or
    those of `executions`), under the config's env action noise, noise parametrisation and
    first-chunk rule. `act_mode` "warmup" (default) draws the noise as a finetuning run's warm-up
    does (`loop.start_mode`, the conditions finetuning starts from); "base" draws N(0, base_sigma^2 I)."""
    env = registry.make_env(cfg.env, cfg.env_action_noise, cfg.env_dense_reward)
    policy, _ = train.load_base_policy(cfg, env)
    noise_dim = train.base_noise_dim(policy)
    out: dict[str, dict[str, float]] = {}
    for d in delays:
        row = {}
        d_rl = min(cfg.timing.d_rl, d)
        for name, mode, rtc in [("async", "async", None), ("rtc", "async", cfg.rtc), ("sync", "sync", None)]:
            if name not in executions:
                continue
            timing = dataclasses.replace(cfg.timing, d=d, d_rl=d_rl, mode=mode)
            spec = mdp.RolloutSpec(timing=timing, rl_state="naive", rtc=rtc, noise=cfg.noise, b_w=cfg.sac.b_w,
                                   noise_dim=noise_dim)
            key = jax.random.fold_in(jax.random.PRNGKey(seed), d)
            row[name] = loop.evaluate_base(env, spec, policy, key, num_episodes, act_mode)
        out[str(d)] = row
    return out


def _exit_with_parent(parent: int, counter=None, cores: tuple[int, ...] = ()) -> None:
    """Worker initializer: end this process when the parent is gone (killed, not just interrupted),
    so that no orphan keeps training; runs resume from their last checkpoint. With `cores`, the
    i-th worker to start is pinned to `cores[i % len(cores)]`, before its XLA client exists: one
    single-core program per core runs a CPU's small GEMMs better than one program on two threads
    (results/kinetix/throughput.json)."""
    os.environ["ARLI_PROGRESS_PLAIN"] = "1"  # progress lines, not rich bars drawn over each other
    if cores and counter is not None:
        with counter.get_lock():
            i = counter.value
            counter.value += 1
        os.sched_setaffinity(0, {cores[i % len(cores)]})
    procs.exit_with_parent(parent)


def _finetune_group(cfgs, run_dirs, resume: bool, progress: bool) -> list[dict]:
    return train.finetune_batch(cfgs, run_dirs, resume=resume, progress=progress)


def run_methods(
    cfg: presets.FinetuneConfig, methods, out_dir: Path, resume: bool = True, progress: bool = True, workers: int = 1,
    ray_address: str | None = None, batch_methods: bool | None = None, pin_cores: bool = True,
) -> dict:
    """Finetune every method (all seeds batched) under `out_dir/<method>`; returns their summaries.

    With `batch_methods` the methods that have equal shapes (`train.batch_groups`: dsrl with
    dsrl_rtc, arli with arli_rtc) share one compiled program, each still with its own run directory;
    every group is one job. With `workers > 1` jobs run in that many local processes (one XLA CPU
    client each); with `ray_address` ("auto", "ray://host:port", or "local" for a local Ray) they run
    as Ray tasks, one CPU each (`out_dir` must then be on a file system the workers share).
    `batch_methods=None` batches on an accelerator and not on a CPU, where the updates already fill
    the cores and the non-RTC rows of a batch would pay for RTC's vector-Jacobian products.
    `pin_cores` pins each local worker process to a core of its own.
    """
    if batch_methods is None:
        batch_methods = jax.default_backend() != "cpu"
    groups = train.batch_groups(cfg, methods) if batch_methods else [[m] for m in methods]
    jobs = [([dataclasses.replace(cfg, method=m) for m in g], [str(Path(out_dir) / m) for m in g]) for g in groups]
    results = {}

    def report(group, summaries):
        for m, r in zip(group, summaries):
            results[m] = r
            f = r["final_success"]
            print(f"  {m:<13} final success {np.mean(f):.3f} ± {stderr(f):.3f}  (base {np.mean(r['base_success']):.3f})", flush=True)

    if ray_address is not None:
        import ray

        ray.init(address=None if ray_address == "local" else ray_address, ignore_reinit_error=True)
        task = ray.remote(num_cpus=1)(_finetune_group)
        refs = [task.remote(c, [str(Path(d).resolve()) for d in dirs], resume, False) for c, dirs in jobs]
        for g, ref in zip(groups, refs):
            report(g, ray.get(ref))
    elif workers <= 1:
        for g, (c, dirs) in zip(groups, jobs):
            report(g, _finetune_group(c, dirs, resume, progress))
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        cores = tuple(sorted(os.sched_getaffinity(0)))
        pin = cores if pin_cores and workers <= len(cores) else ()  # one core per worker, when there are enough
        with cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_exit_with_parent,
                                    initargs=(os.getpid(), ctx.Value("i", 0), pin)) as pool:
            futures = {pool.submit(_finetune_group, c, dirs, resume, progress): i for i, (c, dirs) in enumerate(jobs)}
            for fut in cf.as_completed(futures):
                report(groups[futures[fut]], fut.result())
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
            "base_success_per_seed": [float(x) for x in r["base_success"]],
            **({"base_noise": r["base_noise"]} if "base_noise" in r else {}),
            **({"base_success_normal": float(np.mean(r["base_success_normal"]))} if "base_success_normal" in r else {}),
            "train_success_per_seed": [float(x) for x in r.get("train_success", [])],
            "curve": r["curve"],
            "train_curve": r.get("train_curve", []),
            "diagnostics": r.get("diagnostics", {}),
        }
        if r.get("successes_per_hour") is not None:
            methods[m] |= {"successes_per_hour_mean": float(np.mean(r["successes_per_hour"])),
                           "successes_per_hour_per_seed": [float(x) for x in r["successes_per_hour"]]}
        if r.get("wall_s") and r.get("updates") is not None:
            # the loop's rate over all the batch's seeds (and methods batched with it), evaluations included
            methods[m] |= {"wall_s": float(r["wall_s"]),
                           "env_steps_per_s": float(r["env_steps"] * len(r["seeds"]) / r["wall_s"]),
                           "updates_per_s": float(r["updates"] * len(r["seeds"]) / r["wall_s"])}
        if "final_success_sampled" in r:
            methods[m] |= {"final_success_sampled_mean": float(np.mean(r["final_success_sampled"])),
                           "final_success_sampled_stderr": stderr(r["final_success_sampled"]),
                           "final_success_sampled_per_seed": [float(x) for x in r["final_success_sampled"]],
                           "curve_sampled": r["curve_sampled"]}
    return {
        "benchmark": benchmark,
        "command": " ".join(["arli" if i == 0 else a for i, a in enumerate(sys.argv)]),
        "machine": checkpoint.machine(),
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
    sampled = all("final_success_sampled_mean" in r for r in summary["methods"].values())
    lines = [f"{'method':<14}{'base':>8}{'final success':>20}" + (f"{'sampled noise':>20}" if sampled else ""),
             "-" * (62 if sampled else 42)]
    for m, r in summary["methods"].items():
        row = f"{m:<14}{r['base_success']:>8.3f}{r['final_success_mean']:>12.3f} ± {r['final_success_stderr']:.3f}"
        if sampled:
            row += f"{r['final_success_sampled_mean']:>12.3f} ± {r['final_success_sampled_stderr']:.3f}"
        lines.append(row)
    return "\n".join(lines)


def plot(summary: dict, path: Path, title: str) -> None:
    """Evaluation success vs environment steps per method (mean over seeds, a band of one stderr), the success of the
    training episodes (pi_rl sampling its noise) when recorded, and base success vs delay."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = summary["methods"]
    panels = ["eval"] + (["train"] if any(r.get("train_curve") for r in methods.values()) else [])
    panels += ["delay"] if summary.get("base_success_by_delay") else []
    fig, axes = plt.subplots(1, len(panels), figsize=(5.5 * len(panels), 4), squeeze=False)
    head = f"d={summary['d']}, d_rl={summary['d_rl']}, {len(summary['seeds'])} seeds"
    for ax, panel in zip(axes[0], panels):
        if panel == "delay":
            delays = sorted(summary["base_success_by_delay"], key=int)
            for k in ("async", "rtc", "sync"):
                ax.plot([int(d) for d in delays], [summary["base_success_by_delay"][d][k] for d in delays], "o-", label=k)
            plots.style(ax, "inference delay d (steps)", "base policy success", "base policy under delay")
            continue
        for m, r in methods.items():
            c = np.asarray(r["curve" if panel == "eval" else "train_curve"], float).reshape(-1, 3)
            (line,) = ax.plot(c[:, 0], c[:, 1], label=m, lw=2 if m.startswith("arli") else 1.3)
            ax.fill_between(c[:, 0], c[:, 1] - c[:, 2], c[:, 1] + c[:, 2], color=line.get_color(), alpha=0.15, lw=0)
            if panel == "eval" and r.get("curve_sampled"):
                c = np.asarray(r["curve_sampled"], float).reshape(-1, 3)
                ax.plot(c[:, 0], c[:, 1], ls="--", color=line.get_color(), lw=line.get_linewidth())
        sampled = any(r.get("curve_sampled") for r in methods.values())
        label = ("evaluation success (mean noise" + ("; dashed: sampled)" if sampled else ")")
                 if panel == "eval" else "training-episode success")
        plots.style(ax, "environment steps", label, f"{title}: {head}" if panel == "eval" else "while training (sampled noise)")
    plots.save(fig, path)


def write_summary(summary: dict, out_dir: Path, title: str) -> None:
    """summary.json and summary.png under out_dir (atomic JSON)."""
    checkpoint.write_json(out_dir / "summary.json", summary)
    plot(summary, out_dir / "summary.png", title)
