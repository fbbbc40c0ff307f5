"""Probe: does longer BC make the Kinetix base policy more robust to delay?

    python benchmarks/kinetix_bc_probe.py --level l/car_launch --work runs/pretrain/l_car_launch_k4_dense1_start8 \
        --epochs 32 --episodes 128

Trains a BC flow policy on the demonstrations of an `arli pretrain` work directory with more epochs
(same architecture as the directory's policy.msgpack) and measures its success under naive
asynchronous, RTC and synchronous execution at d = 0..4 (e = 4, H = 8), as the model cards do
-> results/kinetix/probes/<work>_bc<epochs>.json. The probe's policy is kept beside the shipped one
as policy_e<epochs>.msgpack.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from arli import checkpoint
from arli.experiments.compare import base_success_by_delay, machine
from arli.policies import flow
from arli.presets import FinetuneConfig
from arli.pretrain import demos
from arli.rollout.simulate import RTCConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--level", default="l/mjc_swimmer")
    p.add_argument("--work", default=None, help="pretrain work directory (default runs/pretrain/<level>)")
    p.add_argument("--epochs", type=int, default=32)
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--delays", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    work = Path(args.work or Path("runs/pretrain") / args.level.replace("/", "_"))
    data, _ = demos.load_demos(work / "demos.npz")
    base, _ = flow.load_policy(work / "policy.msgpack")
    t0 = time.time()
    policy, losses = flow.train_bc(base.config, data["obs"], data["actions"], seed=args.seed, epochs=args.epochs)
    path = work / f"policy_e{args.epochs}.msgpack"
    flow.save_policy(path, policy, {"env": f"kinetix/{args.level}", "bc_epochs": args.epochs})
    bc_s = time.time() - t0
    cfg = FinetuneConfig(env=f"kinetix/{args.level}", base_policy=str(path), rtc=RTCConfig("exp", 5.0))
    success = base_success_by_delay(cfg, args.delays, args.episodes, seed=args.seed)
    out = {"benchmark": "kinetix_bc_probe", "command": "python " + " ".join(sys.argv), "machine": machine(),
           "level": args.level, "work": str(work), "demo_chunks": int(data["obs"].shape[0]), "bc_epochs": args.epochs,
           "bc_loss": [float(x) for x in losses], "bc_wall_s": bc_s, "episodes": args.episodes,
           "execution": "repeated N(0, I) noise, e=4, H=8; async (naive), rtc (async + RTC guidance), sync",
           "success_by_delay": success, "wall_s": time.time() - t0}
    print(success)
    checkpoint.write_json(Path("results/kinetix/probes") / f"{work.name}_bc{args.epochs}.json", out)


if __name__ == "__main__":
    main()
