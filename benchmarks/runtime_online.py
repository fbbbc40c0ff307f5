"""The paper's real-world comparison on the simulated robot, in wall-clock time: online RL with
`arli online` on a Kinetix level behind an emulated VLA backbone, ARLI against synchronous DSRL and
asynchronous DSRL with RTC; success per episode and successes per hour.

    python benchmarks/runtime_online.py [--env kinetix/l/mjc_swimmer] [--methods arli_rtc sync dsrl_rtc]
        [--seeds 0 1 2] [--min-episodes 125] [--duration-s 3600] [--backbone-latency-ms 40] [--d D --d-rl D_RL] [--runs-dir runs/online_bench]
        [--out-dir results/runtime/online] [--rl-obs varying] [learner overrides:
        --warmup-transitions N --offline-steps N --utd N --num-critics N --buffer-capacity N]

Each (method, seed) is one `arli online` run (preset `kinetix_real`: the paper's real-world learner table on
the shipped swimmer policy, H 8 / e 4, the env's action noise 0.1) of `--duration-s` seconds of
robot time after calibration, in `<runs-dir>/<method>/seed<seed>`, resumed with further sessions
until it has `--min-episodes` ended episodes; rerunning the command continues an interrupted
benchmark (finished runs are only read). d and d_rl are measured once, by the first method's run, and every later method runs at them,
so all methods see the same latency. ARLI runs with RTC guidance by default (as DSRL + RTC does; on
the shipped swimmer policy asynchronous execution without RTC starts near 0 success); pass
`--methods arli sync dsrl_rtc` for ARLI without it.

Successes per hour: over the last 20 ended episodes, 3600 * successes / (sum of the successes'
durations + failures * 2 * mean success duration) (`arli.runtime.episodes.successes_per_hour`).
Writes `<out-dir>/summary.json` (per method: success per episode, durations, successes per hour of
the last 20 and its curve over robot time, the learner's progress and its SAC metrics when pi_rl
was first published and at the end, d and d_rl, and the episodes,
successes and mean |w| of the episodes played with warm-up noise only against those in which a
published pi_rl chose the noise) and
`<out-dir>/summary.png`. Timings depend on the machine and its load; nothing is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from arli import checkpoint
from arli.checkpoint import machine
from arli.runtime import episodes, online


def method_config(a: argparse.Namespace, method: str, timing: dict | None) -> online.OnlineConfig:
    """The preset with this benchmark's overrides for one method (the shared delays once known)."""
    base = online.get_preset(a.preset)
    lc = base.learner
    sac = dataclasses.replace(lc.sac, **{k: v for k, v in (("utd", a.utd), ("num_critics", a.num_critics)) if v is not None})
    learner = dataclasses.replace(lc, sac=sac, **{k: v for k, v in (("warmup_transitions", a.warmup_transitions),
                                                                   ("offline_steps", a.offline_steps),
                                                                   ("buffer_capacity", a.buffer_capacity)) if v is not None})
    d = {"d": timing["d"], "d_rl": timing["d_rl"]} if timing else ({"d": a.d, "d_rl": a.d_rl} if a.d is not None else {})
    return dataclasses.replace(base, env=a.env, env_action_noise=a.env_action_noise, method=method, rl_obs=a.rl_obs,
                               backbone_latency_ms=a.backbone_latency_ms, duration_s=a.duration_s, server=a.server,
                               **({"rate_hz": a.rate_hz} if a.rate_hz is not None else {}),
                               learner=learner, verbose=not a.quiet, **d)


def curves(run_dir: Path) -> dict:
    """Success per ended episode, its durations, and successes per hour (last 20) after each one
    against the robot time spent so far."""
    metas = finished_episodes(run_dir)
    t = np.cumsum([m["duration_s"] for m in metas]).tolist()
    return {
        "success": [int(m["success"]) for m in metas],
        "duration_s": [m["duration_s"] for m in metas],
        "policy_decisions": [m.get("policy_decisions", 0) for m in metas],
        "robot_time_s": t,
        "successes_per_hour_curve": [[t[k], episodes.successes_per_hour(metas[: k + 1], 20)] for k in range(len(metas))],
        "successes_per_hour_last20": episodes.successes_per_hour(metas, 20),
    }


def rolling20(s: np.ndarray) -> np.ndarray:
    """Mean of the last (up to) 20 entries after each one."""
    c = np.concatenate([[0.0], np.cumsum(s)])
    k = np.arange(1, s.size + 1)
    start = np.maximum(k - 20, 0)
    return (c[k] - c[start]) / (k - start)


