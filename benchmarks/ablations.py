"""Ablations of the paper's section 4.3 and appendix on Kinetix -> results/ablations/.

    python benchmarks/ablations.py [--studies state delay rl_delay] [--preset cpu_kinetix]
        [--tasks l/mjc_swimmer l/mjc_walker l/car_launch] [--env-steps N] [--eval-every N]
        [--seeds 0 1 2] [--workers 2] [--ray-address auto] [--runs runs/ablations] [--out results/ablations]

Studies (H = 8, e = 4 as the preset; every cell is one `arli compare` of its methods):
- `state`: which intermediate information pi_rl needs. `dsrl`, `arli_actions`, `arli_state` and
  `arli`, each without and with RTC, at d = 4, d_rl = 1, on every task of --tasks.
- `delay`: sensitivity to the inference delay on the swimmer. d in {2, 3, 4} with d_rl = d - 1,
  `dsrl` and `arli`, each without and with RTC.
- `rl_delay`: sensitivity to how fresh pi_rl's observation is on the swimmer. d = 4, d_rl in
  {0, ..., 4}, `arli` without and with RTC.

Runs go to `<runs>/<preset>[_noise<N>]/<task>/d<d>_drl<d_rl>/<method>/` and resume when
interrupted, so rerunning the command continues a long matrix; cells two studies share (the
swimmer's d = 4, d_rl = 1 runs of `arli`) train once. `summary.json` holds one entry per (task,
variant, rtc, d, d_rl) with final success mean and stderr over seeds, base success, env steps,
preset and command (entries of earlier calls with other cells are kept), and `<study>.png` the
plots in the paper's style: final success per variant, against d, against d_rl.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from arli import checkpoint, presets
from arli.experiments import compare
from arli.methods import get_method

SWIMMER = "l/mjc_swimmer"


def cells(study: str, tasks: list[str]) -> list[tuple[str, int, int, list[str]]]:
    """(task, d, d_rl, methods) of a study."""
    if study == "state":
        methods = ["dsrl", "dsrl_rtc", "arli_actions", "arli_actions_rtc", "arli_state", "arli_state_rtc", "arli", "arli_rtc"]
        return [(t, 4, 1, methods) for t in tasks]
    if study == "delay":
        return [(SWIMMER, d, d - 1, ["dsrl", "dsrl_rtc", "arli", "arli_rtc"]) for d in (2, 3, 4)]
    if study == "rl_delay":
        return [(SWIMMER, 4, d_rl, ["arli", "arli_rtc"]) for d_rl in range(5)]
    raise ValueError(f"unknown study {study!r}; choose state, delay or rl_delay")


VARIANT = {"naive": "dsrl", "actions": "arli_actions", "state": "arli_state", "full": "arli"}
"""Variant name of each RL state (the method without RTC)."""


def entry_key(e: dict) -> tuple:
    return e["task"], e["variant"], e["rtc"], e["d"], e["d_rl"]


def plot(study: str, entries: list[dict], path: Path, preset: str) -> None:
    """The paper's ablation plots: final success per variant (state), against d (delay), against
    d_rl (rl_delay); stderr over seeds as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if study == "state":
        rows = [e for e in entries if (e["d"], e["d_rl"]) == (4, 1)]
        tasks = sorted({e["task"] for e in rows})
        fig, axes = plt.subplots(1, max(len(tasks), 1), figsize=(4.5 * max(len(tasks), 1), 3.6), squeeze=False)
        for ax, task in zip(axes[0], tasks):
            for k, rtc in enumerate((False, True)):
                es = {e["variant"]: e for e in rows if e["task"] == task and e["rtc"] == rtc}
                names = [v for v in VARIANT.values() if v in es]
                x = np.arange(len(names)) + (k - 0.5) * 0.38
                ax.bar(x, [es[n]["final_success_mean"] for n in names], 0.38,
                       yerr=[es[n]["final_success_stderr"] for n in names], label="with RTC" if rtc else "without RTC")
                ax.set_xticks(np.arange(len(names)), names, rotation=20, fontsize=8)
            ax.set(title=task, ylabel="final success", ylim=(0, 1.05))
            ax.legend(fontsize=8)
    else:
        axis = "d" if study == "delay" else "d_rl"
        rows = [e for e in entries if e["task"] == SWIMMER and
                ((e["d_rl"] == e["d"] - 1) if study == "delay" else e["d"] == 4)]
        fig, ax = plt.subplots(figsize=(5, 3.6))
        for variant in ("dsrl", "arli") if study == "delay" else ("arli",):
            for rtc in (False, True):
                es = sorted((e for e in rows if e["variant"] == variant and e["rtc"] == rtc), key=lambda e: e[axis])
                if es:
                    ax.errorbar([e[axis] for e in es], [e["final_success_mean"] for e in es],
                                yerr=[e["final_success_stderr"] for e in es], marker="o", capsize=3,
                                label=f"{variant}{' + RTC' if rtc else ''}")
        ax.set(xlabel=axis, ylabel="final success", ylim=(0, 1.05), title=f"{SWIMMER}: sensitivity to {axis}")
        ax.legend(fontsize=8)
    fig.suptitle(f"{study} ablation ({preset})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--studies", nargs="+", default=["state", "delay", "rl_delay"])
    p.add_argument("--preset", default="cpu_kinetix")
    p.add_argument("--tasks", nargs="+", default=[SWIMMER, "l/mjc_walker", "l/car_launch"], help="tasks of the state study")
    p.add_argument("--env-steps", type=int, default=100_000)
    p.add_argument("--eval-every", type=int, default=None)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--utd", type=float, default=None)
    p.add_argument("--num-critics", type=int, default=None)
    p.add_argument("--buffer-capacity", type=int, default=None)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--ray-address", default=None)
    p.add_argument("--runs", default="runs/ablations")
    p.add_argument("--out", default="results/ablations")
    a = p.parse_args()
    cfg = dataclasses.replace(presets.get_preset(a.preset), env_steps=a.env_steps, seeds=tuple(a.seeds))
    if a.eval_every:
        cfg = dataclasses.replace(cfg, eval_every=a.eval_every)
    if a.buffer_capacity:
        cfg = dataclasses.replace(cfg, buffer_capacity=a.buffer_capacity)
    for field, value in (("utd", a.utd), ("num_critics", a.num_critics)):
        if value is not None:
            cfg = dataclasses.replace(cfg, sac=dataclasses.replace(cfg.sac, **{field: value}))
    out = Path(a.out)
    path = out / "summary.json"
    summary = json.loads(path.read_text()) if path.exists() else {"benchmark": "ablations", "entries": []}
    entries = {entry_key(e): e for e in summary["entries"]}
    command, t0 = "python " + " ".join(sys.argv), time.time()
    noise = f"_noise{cfg.env_action_noise:g}" if cfg.env_action_noise else ""
    for study in a.studies:
        for task, d, d_rl, methods in cells(study, a.tasks):
            timing = dataclasses.replace(cfg.timing, d=d, d_rl=d_rl)
            ccfg = dataclasses.replace(cfg, env=f"kinetix/{task}", timing=timing)
            runs = Path(a.runs) / (a.preset + noise) / task.replace("/", "_") / f"d{d}_drl{d_rl}"
            print(f"== {study}: {task}, d={d}, d_rl={d_rl}: {' '.join(methods)}", flush=True)
            results = compare.run_methods(ccfg, methods, runs, workers=a.workers, ray_address=a.ray_address)
            for m, r in results.items():
                meth = get_method(m)
                f = np.asarray(r["final_success"], float)
                e = {"task": task, "variant": VARIANT[meth.rl_state], "rtc": meth.rtc, "d": d, "d_rl": d_rl, "method": m,
                     "final_success_mean": float(f.mean()), "final_success_stderr": compare.stderr(f),
                     "final_success_per_seed": f.tolist(), "base_success": float(np.mean(r["base_success"])),
                     "env_steps": r["env_steps"], "seeds": list(cfg.seeds), "preset": a.preset,
                     "env_action_noise": cfg.env_action_noise, "run_dir": str(runs / m), "command": command,
                     "machine": compare.machine()}
                entries[entry_key(e)] = e
            summary["entries"] = sorted(entries.values(), key=lambda e: (e["task"], e["d"], e["d_rl"], e["variant"], e["rtc"]))
            out.mkdir(parents=True, exist_ok=True)
            checkpoint.write_json(path, summary)
            plot(study, summary["entries"], out / f"{study}.png", a.preset)
    print(f"wrote {path} ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
