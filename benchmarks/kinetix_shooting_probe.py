"""Probe: how often random open-loop sequences solve a level, and how robust the solutions are.

    python benchmarks/kinetix_shooting_probe.py --level l/car_launch \
        --solutions runs/pretrain/l_car_launch_k4_dense1_start8/shooting.npz

One batch of fresh random sequences (as `arli.pretrain.search.shoot` samples them; another seed
than the pipeline's) gives the fractions that solve and that touch the hazard. Then each stored
solution is replayed with Gaussian perturbations of its actions (std `--eps`, `--repeats` draws
each, no env noise) -> the fraction of perturbed replays that still solve
-> results/kinetix/probes/<level>_shooting.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from arli import checkpoint
from arli.envs.kinetix import KinetixConfig, make_kinetix
from arli.checkpoint import machine
from arli.pretrain import search


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--level", default="l/car_launch")
    p.add_argument("--solutions", required=True, help="shooting.npz of an `arli pretrain --expert-start-solutions` run")
    p.add_argument("--batch", type=int, default=1024)
    p.add_argument("--eps", type=float, nargs="+", default=[1e-4, 1e-3, 1e-2, 1e-1])
    p.add_argument("--repeats", type=int, default=16)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default=None)
    args = p.parse_args()
    if not Path(args.solutions).exists():
        raise SystemExit(f"{args.solutions} does not exist; run `arli pretrain kinetix/{args.level} --expert-start-solutions 8` first")
    env = make_kinetix(KinetixConfig(level=args.level))
    run = jax.jit(jax.vmap(lambda a: search._outcomes(env, a)))
    t0 = time.time()
    fresh = search._sample(jax.random.PRNGKey(args.seed), args.batch, env.max_steps, 16, env.action_dim)
    solved, _, failed = jax.device_get(run(fresh))
    with np.load(args.solutions) as f:
        actions = jnp.asarray(f["actions"])
    exact = np.asarray(run(actions)[0])
    perturbed = {}
    for i, eps in enumerate(args.eps):
        noise = eps * jax.random.normal(jax.random.fold_in(jax.random.PRNGKey(args.seed), i), (args.repeats,) + actions.shape)
        s = np.asarray(run((actions[None] + noise).reshape((-1,) + actions.shape[1:]))[0]).reshape(args.repeats, -1)
        perturbed[f"{eps:g}"] = s.mean(0).tolist()
        print(f"eps {eps:g}: still solving {s.mean():.3f}", flush=True)
    out = {
        "benchmark": "kinetix_shooting_probe", "level": args.level, "command": "python " + " ".join(sys.argv),
        "machine": machine(), "seed": args.seed,
        "random_sequences": {"tried": args.batch, "solved_fraction": float(solved.mean()), "hazard_fraction": float(failed.mean())},
        "solutions": args.solutions, "exact_replay_solves": exact.tolist(),
        "perturbed_replay_solve_fraction": perturbed, "repeats": args.repeats, "wall_s": time.time() - t0,
    }
    path = Path(args.out or f"results/kinetix/probes/{args.level.replace('/', '_')}_shooting.json")
    checkpoint.write_json(path, out)
    print(json.dumps(out["random_sequences"]), f"-> {path}")


if __name__ == "__main__":
    main()
