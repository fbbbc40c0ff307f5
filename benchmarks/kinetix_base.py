"""Base policies on Kinetix levels across delays: sync, naive async and RTC execution, d = 0..4, e = 4.

    python benchmarks/kinetix_base.py [--levels l/mjc_swimmer ...] [--episodes 512]

Writes results/kinetix/base/summary.json and summary.png. The RTC pipeline evaluated 2048
episodes per point; the CPU default here is 512 (stated in the file). Levels of an earlier
summary.json with the same episode count are kept, so levels can be measured one call at a time;
each level records its command and the SHA-256 of the policy file it measured.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path


from arli import checkpoint, presets
from arli.envs.registry import base_policy_path
from arli.experiments import plots
from arli.experiments.compare import base_success_by_delay, machine
from arli.rollout.simulate import RTCConfig


def _from_pretrain(pretrain_dir: Path, level: str, shipped: Path, episodes: int):
    """The success table `arli pretrain` measured for the same policy file and episode count, if any."""
    name = level.replace("/", "_").replace(".json", "")
    for d in [pretrain_dir / name, *sorted(pretrain_dir.glob(f"{name}_k*"))]:  # plain and delayed-expert pipelines
        f, policy = d / "base_success_by_delay.json", d / "policy.msgpack"
        if f.exists() and policy.exists() and policy.read_bytes() == shipped.read_bytes():
            rec = json.loads(f.read_text())
            if rec.get("episodes") == episodes:
                return rec["success"]
    return None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--levels", nargs="+", default=["l/mjc_swimmer", "l/mjc_walker", "l/car_launch"])
    p.add_argument("--episodes", type=int, default=512)
    p.add_argument("--out", default="results/kinetix/base")
    p.add_argument("--pretrain-dir", default="runs/pretrain",
                   help="reuse `arli pretrain`'s measurement when it evaluated this very policy with as many episodes")
    args = p.parse_args()
    out = {"benchmark": "kinetix_base", "command": "python " + " ".join(sys.argv), "machine": machine(),
           "episodes": args.episodes, "e": 4, "H": 8, "noise": "repeated N(0, I)", "levels": {}, "missing": []}
    outdir = Path(args.out)
    previous = json.loads((outdir / "summary.json").read_text()) if (outdir / "summary.json").exists() else {}
    if previous.get("episodes") == args.episodes:  # keep the other levels of an earlier call
        out["levels"] = {k: {"command": previous.get("command"), **v}
                         for k, v in previous.get("levels", {}).items() if k not in args.levels}
        out["missing"] = [m for m in previous.get("missing", []) if m["level"] not in args.levels]
    for level in args.levels:
        env = f"kinetix/{level}"
        try:
            path = base_policy_path(env)
        except FileNotFoundError as err:
            out["missing"].append({"level": level, "reason": str(err)})
            continue
        cfg = presets.FinetuneConfig(env=env, rtc=RTCConfig("exp", 5.0))
        success = _from_pretrain(Path(args.pretrain_dir), level, path, args.episodes)
        if success is None:
            success = base_success_by_delay(cfg, range(5), args.episodes)
        out["levels"][level] = {"policy": path.name, "policy_sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                                "command": out["command"], "success": success}
        print(level, out["levels"][level]["success"], flush=True)
    out["missing"] = [m for m in out["missing"] if m["level"] not in out["levels"]]
    checkpoint.write_json(outdir / "summary.json", out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(len(out["levels"]), 1)
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n, 3.6), squeeze=False)
    for ax, (level, r) in zip(axes[0], out["levels"].items()):
        ds = sorted(r["success"], key=int)
        for k in ("sync", "async", "rtc"):
            ax.plot([int(d) for d in ds], [r["success"][d][k] for d in ds], "o-", label=k)
        ax.set_ylim(0, 1)
        plots.style(ax, "inference delay d", "base success", level)
    plots.save(fig, outdir / "summary.png")
    print(f"wrote {outdir}/summary.json")


if __name__ == "__main__":
    main()
