"""A LeRobot VLA's base table on AlohaTransferCube, served by `arli serve --backend lerobot` and
driven through the host engine's step clock -> results/vla/base.json.

    python benchmarks/vla_base.py --policy-path runs/vla/smolvla_cpu/policy [--delays 0 10 20] \
        [--episodes 100] [--noise full] [--server-cpu 1] [--out results/vla/base.json]

The server runs in its own process (pinned to `--server-cpu`), exactly as a user serves a LeRobot
checkpoint; this process runs the MuJoCo task and the step clock (`cpu_aloha`'s timing: H = 50,
e = 25, its RTC prefix weights and guidance weight) with `base_server` set, so each decision sends
the env's view (top camera as uint8, joint state, the task string) to the VLA and the noise `w` it
denoises from. Each cell is the success over `--episodes` fresh episodes at one d, naive
asynchronous and RTC execution, the noise drawn as the policy's own sampler does (`--noise full`,
N(0, I) over the whole `[50, 32]` chunk noise) or as pi_rl's warm-up (`--noise repeated`,
`cpu_aloha`'s N(0, 0.3^2) 32-dim repeated noise). The JSON is rewritten after every cell; cells
already in `--out` for the same checkpoint (SHA-256 of its weights), episodes and noise are kept,
so an interrupted call resumes.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path

from arli import checkpoint, presets
from arli.agents import dsrl
from arli.experiments.compare import base_success_by_delay
from arli.pretrain.aloha_dataset import TASK
from arli.runtime import server


def digest(policy_path: str) -> str:
    return hashlib.sha256((Path(policy_path) / "model.safetensors").read_bytes()).hexdigest()


def check_policy_path(policy_path: str) -> None:
    """Exit with what to do unless `policy_path` is a LeRobot checkpoint directory."""
    if not (Path(policy_path) / "config.json").exists():
        raise SystemExit(f"{policy_path} is not a LeRobot checkpoint directory (no config.json): "
                         "benchmarks/vla_train.py writes one to <out>/policy")


def serve(policy_path: str, port: int, cpu: int | None):
    """`arli serve --backend lerobot` on the checkpoint at `policy_path`, on the CPU with one torch
    thread (pinned to core `cpu` if given), offline; returned once it serves."""
    check_policy_path(policy_path)
    return server.spawn(["--backend", "lerobot", "--policy-path", policy_path, "--task", TASK, "--port", str(port),
                         "--device", "cpu"], cpu=cpu, env=dict(os.environ, HF_HUB_OFFLINE="1", OMP_NUM_THREADS="1"))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--policy-path", required=True, help="a LeRobot checkpoint directory (benchmarks/vla_train.py's <out>/policy)")
    p.add_argument("--delays", nargs="+", type=int, default=[0, 10, 20])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--noise", choices=["full", "repeated"], default="full")
    p.add_argument("--executions", nargs="+", default=["async", "rtc"], choices=["async", "rtc", "sync"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--server-cpu", type=int, default=None, help="core to pin the server to")
    p.add_argument("--out", default="results/vla/base.json")
    args = p.parse_args(argv)
    check_policy_path(args.policy_path)  # before its weights are hashed

    base = presets.get_preset("cpu_aloha")
    noise = dsrl.NoiseConfig(kind="full", base_sigma=1.0) if args.noise == "full" else base.noise
    act_mode = "base" if args.noise == "full" else "warmup"
    cfg = dataclasses.replace(base, noise=noise, base_server=f"127.0.0.1:{args.port}")
    sha = digest(args.policy_path)
    out_path = Path(args.out)
    old = json.loads(out_path.read_text()) if out_path.exists() else {}
    same = old.get("policy_sha256") == sha and old.get("episodes") == args.episodes and old.get("noise") == args.noise
    cells = old.get("success", {}) if same else {}
    record = {
        "benchmark": "vla_base", "command": "python benchmarks/" + checkpoint.command_line(),
        "machine": checkpoint.machine(), "policy_path": args.policy_path, "policy_sha256": sha,
        "env": cfg.env, "timing": dataclasses.asdict(cfg.timing), "rtc": dataclasses.asdict(cfg.rtc),
        "noise": args.noise, "noise_config": dataclasses.asdict(noise), "act_mode": act_mode,
        "episodes": args.episodes, "seed": args.seed, "success": cells,
        "wall_s": old.get("wall_s", 0.0) if same else 0.0, "commands": (old.get("commands", []) if same else []),
    }
    record["commands"].append(record["command"])
    proc = serve(args.policy_path, args.port, args.server_cpu)
    try:
        for d in args.delays:
            for ex in args.executions:
                if ex in cells.get(str(d), {}):
                    print(f"d={d} {ex}: {cells[str(d)][ex]:.3f} (kept)", flush=True)
                    continue
                t0 = time.time()
                row = base_success_by_delay(cfg, [d], args.episodes, seed=args.seed, act_mode=act_mode, executions=(ex,))
                cells.setdefault(str(d), {})[ex] = row[str(d)][ex]
                record["wall_s"] += time.time() - t0
                checkpoint.write_json(out_path, record)
                print(f"d={d} {ex}: {row[str(d)][ex]:.3f} over {args.episodes} episodes ({time.time() - t0:.0f} s)", flush=True)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    checkpoint.write_json(out_path, record)


if __name__ == "__main__":
    main()
