"""The noise-steering ceiling on Kinetix levels -> results/kinetix/ceiling/summary.json.

    python benchmarks/kinetix_ceiling.py [--levels l/mjc_swimmer l/mjc_walker] [--candidates 1 16 256]
        [--execution naive rtc] [--noise repeated full] [--episodes 256] [--horizon 3] [--batch 16]

At d = 4 (the `--preset`'s timing, env action noise and base policy), an oracle picks every
chunk's noise by search against the true simulator (`arli.experiments.ceiling`): K candidate noises
drawn as a finetuning run's warm-up draws them, each branch played for its own cycle and
`--horizon` more with the base's noise, scored by the summed env reward with the level's dense
shaping plus a bonus for a success, the best committed. K = 1 is the base policy itself. One cell
per (execution, noise, K); its episodes run `--batch` at a time, each batch's keys derived from the
seed, the cell and the batch index alone, so an interrupted call resumes at the next batch and a
cell measured in pieces equals one measured at once; `--episodes` is a cell's target, so a call
with more extends the cells it names. summary.json is written after every batch, under a lock on
`--out` that keeps the levels other calls measure meanwhile (one call per core and level). Each
level's table sets the oracle beside the base policy's success (results/kinetix/base) and the
finetuning matrix's DSRL and ARLI (results/kinetix/finetune_100k); `best` is its highest no-RTC
cell (the line on results/kinetix/compute/compute.png).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
import zlib
from pathlib import Path

import jax
import numpy as np

from arli import checkpoint, mdp, presets, train
from arli.envs import registry
from arli.envs.kinetix import make_kinetix
from arli.experiments import ceiling

MATRIX = Path("results/kinetix/finetune_100k/summary.json")
BASE = Path("results/kinetix/base/summary.json")


def cell_name(execution: str, noise: str, k: int) -> str:
    return f"{execution}/{noise}/K{k}"


def batch_runner(cfg: presets.FinetuneConfig, execution: str, noise: str, oracle: ceiling.OracleConfig, episodes: int):
    """A function key -> [episodes] success of one batch of oracle episodes (compiled on first call)."""
    env = registry.make_env(cfg.env, cfg.env_action_noise)
    score_env = make_kinetix(dataclasses.replace(env.config, dense_reward=True))
    policy, _ = train.load_base_policy(cfg, env)
    spec = mdp.RolloutSpec(timing=dataclasses.replace(cfg.timing, mode="async"),
                           rtc=cfg.rtc if execution == "rtc" else None, rl_state="naive",
                           noise=dataclasses.replace(cfg.noise, kind=noise), b_w=cfg.sac.b_w)
    fn = jax.jit(lambda p, k: ceiling.evaluate(env, spec, p, oracle, k, episodes, score_env=score_env))
    return lambda key: np.asarray(fn(policy, key))


def references(level: str) -> dict:
    """The base policy's success at d = 4 and the 100k matrix's final DSRL / ARLI, where committed."""
    ref = {}
    if BASE.exists():
        tables = json.loads(BASE.read_text())["levels"].get(level, {}).get("by_noise", {})
        for name, table in tables.items():
            if "4" in table:
                ref[f"base ({name.split(' ')[0]})"] = {"naive": table["4"]["async"], "rtc": table["4"]["rtc"],
                                                       "source": str(BASE)}
    if MATRIX.exists():
        rec = json.loads(MATRIX.read_text())["tasks"].get(level, {}).get("methods", {})
        for m in ("dsrl", "arli", "dsrl_rtc", "arli_rtc"):
            if m in rec:
                ref[m] = {"final": rec[m]["final_success_mean"], "stderr": rec[m]["final_success_stderr"],
                          "source": str(MATRIX)}
    return ref


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n", 1)[1])
    p.add_argument("--levels", nargs="+", default=["l/mjc_swimmer", "l/mjc_walker"])
    p.add_argument("--candidates", nargs="+", type=int, default=[1, 16, 256])
    p.add_argument("--execution", nargs="+", default=["naive", "rtc"], choices=["naive", "rtc"])
    p.add_argument("--noise", nargs="+", default=["repeated", "full"], choices=["repeated", "full"])
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--horizon", type=int, default=3, help="lookahead cycles after a candidate's own")
    p.add_argument("--batch", type=int, default=16, help="episodes per jitted call of a new cell (resume granularity)")
    p.add_argument("--preset", default="cpu_kinetix")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/kinetix/ceiling")
    args = p.parse_args()
    base_cfg = presets.get_preset(args.preset)
    out_dir = Path(args.out)
    path = out_dir / "summary.json"
    summary = json.loads(path.read_text()) if path.exists() else {}
    conditions = {"preset": args.preset, "horizon": args.horizon, "seed": args.seed,
                  "timing": dataclasses.asdict(base_cfg.timing), "env_action_noise": base_cfg.env_action_noise,
                  "success_bonus": ceiling.OracleConfig().success_bonus, "rtc": dataclasses.asdict(base_cfg.rtc)}
    if summary.get("conditions") != conditions:
        summary = {"conditions": conditions, "levels": {}}
    summary |= {"benchmark": "kinetix_ceiling", "machine": checkpoint.machine()}
    command = "python " + " ".join(sys.argv)
    summary["commands"] = list(dict.fromkeys([*summary.get("commands", []), command]))
    t_start = time.time()
    for level in args.levels:
        cfg = dataclasses.replace(base_cfg, env=registry.task_env(level))
        rec = summary["levels"].setdefault(level, {"cells": {}})
        for execution in args.execution:
            for noise in args.noise:
                for k in args.candidates:
                    name = cell_name(execution, noise, k)
                    cell = rec["cells"].setdefault(name, {"execution": execution, "noise": noise, "candidates": k,
                                                          "batch": args.batch, "batches": [], "wall_s": 0.0})
                    batch = cell["batch"]  # a cell keeps the batch size its keys were drawn with
                    oracle = ceiling.OracleConfig(candidates=k, horizon=args.horizon)
                    if len(cell["batches"]) * batch >= args.episodes:
                        continue
                    run_batch = batch_runner(cfg, execution, noise, oracle, batch)
                    while len(cell["batches"]) * batch < args.episodes:
                        b = len(cell["batches"])
                        key = jax.random.fold_in(jax.random.PRNGKey(args.seed), zlib.crc32(f"{level}/{name}/{b}".encode()))
                        t0 = time.time()
                        success = run_batch(key)
                        cell["batches"].append(int(success.sum()))
                        cell["commands"] = list(dict.fromkeys([*cell.get("commands", []), command]))  # what made its batches
                        cell["wall_s"] += time.time() - t0
                        _finish(cell)
                        rec["references"] = references(level)
                        rec["best"] = _best(rec)
                        write(summary, out_dir, args.levels)
                        print(f"{level} {name}: {cell['episodes']}/{args.episodes} episodes, success "
                              f"{cell['success']:.3f} +- {cell['stderr']:.3f} ({time.time() - t_start:.0f} s)", flush=True)
    write(summary, out_dir, args.levels)
    print(f"wrote {path}")


def write(summary: dict, out_dir: Path, measuring: list[str]) -> None:
    """summary.json, keeping the levels another call wrote there under the same conditions."""
    path = out_dir / "summary.json"
    with checkpoint.locked(out_dir):
        on_disk = json.loads(path.read_text()) if path.exists() else {}
        if on_disk.get("conditions") == summary["conditions"]:
            for level, rec in on_disk.get("levels", {}).items():
                if level not in measuring:
                    summary["levels"][level] = rec
            summary["commands"] = list(dict.fromkeys([*on_disk.get("commands", []), *summary["commands"]]))
        summary["levels"] = dict(sorted(summary["levels"].items()))
        checkpoint.write_json(path, summary)


def _finish(cell: dict) -> None:
    n = len(cell["batches"]) * cell["batch"]
    s = sum(cell["batches"]) / n
    cell |= {"episodes": n, "success": s, "stderr": float(np.sqrt(s * (1 - s) / n))}


def _best(rec: dict) -> float | None:
    return max((c["success"] for c in rec["cells"].values() if c["execution"] == "naive" and c["batches"]), default=None)


if __name__ == "__main__":
    main()
