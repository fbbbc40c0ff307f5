"""Random shooting for open-loop action sequences that solve a deterministic level.

Kinetix physics and resets are deterministic, so a sequence of actions either solves the level from
its start or does not. `shoot` samples piecewise-constant sequences (`segments` equal pieces, each
action dimension -1, 0 or +1 with equal odds), rolls them all as one vmapped program (the batch
sharded over the host devices), and keeps the ones that reach the goal, until `num_solutions` are
found or `max_batches` batches are spent (stats: the fractions solved and failed, i.e. touched
the hazard). On l/car_launch about 1.5 in 1000 such sequences solve (and about 99% touch the
hazard), while PPO from the start learns to stand still at the gap's edge. The solutions are
knife-edge (`benchmarks/kinetix_shooting_probe.py`), too fragile to imitate, so they seed PPO's
resets instead (`arli.envs.start_states`). `trajectory_states` replays them in the
expert's env and returns the states they pass through.
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np


def _outcomes(env, actions: jax.Array):
    """actions [T, A] from the level's start (no noise) -> (solved, step of the episode's end,
    ended with a negative reward: on Kinetix, touched the hazard)."""
    state, _ = env.reset(jax.random.PRNGKey(0))

    def body(c, a):
        state, done, solved, failed, end = c
        nxt, _, r, d, info = env.step(state, a, jax.random.PRNGKey(0))
        state = jax.tree_util.tree_map(lambda x, y: jnp.where(done, x, y), state, nxt)
        solved = solved | (~done & info["success"])
        failed = failed | (~done & d & (r < 0) & ~info["success"])
        end = jnp.where(done, end, end + 1)
        return (state, done | d, solved, failed, end), None

    init = (state, jnp.array(False), jnp.array(False), jnp.array(False), jnp.array(0))
    (_, _, solved, failed, end), _ = jax.lax.scan(body, init, actions)
    return solved, end, failed


def _sample(key, batch: int, steps: int, segments: int, action_dim: int) -> jax.Array:
    values = jax.random.randint(key, (batch, segments, action_dim), -1, 2).astype(jnp.float32)
    return jnp.repeat(values, -(-steps // segments), axis=1)[:, :steps]


def shoot(env, seed: int, num_solutions: int, batch: int = 1024, segments: int = 16,
          max_batches: int = 64, log=print) -> tuple[np.ndarray, np.ndarray, dict]:
    """Solving sequences -> (actions [n, T, A], episode lengths [n], stats). Seeded; n may fall
    short of `num_solutions` when `max_batches` is reached (stats say how many were tried)."""
    if num_solutions < 1 or batch < 1 or segments < 1:
        raise ValueError("shoot: num_solutions, batch and segments must be >= 1")
    devices = jax.devices()
    if batch % len(devices):
        raise ValueError(f"shoot: batch {batch} must be divisible by the {len(devices)} host devices")
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("b",)), jax.sharding.PartitionSpec("b"))
    run = jax.jit(jax.vmap(lambda a: _outcomes(env, a)))
    key = jax.random.PRNGKey(seed)
    found, lengths, tried, failed, t0 = [], [], 0, 0, time.time()
    for b in range(max_batches):
        actions = _sample(jax.random.fold_in(key, b), batch, env.max_steps, segments, env.action_dim)
        solved, end, fail = jax.device_get(run(jax.device_put(actions, sharding)))
        tried, failed = tried + batch, failed + int(fail.sum())
        idx = np.flatnonzero(solved)
        found += [np.asarray(actions[i]) for i in idx]
        lengths += [int(end[i]) for i in idx]
        log(f"  shooting batch {b + 1}: {len(idx)} solved ({len(found)}/{num_solutions} so far, {time.time() - t0:.0f} s)")
        if len(found) >= num_solutions:
            break
    stats = {"tried": tried, "solved": len(found), "solve_fraction": len(found) / tried, "failed_fraction": failed / tried,
             "solutions": min(len(found), num_solutions), "segments": segments, "wall_s": time.time() - t0, "seed": seed}
    found, lengths = found[:num_solutions], lengths[:num_solutions]
    if not found:
        return np.zeros((0, env.max_steps, env.action_dim), np.float32), np.zeros((0,), np.int64), stats
    return np.stack(found).astype(np.float32), np.asarray(lengths), stats


def trajectory_states(env, actions: np.ndarray, lengths: np.ndarray):
    """The states (and observations) of `env` at steps 0 .. length-1 of each sequence, replayed
    without noise from the level's start -> (states pytree [N, ...], obs [N, O])."""

    def replay(a):
        state, obs = env.reset(jax.random.PRNGKey(0))

        def body(c, a_t):
            state, obs = c
            nxt, nobs, *_ = env.step(state, a_t, jax.random.PRNGKey(0))
            return (nxt, nobs), (state, obs)

        return jax.lax.scan(body, (state, obs), a)[1]

    states, obs = jax.jit(jax.vmap(replay))(jnp.asarray(actions))
    keep = np.concatenate([i * actions.shape[1] + np.arange(n) for i, n in enumerate(lengths)])
    flat = lambda x: jnp.reshape(x, (-1,) + x.shape[2:])[keep]
    return jax.tree_util.tree_map(flat, states), flat(obs)
