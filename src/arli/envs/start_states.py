"""An environment whose resets sometimes start from given states instead of the level's start.

`StartStates(env, states, obs, prob)` resets, with probability `prob`, to a state drawn uniformly
from a pool (a pytree of env states with a leading axis, and their observations), and otherwise
calls `env.reset`. Resetting along a demonstration that solves the task is the "learning from a
single demonstration" remedy for sparse, deceptive levels (Salimans & Chen, 2018): episodes that
start late on the demonstration reach the goal under exploration noise, their value propagates
back to earlier states, and the policy learns to reach them from the level's own start.

Identity-hashed (the pool is arrays), so it can be a static argument of `jax.jit`; the pool enters
compiled programs as a constant.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from arli.envs.base import Env, Wrapper


@dataclasses.dataclass(frozen=True, eq=False)
class StartStates(Wrapper):
    """`env` reset to a pool state with probability `prob` (see module docstring)."""

    env: Env
    states: Any
    obs: jax.Array
    prob: float = 0.5

    def __post_init__(self):
        n = self.obs.shape[0]
        if n < 1:
            raise ValueError("StartStates: the pool of start states is empty")
        if self.obs.shape[1:] != (self.env.obs_dim,):
            raise ValueError(f"StartStates: pool observations have shape {self.obs.shape[1:]}, "
                             f"expected ({self.env.obs_dim},)")
        bad = [x.shape for x in jax.tree_util.tree_leaves(self.states) if x.shape[:1] != (n,)]
        if bad:
            raise ValueError(f"StartStates: every pool state leaf needs a leading axis of {n}, got {bad[:3]}")
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"StartStates: prob must be in [0, 1], got {self.prob}")

    def reset(self, key: jax.Array):
        k_env, k_pick, k_index = jax.random.split(key, 3)
        state, obs = self.env.reset(k_env)
        i = jax.random.randint(k_index, (), 0, self.obs.shape[0])
        pick = jax.random.uniform(k_pick) < self.prob
        state = jax.tree_util.tree_map(lambda a, pool: jnp.where(pick, pool[i], a), state, self.states)
        return state, jnp.where(pick, self.obs[i], obs)
