"""Ablations of the paper's section 4.3 and appendix on Kinetix -> results/ablations/.

    python benchmarks/ablations.py [--studies state delay rl_delay] [--preset cpu_kinetix]
        [--tasks l/mjc_swimmer l/mjc_walker l/car_launch] [--env-steps N] [--eval-every N]
        [--seeds 0 1 2] [--workers 2] [--ray-address auto] [--runs runs/ablations] [--out results/ablations]
        [--reuse results/kinetix/finetune_100k ...] [--methods arli ...]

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

A cell already in `summary.json` at the same preset, seeds, env noise and env steps is not trained
again (the runs folder may be gone). `--reuse DIR ...` takes cells from finetuning summaries
(`benchmarks/kinetix_finetune.py`'s `summary.json`) run under the same conditions: the matrix's
`dsrl`, `dsrl_rtc`, `arli` and `arli_rtc` at d = 4, d_rl = 1 are the state study's cells with the
same seeds, so they need not train twice. A reused entry names its `source` and the command that
trained its method.
`missing` lists the cells of all three studies (the state study on --tasks) not yet measured,
whichever studies this call trains; `--no-train` only writes the summary and plots from what is
measured or reused. An entry's `env_steps` is its budget per seed (the cell's condition, as in the
finetuning summaries); `env_steps_done` is the mean count the seeds' runs ended at, a little short
of the budget: the loop runs the budget's cycles, and a cycle in which an episode ends counts only
the steps played before that end.

One call per core: `--methods M ...` trains only those methods of each cell (the summary and
`missing` still cover every method), and calls that run at once may share one --out; each write
holds a lock on the folder and keeps the cells other calls wrote there since this one started:

    taskset -c 0 python benchmarks/ablations.py --studies delay --methods arli --workers 1 &
    taskset -c 1 python benchmarks/ablations.py --studies delay --methods dsrl --workers 1 &
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from arli import checkpoint, presets
from arli.experiments import compare
from arli.methods import get_method

SWIMMER = "l/mjc_swimmer"
STUDIES = ("state", "delay", "rl_delay")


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


def trained_entry(task: str, method: str, d: int, d_rl: int, r: dict, cfg, preset: str, **extra) -> dict:
    """The entry of a cell this benchmark trained (`compare.run_methods`' result `r`), recorded at
    its budget `cfg.env_steps` like a finetuning summary's cells, with the count its runs reached."""
    return entry(task, method, d, d_rl, r, preset=preset, seeds=cfg.seeds, env_action_noise=cfg.env_action_noise,
                 env_steps=cfg.env_steps, env_steps_done=float(r["env_steps"]), **extra)


def same_budget(e: dict, preset: str, cfg) -> bool:
    """Entry `e` was measured at this call's preset, seeds, env noise and env steps."""
    return (e.get("preset") == preset and list(e.get("seeds", [])) == list(cfg.seeds)
            and e.get("env_action_noise") == cfg.env_action_noise and e.get("env_steps") == cfg.env_steps)


def entry(task: str, method: str, d: int, d_rl: int, r: dict, *, preset: str, seeds, env_action_noise: float,
          env_steps: int, **extra) -> dict:
    """One summary entry from a method's result (`compare.run_methods` or a finetuning summary's
    method record, which carry the same per-seed keys) and the conditions it was measured under."""
    meth = get_method(method)
    f = np.asarray(r["final_success_per_seed"] if "final_success_per_seed" in r else r["final_success"], float)
    base = r["base_success_per_seed"] if "base_success_per_seed" in r else r["base_success"]
    e = {"task": task, "variant": VARIANT[meth.rl_state], "rtc": meth.rtc, "d": d, "d_rl": d_rl, "method": method,
         "final_success_mean": float(f.mean()), "final_success_stderr": compare.stderr(f),
         "final_success_per_seed": f.tolist(), "base_success": float(np.mean(base)),
         "env_steps": int(env_steps), "seeds": list(seeds), "preset": preset, "env_action_noise": env_action_noise}
    sph = r.get("successes_per_hour_per_seed", r.get("successes_per_hour"))
    if sph is not None:
        e["successes_per_hour_mean"] = float(np.mean(sph))
        e["successes_per_hour_per_seed"] = [float(x) for x in sph]
    return e | extra


def method_command(task_record: dict, method: str) -> str | None:
    """The command of a finetuning task record that trained `method`: the one its method record keeps,
    else (summaries written before method records kept one) of the commands a merged matrix lists (one
    per call) the one whose `--methods` names it, else one without `--methods` (the default methods),
    else the record's only command."""
    if own := task_record.get("methods", {}).get(method, {}).get("command"):
        return own
    commands = [c for c in task_record.get("commands") or [task_record.get("command")] if c]
    unnamed = None
    for c in commands:
        words = shlex.split(c)
        if "--methods" not in words:
            unnamed = unnamed or c
        elif method in itertools.takewhile(lambda w: not w.startswith("--"), words[words.index("--methods") + 1:]):
            return c
    return unnamed or (commands[0] if len(commands) == 1 else None)


def reused(paths: list[str], preset: str, cfg) -> dict[tuple, dict]:
    """Cells of finetuning summaries measured under this call's conditions (`same_budget`), by entry key."""
    out = {}
    for d in paths:
        path = Path(d) / "summary.json" if Path(d).is_dir() else Path(d)
        if not path.exists():
            raise SystemExit(f"--reuse {d}: no summary.json there; pass a folder written by benchmarks/kinetix_finetune.py")
        s = json.loads(path.read_text())
        if s.get("benchmark") != "kinetix" or "tasks" not in s:
            raise SystemExit(f"--reuse {d}: {path} is not a finetuning summary (benchmark 'kinetix' with 'tasks')")
        for task, t in s["tasks"].items():
            for m, r in t["methods"].items():
                if get_method(m).residual or get_method(m).mode != "async":
                    continue
                e = entry(task, m, s["d"], s["d_rl"], r, preset=s.get("preset"), seeds=s.get("seeds", []),
                          env_action_noise=s.get("env_action_noise"), env_steps=t["env_steps"],
                          command=method_command(t, m), machine=s.get("machine"),
                          source=str(path))
                if same_budget(e, preset, cfg):
                    out[entry_key(e)] = e
    return out


def merge_written(out: Path, entries: dict[tuple, dict], fresh: set[tuple]) -> dict[tuple, dict]:
    """`entries` with the entries of `out`/summary.json, which other calls may have written since this
    one read it, taken in, except for the cells this call measured or reused (`fresh`)."""
    path = out / "summary.json"
    on_disk = json.loads(path.read_text()) if path.exists() else {}
    for e in on_disk.get("entries", []):
        if entry_key(e) not in fresh:
            entries[entry_key(e)] = e
    return entries


def write(out: Path, entries: dict[tuple, dict], fresh: set[tuple], missing, plots=None) -> dict:
    """`out`/summary.json from `entries` merged with what is there (`merge_written`), under a lock on
    `out` so that calls running at once (one per core) keep each other's cells. `missing(entries)`
    lists the cells still to measure; `plots(summary)`, if given, draws under the same lock. Returns
    the summary written."""
    with checkpoint.locked(out):
        merge_written(out, entries, fresh)
        summary = {"benchmark": "ablations", "missing": missing(entries),
                   "entries": sorted(entries.values(), key=lambda e: (e["task"], e["d"], e["d_rl"], e["variant"], e["rtc"]))}
        checkpoint.write_json(out / "summary.json", summary)
        if plots is not None:
            plots(summary)
    return summary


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
            here = [e for e in rows if e["task"] == task]
            names = [v for v in VARIANT.values() if any(e["variant"] == v for e in here)]
            for k, rtc in enumerate((False, True)):
                es = [e for n in names for e in here if e["variant"] == n and e["rtc"] == rtc]
                if es:
                    ax.bar([names.index(e["variant"]) + (k - 0.5) * 0.38 for e in es], [e["final_success_mean"] for e in es],
                           0.38, yerr=[e["final_success_stderr"] for e in es], color=f"C{k}",
                           label="with RTC" if rtc else "without RTC")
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
        for rtc in (False, True):  # the base policy under the same conditions, one per execution
            base = {}
            for e in rows:
                if e["rtc"] == rtc and e.get("base_success") is not None:
                    base.setdefault(e[axis], e["base_success"])
            if base:
                xs = sorted(base)
                ax.plot(xs, [base[x] for x in xs], ls="--", marker=".", color="0.35" if rtc else "0.65",
                        label=f"base{' + RTC' if rtc else ' (naive)'}")
        ax.set_xticks(sorted({e[axis] for e in rows}) or [0])
        ax.set(xlabel=axis, ylabel="final success", ylim=(0, 1.05), title=f"{SWIMMER}: sensitivity to {axis}")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.suptitle(f"{study} ablation ({preset})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--studies", nargs="+", default=list(STUDIES), choices=STUDIES)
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
    p.add_argument("--reuse", nargs="+", default=[], metavar="DIR",
                   help="finetuning summaries whose cells under the same conditions are taken, not trained")
    p.add_argument("--no-train", action="store_true", help="only write the summary and plots of what is measured")
    p.add_argument("--methods", nargs="+", default=None,
                   help="train only these methods of each cell (one call per core); summary and missing cover all")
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
    studies = [(st, cell) for st in a.studies for cell in cells(st, a.tasks)]
    every_cell = [cell for st in STUDIES for cell in cells(st, a.tasks)]  # what `missing` covers, whichever studies train
    unknown = sorted(set(a.methods or []) - {m for _, (_, _, _, ms) in studies for m in ms})
    if unknown:
        raise SystemExit(f"--methods {' '.join(unknown)}: not a method of the studies {' '.join(a.studies)}; "
                         f"choose among {' '.join(dict.fromkeys(m for _, (_, _, _, ms) in studies for m in ms))}")
    fresh_reused = reused(a.reuse, a.preset, cfg)
    entries = merge_written(out, dict(fresh_reused), set(fresh_reused))
    fresh = set(fresh_reused)
    command, t0 = "python " + " ".join(sys.argv), time.time()

    def done_in(entries: dict, task: str, d: int, d_rl: int, m: str) -> bool:
        meth = get_method(m)
        e = entries.get((task, VARIANT[meth.rl_state], meth.rtc, d, d_rl))
        return e is not None and same_budget(e, a.preset, cfg)

    def missing(entries: dict) -> list[str]:
        return list(dict.fromkeys(f"{task} d={d} d_rl={d_rl} {m}" for task, d, d_rl, ms in every_cell
                                  for m in ms if not done_in(entries, task, d, d_rl, m)))

    noise = f"_noise{cfg.env_action_noise:g}" if cfg.env_action_noise else ""
    for study, (task, d, d_rl, methods) in studies:
        merge_written(out, entries, fresh)  # a cell another call finished meanwhile is not trained again
        todo = [m for m in methods if not done_in(entries, task, d, d_rl, m) and (a.methods is None or m in a.methods)]
        measured = [m for m in methods if done_in(entries, task, d, d_rl, m)]
        print(f"== {study}: {task}, d={d}, d_rl={d_rl}: {' '.join(methods)}"
              + (f" ({len(measured)} measured already)" if measured else ""), flush=True)
        if todo and not a.no_train:
            timing = dataclasses.replace(cfg.timing, d=d, d_rl=d_rl)
            ccfg = dataclasses.replace(cfg, env=f"kinetix/{task}", timing=timing)
            runs = Path(a.runs) / (a.preset + noise) / task.replace("/", "_") / f"d{d}_drl{d_rl}"
            results = compare.run_methods(ccfg, todo, runs, workers=a.workers, ray_address=a.ray_address)
            for m, r in results.items():
                e = trained_entry(task, m, d, d_rl, r, cfg, a.preset, run_dir=str(runs / m), command=command,
                                  machine=checkpoint.machine())
                entries[entry_key(e)] = e
                fresh.add(entry_key(e))
        write(out, entries, fresh, missing, plots=lambda s, study=study: plot(study, s["entries"], out / f"{study}.png", a.preset))
    print(f"wrote {path} ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()
