"""Toy benchmark: every method, 3+ seeds, plus the base policy under delay -> results/toy/.

    python benchmarks/toy.py [--env-steps N] [--seeds 0 1 2]

Writes results/toy/summary.json (schema in the README) and results/toy/summary.png; the runs
themselves (metrics.jsonl, checkpoints) go to runs/bench_toy/<method>/ and an interrupted
benchmark resumes where it stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from arli import presets
from arli.experiments import compare

METHODS = ("sync", "dsrl", "dsrl_rtc", "arli_actions", "arli_state", "arli", "arli_rtc")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env-steps", type=int, default=None, help="environment steps per seed (preset default)")
    p.add_argument("--seeds", type=int, nargs="+", default=None)
    p.add_argument("--methods", nargs="+", default=list(METHODS))
    p.add_argument("--runs", default="runs/bench_toy")
    p.add_argument("--out", default="results/toy")
    p.add_argument("--delay-episodes", type=int, default=2048)
    p.add_argument("--workers", type=int, default=2, help="methods trained in parallel processes")
    p.add_argument("--ray-address", default=None, help="run the methods on a Ray cluster (auto, ray://host:port, local)")
    p.add_argument("--batch-methods", action=argparse.BooleanOptionalAction, default=None,
                   help="one program per group of equal shapes (default: on an accelerator, not on a CPU)")
    args = p.parse_args()
    cfg = presets.get_preset("cpu_toy")
    if args.env_steps:
        cfg = dataclasses.replace(cfg, env_steps=args.env_steps)
    if args.seeds:
        cfg = dataclasses.replace(cfg, seeds=tuple(args.seeds))
    t0 = time.time()
    results = compare.run_methods(cfg, args.methods, Path(args.runs), workers=args.workers, ray_address=args.ray_address,
                                  batch_methods=args.batch_methods)
    by_delay = compare.base_success_by_delay(cfg, range(cfg.timing.e + 1), args.delay_episodes)
    summary = compare.summarise("toy", cfg, results, by_delay)
    summary["command"] = "python " + " ".join(sys.argv)
    summary["preset"] = "cpu_toy"
    summary["wall_s"] = time.time() - t0
    summary["base_success_by_delay_episodes"] = args.delay_episodes
    compare.write_summary(summary, Path(args.out), "toy")
    print(compare.table(summary))
    print(f"wrote {args.out}/summary.json and summary.png ({summary['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
