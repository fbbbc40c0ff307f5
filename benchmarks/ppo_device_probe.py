"""Probe: is a PPO expert the same for the same seed, and for the same seed on another device count
or on another number of CPU cores?

    python benchmarks/ppo_device_probe.py --level l/mjc_swimmer --devices 1 1 2 2
    python benchmarks/ppo_device_probe.py --devices 2 2 2 2 --cpus 0 0 0,1 0,1 --num-envs 256 --num-steps 64 \
        --iterations 2 --out results/kinetix/probes/ppo_cores.json

Each entry of `--devices` trains a short PPO expert (same config, same seed) in its own process
under `XLA_FLAGS=--xla_force_host_platform_device_count=N`; with N > 1 `arli.pretrain.ppo` shards
the env batch over the devices. Each run reports a checksum of the trained parameters (the sum of
their absolute values in float64) -> results/kinetix/probes/ppo_devices.json. Equal checksums for
equal N and different ones across N mean a run is reproducible only at the device count it ran on.
`--cpus` pins each run to a CPU list (`taskset -c`), so that runs of one device count on one core
and on two can be compared: XLA sizes its CPU thread pool by the cores a process may use.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from arli import checkpoint
from arli.checkpoint import machine

CHILD = """
import json, sys, jax, numpy as np
from flax import nnx
from arli.envs.registry import make_env
from arli.pretrain import ppo
level, envs, steps, iters, seed = sys.argv[1], *map(int, sys.argv[2:])
cfg = ppo.PPOConfig(total_timesteps=envs * steps * iters, num_envs=envs, num_steps=steps)
model, hist = ppo.train_ppo(make_env("kinetix/" + level), cfg, seed=seed, progress=False)
leaves = jax.tree_util.tree_leaves(nnx.state(model))
print(json.dumps({"devices": jax.device_count(),
                  "checksum": float(sum(np.abs(np.asarray(x)).astype(np.float64).sum() for x in leaves)),
                  "value_loss": hist["train/value_loss"][-1]}))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--level", default="l/mjc_swimmer")
    p.add_argument("--devices", type=int, nargs="+", default=[1, 1, 2, 2])
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--num-steps", type=int, default=32)
    p.add_argument("--iterations", type=int, default=4)
    p.add_argument("--cpus", nargs="+", default=None,
                   help="a `taskset -c` CPU list per entry of --devices (default: unpinned)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/kinetix/probes/ppo_devices.json")
    args = p.parse_args()
    cpus = args.cpus or [None] * len(args.devices)
    if len(cpus) != len(args.devices):
        p.error(f"--cpus needs one CPU list per entry of --devices ({len(args.devices)}), got {len(cpus)}")
    runs = []
    for n, c in zip(args.devices, cpus):
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={n}"}
        pin = ["taskset", "-c", c] if c else []
        proc = subprocess.run([*pin, sys.executable, "-c", CHILD, args.level, str(args.num_envs), str(args.num_steps),
                               str(args.iterations), str(args.seed)], env=env, capture_output=True, text=True)
        if proc.returncode:
            sys.exit(f"the PPO run on {n} device(s) failed:\n{proc.stderr[-2000:]}")
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]) | ({"cpus": c} if c else {}))
        print(runs[-1], flush=True)
    by_n: dict[int, set[float]] = {}
    for r in runs:
        by_n.setdefault(r["devices"], set()).add(r["checksum"])
    by_setting: dict[tuple, set[float]] = {}
    for r in runs:
        by_setting.setdefault((r["devices"], r.get("cpus")), set()).add(r["checksum"])
    out = {
        "command": checkpoint.command_line(), "machine": machine(), "level": args.level, "seed": args.seed,
        "ppo": {"num_envs": args.num_envs, "num_steps": args.num_steps, "iterations": args.iterations},
        "runs": runs,
        "reproducible_per_device_count": all(len(v) == 1 for v in by_n.values()),
        "same_across_device_counts": len({c for v in by_n.values() for c in v}) == 1,
    }
    if args.cpus:
        out["reproducible_per_setting"] = all(len(v) == 1 for v in by_setting.values())
    checkpoint.write_json(Path(args.out), out)
    print(f"-> {args.out}: reproducible per device count {out['reproducible_per_device_count']}, "
          f"same across device counts {out['same_across_device_counts']}"
          + (f", reproducible per (devices, cpus) {out['reproducible_per_setting']}" if args.cpus else ""))


if __name__ == "__main__":
    main()
