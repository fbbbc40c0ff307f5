"""Probe: does longer BC make the Kinetix base policy more robust to delay?

    python benchmarks/kinetix_bc_probe.py --level l/mjc_swimmer --epochs 32 --episodes 64

Trains a BC flow policy on `arli pretrain`'s demonstrations with more epochs and measures its
success under naive asynchronous execution at several delays -> results/kinetix/probes/.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

from arli import checkpoint
from arli.agents.dsrl import NoiseConfig
from arli.config import Timing
from arli.envs import registry
from arli.experiments.compare import machine
from arli.policies import flow
from arli.pretrain import demos
from arli.rollout import simulate as sim


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--level", default="l/mjc_swimmer")
    p.add_argument("--epochs", type=int, default=32)
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--delays", type=int, nargs="+", default=[0, 1, 2, 4])
    args = p.parse_args()
    work = Path("runs/pretrain") / args.level.replace("/", "_")
    data, _ = demos.load_demos(work / "demos.npz")
    base, _ = flow.load_policy(work / "policy.msgpack")
    t0 = time.time()
    policy, losses = flow.train_bc(base.config, data["obs"], data["actions"], seed=0, epochs=args.epochs)
    flow.save_policy(work / f"policy_e{args.epochs}.msgpack", policy, {"bc_epochs": args.epochs})
    env = registry.make_env(f"kinetix/{args.level}")
    success = {}
    for d in args.delays:
        spec = sim.RolloutSpec(timing=Timing(8, 4, d, min(1, d)), rl_state="naive", noise=NoiseConfig("repeated"))
        f = jax.jit(lambda pol, k, spec=spec: sim.evaluate(env, spec, pol, None, "base", k, args.episodes))
        success[str(d)] = float(f(policy, jax.random.PRNGKey(d)))
        print(d, success[str(d)], flush=True)
    out = {"benchmark": "kinetix_bc_probe", "command": "python " + " ".join(sys.argv), "machine": machine(),
           "level": args.level, "bc_epochs": args.epochs, "bc_loss": [float(x) for x in losses],
           "episodes": args.episodes, "execution": "async, repeated N(0, I) noise, e=4, H=8",
           "success_by_delay": success, "wall_s": time.time() - t0}
    checkpoint.write_json(Path("results/kinetix/probes") / f"{args.level.replace('/', '_')}_bc{args.epochs}.json", out)


if __name__ == "__main__":
    main()