def plot(summary: dict, path: Path) -> None:
    """Success (mean of the last 20 episodes) per episode and successes per hour over robot time,
    mean over seeds with standard-error bands."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4))
    for m, r in summary["methods"].items():
        n = r["episodes"]
        roll = np.asarray([rolling20(np.asarray(x["success"][:n], float)) for x in r["per_seed"]])
        k = np.arange(1, n + 1)
        mu, se = roll.mean(0), roll.std(0, ddof=1) / np.sqrt(len(roll)) if len(roll) > 1 else np.zeros(n)
        ax0.plot(k, mu, label=m)
        ax0.fill_between(k, mu - se, mu + se, alpha=0.2)
        sph = np.asarray([np.asarray(x["successes_per_hour_curve"], float).reshape(-1, 2)[:n, 1] for x in r["per_seed"]])
        t = np.mean([np.asarray(x["robot_time_s"][:n]) for x in r["per_seed"]], 0) / 60.0
        mu, se = sph.mean(0), sph.std(0, ddof=1) / np.sqrt(len(sph)) if len(sph) > 1 else np.zeros(n)
        ax1.plot(t, mu, label=f"{m} ({r['successes_per_hour_last20']['mean']:.0f}/h)")
        ax1.fill_between(t, mu - se, mu + se, alpha=0.2)
    ax0.set(xlabel="episode", ylabel="success (mean of the last 20 episodes)", ylim=(-0.05, 1.05),
            title=f"{summary['env']}, d={summary['d']}, d_rl={summary['d_rl']}, {len(summary['seeds'])} seeds")
    ax1.set(xlabel="robot time (min, mean over seeds)", ylabel="successes per hour (last 20 episodes)")
    for ax in (ax0, ax1):
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def finished_episodes(run_dir: Path) -> list[dict]:
    return [m for m in map(episodes.read_meta, episodes.list_episodes(run_dir)) if m["finished"]]


def run_seed(a: argparse.Namespace, method: str, seed: int, run_dir: Path, timing: dict | None) -> dict:
    """Sessions of one (method, seed) until it has `--min-episodes` ended episodes; a run that has
    them already is only read (so an interrupted benchmark picks up where it stopped)."""
    s = None
    while True:
        done = finished_episodes(run_dir) if (run_dir / "config.json").exists() else []
        if len(done) >= a.min_episodes and (run_dir / "summary.json").exists():
            break
        if done:  # the time the missing episodes need at the mean duration so far, with 10% to spare
            left = a.min_episodes - len(done)
            duration = max(30.0, 1.1 * left * float(np.mean([m["duration_s"] for m in done])))
        else:
            duration = a.duration_s
        cfg = dataclasses.replace(method_config(a, method, timing), seed=seed, duration_s=duration)
        print(f"== {method} seed {seed}: {len(done)} episodes so far, a session of {duration:.0f} s in {run_dir}",
              flush=True)
        s = online.run_online(cfg, run_dir, resume=(run_dir / "config.json").exists())
    s = s or json.loads((run_dir / "summary.json").read_text())
    return {**curves(run_dir), "by_noise_source": by_noise_source(run_dir), "learner": s["learner"],
            "sac_diagnostics": sac_diagnostics(run_dir), "timing": s["timing"], "runtime": s["runtime"], "actor": s["actor"],
            "run_dir": str(run_dir), "seed": seed}


def sac_diagnostics(run_dir: Path) -> dict:
    """The learner's SAC metrics (temperature, entropy, |w|, Q, losses) when pi_rl was first
    published and at the run's end, from its `learner/metrics.jsonl`."""
    path = run_dir / "learner" / "metrics.jsonl"
    rows = checkpoint.read_jsonl(path) if path.exists() else []
    pick = lambda r: {k: v for k, v in r.items() if k.startswith(("learner/actor/", "learner/critic/", "learner/gradient_steps"))}  # noqa: E731
    online_rows = [r for r in rows if r.get("learner/phase") == "online"]
    return {"at_publication": pick(online_rows[0]) if online_rows else None, "at_end": pick(rows[-1]) if rows else None}


def by_noise_source(run_dir: Path) -> dict:
    """A run's ended episodes split by what chose the noise: warm-up noise only (no pi_rl published
    yet) or a published pi_rl for at least one decision; episodes, successes and the mean |w| over
    their decisions."""
    parts: dict[str, list] = {"warmup_noise": [], "pi_rl": []}
    for path in episodes.list_episodes(run_dir):
        ep = episodes.read(path)
        if ep.meta["finished"]:
            parts["pi_rl" if ep.meta["policy_decisions"] > 0 else "warmup_noise"].append(ep)
    return {k: {"episodes": len(eps), "successes": int(sum(e.meta["success"] for e in eps)),
                "mean_abs_w": float(np.abs(np.concatenate([e.arrays["w"] for e in eps])).mean()) if eps else None}
            for k, eps in parts.items()}


