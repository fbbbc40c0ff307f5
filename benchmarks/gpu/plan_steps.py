"""Budget helper for run_kinetix.sh: reads the run directories' metrics.jsonl (one row per
evaluation, `time/wall_s` the run's wall time so far) and prints, for `plan`, the env steps per
seed that fit in the seconds left, or, for `progress`, a JSON of every run's last evaluation
(what a run that the time limit stopped got to; summary.json holds the finished phases).

    python benchmarks/gpu/plan_steps.py plan RUNS_TASK_DIR --done-steps 6000 --eval-every 2000 --seconds-left 200 [--max-steps N]
    python benchmarks/gpu/plan_steps.py progress RUNS_TASK_DIR > progress.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def rows(run: Path) -> list[dict]:
    f = run / "metrics.jsonl"
    return [json.loads(line) for line in f.read_text().splitlines() if line.strip()] if f.exists() else []


def groups(task_dir: Path) -> dict[str, list[dict]]:
    """Runs that were batched together share their wall clock: one entry per distinct final wall time."""
    out: dict[str, list[dict]] = {}
    for run in sorted(p for p in task_dir.iterdir() if p.is_dir()):
        h = [r for r in rows(run) if "time/wall_s" in r]
        if h:
            key = " ".join(f"{r['time/wall_s']:.3f}" for r in h)
            out.setdefault(key, []).append({"run": run.name, "rows": h})
    return out


def plan(a) -> None:
    left = a.seconds_left - a.overhead_s
    block_s, first_s = [], []
    for runs in groups(Path(a.task_dir)).values():
        h = runs[0]["rows"]
        if len(h) >= 3:  # row 0: base eval (warm-up, compile); row 1: first block (compile); later: steady
            block_s.append(max(b["time/wall_s"] - c["time/wall_s"] for b, c in zip(h[2:], h[1:])))
        elif len(h) == 2:
            block_s.append(h[1]["time/wall_s"] - h[0]["time/wall_s"])
        first_s.append(h[0]["time/wall_s"])
    if not block_s:
        print(a.done_steps)
        return
    # a new process pays each group's start again (programs come from the compilation cache)
    per_block = sum(block_s) * a.safety
    blocks = max(0, math.floor((left - sum(first_s) * 0.5) / per_block))
    steps = a.done_steps + blocks * a.eval_every
    if a.max_steps:
        steps = min(steps, a.max_steps)
    print(steps)


def progress(a) -> None:
    out = {}
    for run in sorted(p for p in Path(a.task_dir).iterdir() if p.is_dir()):
        h = rows(run)
        if h:
            last = h[-1]
            out[run.name] = {k: last.get(k) for k in ("iteration", "env_steps_mean", "eval/success", "eval/success_sampled",
                                                      "eval/base_success", "time/wall_s")}
            ck = run / "checkpoint.msgpack"
            if ck.exists():
                try:
                    from arli import checkpoint
                    it = checkpoint.read_meta(ck).get("iteration")
                except Exception:  # noqa: BLE001  (arli not importable: leave it out)
                    it = None
                out[run.name]["checkpoint_iteration"] = it
                # a stop during an evaluation saves the advanced state before its metrics row: `--resume` refuses it
                out[run.name]["resumable"] = it is None or it == last.get("iteration")
            out[run.name]["curve"] = [[r.get("env_steps_mean"), sum(r["eval/success"]) / len(r["eval/success"])]
                                      for r in h if r.get("eval/success")]
    print(json.dumps(out, indent=1))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("what", choices=["plan", "progress"])
    p.add_argument("task_dir")
    p.add_argument("--done-steps", type=int, default=0)
    p.add_argument("--eval-every", type=int, default=2000)
    p.add_argument("--seconds-left", type=float, default=0)
    p.add_argument("--overhead-s", type=float, default=30, help="the process's start and the summary's writing")
    p.add_argument("--safety", type=float, default=1.25, help="factor on the measured time per block")
    p.add_argument("--max-steps", type=int, default=0)
    a = p.parse_args()
    plan(a) if a.what == "plan" else progress(a)


if __name__ == "__main__":
    main()
