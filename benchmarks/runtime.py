"""The wall-clock runtime on a simulated robot: tick jitter, deadline misses, per-stage latency, the
measured d and d_rl, and action continuity at chunk boundaries vs within chunks.

    python benchmarks/runtime.py [--env kinetix/l/mjc_swimmer] [--duration-s 120] [--rate-hz 50]
        [--backbone-latency-ms 0] [--server host:port] [--out results/runtime/summary.json]
        [--online-preset kinetix_real_cpu [--method arli_rtc] [--warmup-transitions 100] [--offline-steps 400]]

Runs `arli robot` (the shipped base policy in this process unless --server) and writes its report
with the machine and the command. With `--online-preset` it runs `arli online` instead: the same
control loop as the actor, with the SAC learner training in its own process on the same machine
(a short warm-up so that it trains for nearly all of the run); `learner_updates_per_s` is its rate
over the rows of learner/metrics.jsonl after the warm-up, and `details.learner_training_s` says for
how long it trained. Timings depend on the machine and its load; nothing is asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
from pathlib import Path

from arli import checkpoint
from arli.checkpoint import machine
from arli.runtime import online
from arli.runtime.cli import RobotArgs, robot
from arli.runtime.session import Session

KEYS = ("rate_hz", "duration_s", "steps", "jitter_ms", "act_latency_ms", "deadline_misses", "late_decisions", "latency_ms",
        "d", "d_rl", "learner_updates_per_s", "max_action_jump")


def learner_rate(run_dir: Path) -> tuple[float, float]:
    """Gradient steps per second and seconds of training, over the learner's rows after warm-up."""
    rows = [r for r in checkpoint.read_jsonl(run_dir / "learner" / "metrics.jsonl") if r["learner/phase"] != "warmup"]
    if len(rows) < 2:
        return 0.0, 0.0
    dt = rows[-1]["time"] - rows[0]["time"]
    return (rows[-1]["learner/gradient_steps"] - rows[0]["learner/gradient_steps"]) / max(dt, 1e-9), dt


def online_report(a: argparse.Namespace) -> dict:
    """One `arli online` session in a fresh run directory: the actor's realtime report with the learner's rate."""
    base = online.get_preset(a.online_preset)
    lc = dataclasses.replace(base.learner, warmup_transitions=a.warmup_transitions, offline_steps=a.offline_steps)
    cfg = dataclasses.replace(base, env=a.env, duration_s=a.duration_s, rate_hz=a.rate_hz, method=a.method,
                              backbone_latency_ms=a.backbone_latency_ms, learner=lc)
    run_dir = Path(a.run_dir)
    shutil.rmtree(run_dir, ignore_errors=True)
    s = online.run_online(cfg, run_dir)
    rate, trained = learner_rate(run_dir)
    session = checkpoint.read_jsonl(run_dir / "actor" / "sessions.jsonl")[-1]
    return {**s["runtime"], "calibration": session.get("calibration"), "duration_s": a.duration_s, "learner_updates_per_s": rate, "learner_training_s": trained,
            "learner_gradient_steps": s["learner"].get("gradient_steps"), "method": a.method, "preset": a.online_preset,
            "run_dir": str(run_dir)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "),
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--env", default="kinetix/l/mjc_swimmer", help="task the simulated robot runs (its shipped base policy)")
    p.add_argument("--duration-s", type=float, default=120.0, help="seconds of the run after calibration")
    p.add_argument("--rate-hz", type=float, default=50.0, help="control rate")
    p.add_argument("--backbone-latency-ms", type=float, default=0.0, help="added to every encode: an emulated VLA backbone")
    p.add_argument("--server", default=None, help="host:port of an `arli serve` (default: the policy in this process)")
    p.add_argument("--no-rtc", action="store_true", help="denoise without RTC guidance")
    p.add_argument("--out", default="runs/runtime_bench/summary.json",
                   help="where the summary goes (the committed one is results/runtime/summary.json: pass it to replace it)")
    p.add_argument("--online-preset", default=None, help="run `arli online` with this preset: the learner trains beside")
    p.add_argument("--method", default="arli_rtc", help="the online method (with --online-preset)")
    p.add_argument("--warmup-transitions", type=int, default=100, help="the learner's warm-up (with --online-preset)")
    p.add_argument("--offline-steps", type=int, default=400, help="the learner's offline steps (with --online-preset)")
    p.add_argument("--run-dir", default="runs/runtime_bench/online", help="the online run's directory (replaced)")
    a = p.parse_args()
    if a.online_preset:
        report = online_report(a)
    else:
        report = robot(RobotArgs(session=Session(env=a.env, server=a.server, backbone_latency_ms=a.backbone_latency_ms),
                                 duration_s=a.duration_s, rate_hz=a.rate_hz, rtc=not a.no_rtc))
        report["learner_updates_per_s"] = None  # no learner in this mode
    summary = {k: report[k] for k in KEYS} | {"machine": machine(), "command": "python " + " ".join(sys.argv)}
    summary["details"] = {k: v for k, v in report.items() if k not in KEYS}
    summary["details"]["env"] = a.env
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
