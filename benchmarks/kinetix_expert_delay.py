"""Probe: how delay-sensitive is the level itself? The PPO expert acting on k-step-old observations.

    python benchmarks/kinetix_expert_delay.py --level l/mjc_swimmer --episodes 256

The expert of `arli pretrain` (runs/pretrain/<level>/expert.msgpack) picks its mean action from
s_{t-k} at every step (no chunking; the first k steps see s_0), with the env's Gaussian action
noise 0.1 as for the demonstrations; success over one episode per env -> results/kinetix/probes/.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from arli import checkpoint
from arli.envs.kinetix import KinetixConfig, make_kinetix
from arli.checkpoint import machine
from arli.pretrain import ppo


def stale_success(env, model, num_envs: int, k: int, key: jax.Array, history: int) -> jax.Array:
    """Success rate of the deterministic expert acting on s_{t-k}."""
    k0, key = jax.random.split(key)
    state, obs = jax.vmap(env.reset)(jax.random.split(k0, num_envs))
    hist = jnp.repeat(obs[None], history, 0)  # hist[i]: the observation of i steps ago

    def body(c, kk):
        state, hist, alive, solved = c
        mean, _, _ = model(hist[k])
        state, o, _, done, info = jax.vmap(env.step)(state, jnp.clip(mean, -1.0, 1.0), jax.random.split(kk, num_envs))
        solved = solved | (alive & info["success"])
        return (state, jnp.concatenate([o[None], hist[:-1]], 0), alive & ~done, solved), None

    init = (state, hist, jnp.ones(num_envs, bool), jnp.zeros(num_envs, bool))
    (_, _, _, solved), _ = jax.lax.scan(body, init, jax.random.split(key, env.max_steps))
    return solved.mean()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--level", default="l/mjc_swimmer")
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--delays", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    work = Path("runs/pretrain") / args.level.replace("/", "_")
    model, _, meta = ppo.load_expert(work / "expert.msgpack")
    env = make_kinetix(KinetixConfig(level=args.level, action_noise=0.1))
    t0 = time.time()
    run = jax.jit(stale_success, static_argnums=(0, 2, 3, 5))
    history = max(args.delays) + 1
    success = {str(k): float(run(env, model, args.episodes, k, jax.random.PRNGKey(args.seed), history)) for k in args.delays}
    out = {
        "benchmark": "kinetix_expert_delay", "command": "python " + " ".join(sys.argv), "machine": machine(),
        "level": args.level, "episodes": args.episodes, "seed": args.seed, "expert_env_steps": meta.get("env_steps"),
        "execution": "deterministic expert on s_{t-k}, every step, env action noise 0.1",
        "success_by_observation_delay": success, "wall_s": time.time() - t0,
    }
    path = Path("results/kinetix/probes") / f"{args.level.replace('/', '_')}_expert_delay.json"
    checkpoint.write_json(path, out)
    print(success, f"-> {path}")


if __name__ == "__main__":
    main()
