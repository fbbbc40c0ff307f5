"""ARLI against naive DSRL as SAC's update budget grows -> results/kinetix/compute/.

    python benchmarks/kinetix_compute.py [--cells utd10_arli utd10_dsrl ...] [--no-train]

Every cell is `l/mjc_swimmer` without RTC at d = 4, d_rl = 1 (`cpu_kinetix`, env action noise 0.1,
evaluation every 10k env steps over 50 episodes with pi_rl's mean and sampled noise): `arli` and
`dsrl` at 10 and 20 gradient steps per latent transition with 2 critics (3 seeds, 50k env steps),
and at 20 with the paper's 10 critics (seed 0). The 2-step point is the 100k matrix
(`results/kinetix/finetune_100k`), read at the same env steps. A cell is one
`benchmarks/kinetix_finetune.py` call into `results/kinetix/compute/cells/<cell>/` with its run
directory under `runs/compute/<cell>/`, so an interrupted cell resumes from its last evaluation;
cells run one after another in this process (pin it with `taskset`). After each cell, and with
`--no-train` alone, the cells present are merged into summary.json and compute.png: success at
20k and 50k env steps against gradient steps per env step, stderr bars over seeds, and the
SAC diagnostics of each cell at each evaluation point.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from arli import checkpoint

TASK = "l/mjc_swimmer"
MATRIX = Path("results/kinetix/finetune_100k/summary.json")
# cell -> (method, gradient steps per latent transition, critics, seeds)
CELLS = {
    f"utd{u}_c{c}_{m}": (m, u, c, seeds)
    for u, c, seeds in ((10, 2, (0, 1, 2)), (20, 2, (0, 1, 2)), (20, 10, (0,)))
    for m in ("arli", "dsrl")
}
ENV_STEPS, READ_AT = 50_000, (20_000, 50_000)


def run_cell(name: str, out: Path, runs: Path, env_steps: int, eval_every: int) -> None:
    """Run (or resume) one cell; a cell whose summary already reaches `env_steps` is left as it is
    (a second call would rewrite its record with the few seconds that call took)."""
    method, utd, critics, seeds = CELLS[name]
    done = out / "cells" / name / "summary.json"
    if done.exists():
        rec = json.loads(done.read_text())["tasks"].get(TASK, {})
        if method in rec.get("methods", {}) and rec.get("env_steps", 0) >= env_steps:
            print(f"{name}: done ({done})", flush=True)
            return
    cmd = [sys.executable, "benchmarks/kinetix_finetune.py", "--tasks", TASK, "--methods", method,
           "--workers", "1", "--env-action-noise", "0.1", "--utd", str(utd), "--num-critics", str(critics),
           "--seeds", *map(str, seeds), "--env-steps", str(env_steps), "--eval-every", str(eval_every),
           "--runs", str(runs / name), "--out", str(out / "cells" / name)]
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def _at(curve: list, steps: int) -> tuple[float, float, float] | None:
    """(mean, stderr, env steps) of the evaluation closest to `steps` env steps (within 15%: the
    evaluations fall every 10k env steps after the warm-up's, e.g. at 22k and 48k)."""
    best = min(curve, key=lambda p: abs(p[0] - steps), default=None)
    return (best[1], best[2], best[0]) if best is not None and abs(best[0] - steps) <= 0.15 * steps else None


def _point(rec: dict, method: str, utd: float, critics: int, env_steps: int, source: str, num_envs: int = 8) -> dict:
    r = rec["methods"][method]
    return {
        "method": method, "utd": utd, "num_critics": critics, "seeds": len(r["final_success_per_seed"]),
        "grad_steps_per_env_step": utd / 4,  # 4 env steps per latent transition (e = 4)
        "env_steps": env_steps, "source": source, "command": r.get("command", rec.get("command")),
        **{f"success_{s // 1000}k": _at(r["curve"], s) for s in READ_AT},
        **{f"success_sampled_{s // 1000}k": _at(r.get("curve_sampled", []), s) for s in READ_AT},
        "base_success": r["base_success"], "diagnostics": r.get("diagnostics", {}),
    }


def merge(out: Path) -> dict:
    points = []
    if MATRIX.exists():
        m = json.loads(MATRIX.read_text())
        rec = m["tasks"][TASK]
        for method in ("arli", "dsrl"):
            points.append(_point(rec, method, m["tasks"][TASK].get("utd", 2), 2, rec["env_steps"], str(MATRIX)))
    for name, (method, utd, critics, _) in CELLS.items():
        f = out / "cells" / name / "summary.json"
        if f.exists():
            s = json.loads(f.read_text())
            if TASK in s["tasks"] and method in s["tasks"][TASK]["methods"]:
                points.append(_point(s["tasks"][TASK], method, utd, critics, s["tasks"][TASK]["env_steps"], str(f)))
    ceiling = out.parent / "ceiling" / "summary.json"
    summary = {"benchmark": "kinetix_compute", "task": TASK, "command": "python " + " ".join(sys.argv),
               "machine": checkpoint.machine(), "d": 4, "d_rl": 1, "env_action_noise": 0.1, "points": points,
               "missing": [n for n in CELLS if not any(p["source"].endswith(f"{n}/summary.json") for p in points)],
               "ceiling": json.loads(ceiling.read_text()).get("levels", {}).get(TASK) if ceiling.exists() else None}
    checkpoint.write_json(out / "summary.json", summary)
    _plot(summary, out / "compute.png")
    return summary


def _plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(READ_AT), figsize=(5 * len(READ_AT), 3.6), sharey=True)
    for ax, s in zip(np.atleast_1d(axes), READ_AT):
        for method, color in (("arli", "C0"), ("dsrl", "C1")):
            for critics, marker in ((2, "o"), (10, "s")):
                pts = sorted((p["grad_steps_per_env_step"], *p[f"success_{s // 1000}k"][:2]) for p in summary["points"]
                             if p["method"] == method and p["num_critics"] == critics and p[f"success_{s // 1000}k"])
                if pts:
                    x, y, e = zip(*pts)
                    ax.errorbar(x, y, yerr=e, color=color, marker=marker, capsize=3, ls="-" if critics == 2 else "none",
                                label=f"{method} ({critics} critics)")
        ceiling = summary.get("ceiling")
        if ceiling and ceiling.get("best") is not None:
            ax.axhline(ceiling["best"], color="k", ls="--", lw=1, label="noise-steering ceiling")
        ax.set_xscale("log")
        ax.set_xlabel("gradient steps per env step")
        ax.set_title(f"{summary['task']}, {s // 1000}k env steps (d=4, no RTC)")
    np.atleast_1d(axes)[0].set_ylabel("success (pi_rl mean noise)")
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n", 1)[1])
    p.add_argument("--cells", nargs="+", default=list(CELLS), choices=list(CELLS), help="cells to run, in order")
    p.add_argument("--env-steps", type=int, default=ENV_STEPS, help="env steps per seed of each cell")
    p.add_argument("--eval-every", type=int, default=10_000, help="env steps between evaluations")
    p.add_argument("--out", default="results/kinetix/compute", help="summary.json, compute.png and cells/ go here")
    p.add_argument("--runs", default="runs/compute", help="run directories (resumed when present)")
    p.add_argument("--no-train", action="store_true", help="only merge the cells present into summary.json")
    args = p.parse_args()
    out = Path(args.out)
    if not args.no_train:
        for name in args.cells:
            run_cell(name, out, Path(args.runs), args.env_steps, args.eval_every)
            merge(out)
    s = merge(out)
    print(f"wrote {out}/summary.json: {len(s['points'])} points, missing {s['missing']}")


if __name__ == "__main__":
    main()
