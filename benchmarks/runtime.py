"""The wall-clock runtime on a simulated robot: tick jitter, deadline misses, per-stage latency, the
measured d and d_rl, and action continuity at chunk boundaries vs within chunks.

    python benchmarks/runtime.py [--env kinetix/l/mjc_swimmer] [--duration-s 120] [--rate-hz 50]
        [--backbone-latency-ms 0] [--server host:port] [--out results/runtime/summary.json]

Runs `arli robot` (the shipped base policy in this process unless --server) and writes its report
with the machine and the command. Timings depend on the machine and its load; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from arli.experiments.compare import machine
from arli.runtime.cli import RobotArgs, robot

KEYS = ("rate_hz", "duration_s", "steps", "jitter_ms", "deadline_misses", "latency_ms", "d", "d_rl", "max_action_jump")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="kinetix/l/mjc_swimmer")
    p.add_argument("--duration-s", type=float, default=120.0)
    p.add_argument("--rate-hz", type=float, default=50.0)
    p.add_argument("--backbone-latency-ms", type=float, default=0.0)
    p.add_argument("--server", default=None)
    p.add_argument("--no-rtc", action="store_true")
    p.add_argument("--out", default="results/runtime/summary.json")
    a = p.parse_args()
    report = robot(RobotArgs(env=a.env, duration_s=a.duration_s, rate_hz=a.rate_hz, server=a.server, rtc=not a.no_rtc,
                             backbone_latency_ms=a.backbone_latency_ms))
    summary = {k: report[k] for k in KEYS} | {"machine": machine(), "command": "python " + " ".join(sys.argv)}
    summary["details"] = {k: v for k, v in report.items() if k not in KEYS}
    summary["details"]["env"] = a.env
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