def aggregate(per_seed: list[dict], n: int) -> dict:
    """Success per episode (first n) averaged over seeds, successes per hour (last 20 of the first
    n) with its standard error, and the episodes and successes of all seeds by noise source."""
    succ = np.asarray([r["success"][:n] for r in per_seed], float)
    sph = np.asarray([episodes.successes_per_hour([{"success": x, "duration_s": t} for x, t in
                                                   zip(r["success"][:n], r["duration_s"][:n])], 20) for r in per_seed])
    stderr = lambda x: float(x.std(ddof=1) / np.sqrt(len(x))) if len(x) > 1 else 0.0  # noqa: E731
    first, last = succ[:, :20].mean(1), succ[:, -20:].mean(1)
    return {"episodes": n, "seeds": [r["seed"] for r in per_seed], "success_per_episode_mean": succ.mean(0).tolist(),
            "success_first20": {"mean": float(first.mean()), "stderr": stderr(first)},
            "success_last20": {"mean": float(last.mean()), "stderr": stderr(last)},
            "successes_per_hour_last20": {"mean": float(sph.mean()), "stderr": stderr(sph), "per_seed": sph.tolist()},
            "by_noise_source": {k: {f: sum(r["by_noise_source"][k][f] for r in per_seed) for f in ("episodes", "successes")}
                                for k in ("warmup_noise", "pi_rl")}}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="kinetix/l/mjc_swimmer")
    p.add_argument("--env-action-noise", type=float, default=0.1)
    p.add_argument("--methods", nargs="+", default=["arli_rtc", "sync", "dsrl_rtc"])
    p.add_argument("--preset", default="kinetix_real")
    p.add_argument("--duration-s", type=float, default=3600.0, help="length of each run's first session")
    p.add_argument("--min-episodes", type=int, default=125,
                   help="resume each run with further sessions until it has this many ended episodes")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--backbone-latency-ms", type=float, default=40.0)
    p.add_argument("--d", type=int, default=None, help="inference delay in ticks for every method (default: measured once)")
    p.add_argument("--d-rl", type=int, default=None)
    p.add_argument("--warmup-transitions", type=int, default=None)
    p.add_argument("--offline-steps", type=int, default=None)
    p.add_argument("--utd", type=float, default=None)
    p.add_argument("--num-critics", type=int, default=None)
    p.add_argument("--rl-obs", choices=["all", "varying"], default="all",
                   help="varying: pi_rl sees only the features that vary over the demonstrations (CPU pruning)")
    p.add_argument("--buffer-capacity", type=int, default=None)
    p.add_argument("--runs-dir", default="runs/online_bench")
    p.add_argument("--out-dir", default="results/runtime/online")
    p.add_argument("--rate-hz", type=float, default=None, help="the robot's control rate (default: the preset's)")
    p.add_argument("--server", default=None, metavar="HOST:PORT",
                   help="the base policy behind `arli serve` (benchmarks/vla_online.py starts a LeRobot one)")
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    if (a.d is None) != (a.d_rl is None):
        p.error("pass both --d and --d-rl, or neither")
    runs, out = Path(a.runs_dir), Path(a.out_dir)
    timing = None
    results = {}
    for method in a.methods:
        per_seed = []
        for seed in a.seeds:
            run_dir = runs / method / f"seed{seed}"
            if timing is None and (run_dir / "timing.json").exists():
                timing = json.loads((run_dir / "timing.json").read_text())
            per_seed.append(run_seed(a, method, seed, run_dir, timing))
            if timing is None:
                timing = json.loads((run_dir / "timing.json").read_text())
            r = per_seed[-1]
            print(f"   {method} seed {seed}: {len(r['success'])} episodes, success {np.mean(r['success'] or [0]):.2f}, "
                  f"{r['successes_per_hour_last20']:.0f} successes/h (last 20), learner "
                  f"{r['learner'].get('gradient_steps')} steps", flush=True)
        n = min(len(r["success"]) for r in per_seed)
        results[method] = {**aggregate(per_seed, n), "per_seed": per_seed}
    summary = {"benchmark": "runtime_online", "env": a.env, "env_action_noise": a.env_action_noise,
               "backbone_latency_ms": a.backbone_latency_ms, "preset": a.preset, "rl_obs": a.rl_obs, "server": a.server,
               "learner": dataclasses.asdict(method_config(a, a.methods[0], timing).learner),
               "min_episodes": a.min_episodes, "seeds": a.seeds,
               "d": timing["d"], "d_rl": timing["d_rl"], "H": timing["H"], "e": timing["e"], "rate_hz": timing["rate_hz"],
               "machine": machine(), "command": "python " + " ".join(sys.argv), "methods": results}
    out.mkdir(parents=True, exist_ok=True)
    checkpoint.write_json(out / "summary.json", summary)
    plot(summary, out / "summary.png")
    print(f"wrote {out / 'summary.json'} and {out / 'summary.png'}")


if __name__ == "__main__":
    main()
