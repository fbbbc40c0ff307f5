"""Base policies on Kinetix levels across delays: sync, naive async and RTC execution, d = 0..4, e = 4,
under the conditions a finetuning run starts from.

    python benchmarks/kinetix_base.py [--levels l/mjc_swimmer ...] [--episodes 512] [--noise repeated full]

Each cell is the base policy's success over `--episodes` fresh episodes with the `--preset`'s env
action noise (cpu_kinetix: 0.1, RTC's benchmark) and first-chunk rule, drawing its noise `w` as
the finetuning warm-up does (N(0, 1) clipped into pi_rl's support +-0.999 b_w; `loop.start_mode`),
once per noise parametrisation in `--noise` (repeated: one action-sized vector along the chunk,
the paper's; full: the whole chunk). `--normal` adds the base's own noise (repeated; N(0, I)
unless the preset's `noise.base_sigma` says otherwise) for reference.
`success` is the repeated warm-up table (what the finetuning matrix starts from); `by_noise` holds
every table measured. Writes results/kinetix/base/summary.json and summary.png after every delay
measured. Cells of an earlier summary.json with the same episode count, preset and RTC setting are
kept (other levels; for the same policy file, the delays already measured), so a long table can be
measured a few delays or one level per call, and an interrupted call resumes where it stopped: each
delay's episodes draw their keys from the seed and d alone, so a table measured in pieces equals one
measured at once. Calls measuring other levels may run at once into the same `--out` (one per core):
each write takes a lock on the folder and keeps the levels the others wrote meanwhile. Each level
records the commands that measured it and the SHA-256 of its policy file.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

from arli import checkpoint, presets, train
from arli.agents import dsrl
from arli.envs import registry
from arli.envs.registry import base_policy_path
from arli.experiments import plots
from arli.checkpoint import machine
from arli.experiments.compare import base_success_by_delay


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--levels", nargs="+", default=["l/mjc_swimmer", "l/mjc_walker", "l/car_launch"])
    p.add_argument("--episodes", type=int, default=512)
    p.add_argument("--preset", default="cpu_kinetix", help="the finetuning preset whose start conditions are measured")
    p.add_argument("--noise", nargs="+", default=["repeated", "full"], choices=["repeated", "full"])
    p.add_argument("--normal", action="store_true", help="also measure plain N(0, I) repeated noise")
    p.add_argument("--delays", nargs="+", type=int, default=[0, 1, 2, 3, 4])
    p.add_argument("--out", default="results/kinetix/base")
    p.add_argument("--base-policy", default=None, help="a base policy file instead of the level's shipped one")
    p.add_argument("--rtc-beta", type=float, default=None, help="RTC's largest guidance weight instead of the preset's")
    args = p.parse_args()
    base_cfg = dataclasses.replace(presets.get_preset(args.preset), method="dsrl")
    if args.rtc_beta is not None:
        base_cfg = dataclasses.replace(base_cfg, rtc=dataclasses.replace(base_cfg.rtc, beta=args.rtc_beta))
    out = {"benchmark": "kinetix_base", "command": "python " + " ".join(sys.argv), "machine": machine(),
           "episodes": args.episodes, "preset": args.preset, "e": base_cfg.timing.e, "H": base_cfg.timing.H,
           "env_action_noise": base_cfg.env_action_noise, "first_chunk": base_cfg.timing.first_chunk,
           "rtc": dataclasses.asdict(base_cfg.rtc),
           "noise": train.start_noise_description(base_cfg), "levels": {}, "missing": []}
    outdir = Path(args.out)
    previous = _read(outdir)
    if same_conditions(previous, out):  # its cells stay valid
        out["levels"] = previous.get("levels", {})
        out["missing"] = [m for m in previous.get("missing", []) if m["level"] not in args.levels]
    for level in args.levels:
        env = registry.task_env(level)
        try:
            path = base_policy_path(env, args.base_policy)
        except FileNotFoundError as err:
            out["missing"].append({"level": level, "reason": str(err)})
            continue
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
        record = out["levels"].get(level, {})
        if record.get("policy_sha256") != sha:  # another policy: measure this level afresh
            record = {}
        commands = record.get("commands", [record["command"]] if "command" in record else [])
        record = {"policy": path.name, "policy_sha256": sha, "commands": list(dict.fromkeys([*commands, out["command"]])),
                  "by_noise": record.get("by_noise", {}), "wall_s": record.get("wall_s", 0.0)}
        out["levels"][level] = record
        runs = [(kind, "warmup") for kind in args.noise] + ([("repeated", "base")] if args.normal else [])
        for kind, mode in runs:
            cfg = dataclasses.replace(base_cfg, env=env, base_policy=args.base_policy,
                                      noise=dataclasses.replace(base_cfg.noise, kind=kind))
            name = train.start_noise_description(cfg) if mode == "warmup" else f"{kind} {dsrl.base_noise_name(cfg.noise)}, unclipped"
            table = record["by_noise"].setdefault(name, {})
            for d in args.delays:
                if str(d) in table:
                    continue
                t0 = time.time()
                table.update(base_success_by_delay(cfg, [d], args.episodes, act_mode=mode))
                record["by_noise"][name] = table = dict(sorted(table.items(), key=lambda kv: int(kv[0])))
                record["wall_s"] += time.time() - t0
                write(out, outdir, args.levels)  # each finished delay is kept
                print(level, name, f"d={d}", json.dumps(table[str(d)]), flush=True)
    write(out, outdir, args.levels)
    plot(out, outdir / "summary.png")
    print(f"wrote {outdir}/summary.json")


def _read(outdir: Path) -> dict:
    path = outdir / "summary.json"
    return json.loads(path.read_text()) if path.exists() else {}


def same_conditions(a: dict, b: dict) -> bool:
    """Whether two summaries' cells were measured alike (episodes, preset, RTC), so one keeps the other's."""
    return (a.get("episodes"), a.get("preset"), a.get("rtc", b["rtc"])) == (b["episodes"], b["preset"], b["rtc"])


def write(out: dict, outdir: Path, measuring: list[str]) -> None:
    """summary.json, each level's `success` derived as its first table (the repeated warm-up one).
    Under an exclusive lock on `outdir`, the levels (and missing levels) that another call wrote
    there since this one started are kept beside `measuring`, this call's own."""
    with checkpoint.locked(outdir):
        on_disk = _read(outdir)
        if same_conditions(on_disk, out):
            for level, record in on_disk.get("levels", {}).items():
                if level not in measuring:
                    out["levels"][level] = record
            out["missing"] += [m for m in on_disk.get("missing", [])
                               if m["level"] not in measuring and m not in out["missing"]]
        out["levels"] = dict(sorted(out["levels"].items()))
        out["missing"] = [m for m in out["missing"] if m["level"] not in out["levels"]]
        for record in out["levels"].values():
            if record.get("by_noise"):
                record["success"] = next(iter(record["by_noise"].values()))
        checkpoint.write_json(outdir / "summary.json", out)


def plot(out: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(len(out["levels"]), 1)
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n, 3.6), squeeze=False)
    for ax, (level, r) in zip(axes[0], out["levels"].items()):
        for style, (name, table) in zip(("o-", "s--", "^:"), r.get("by_noise", {"": r["success"]}).items()):
            ds = sorted(table, key=int)
            for color, k in zip(("C0", "C1", "C2"), ("sync", "async", "rtc")):
                label = f"{k} ({name.split(' ')[0]})" if name else k
                ax.plot([int(d) for d in ds], [table[d][k] for d in ds], style, color=color, label=label)
        ax.set_ylim(0, 1)
        plots.style(ax, "inference delay d", "base success", level)
    plots.save(fig, path)


if __name__ == "__main__":
    main()
