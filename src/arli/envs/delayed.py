"""An environment seen through an observation delay, made Markov by the actions in flight.

`DelayedObs(env, k)` observes `(s_{t-k}, a_{t-k:t})`: the state k steps ago and the k actions
executed since (hold actions before the episode's first step), the "actions" RL state of docs/design.md
section 3 applied to a single-step policy. An expert trained on it acts without fresh feedback for
k steps, so its future actions are predictable from a k-step-old state: demonstrations from it
give a base policy whose chunks stay valid under inference delay. `current_obs(state)` is the
undelayed `s_t` that such demonstrations record.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from arli.envs.base import Env, EnvState, Wrapper


@struct.dataclass
class DelayedState:
    inner: EnvState
    obs_hist: jax.Array  # [k + 1, O]: obs_hist[i] is s_{t-i}
    act_hist: jax.Array  # [k, A]: the last k executed actions, oldest first


@dataclasses.dataclass(frozen=True)
class DelayedObs(Wrapper):
    """`env` observed with a k-step delay plus the k actions in flight (see module docstring)."""

    env: Env
    k: int

    def __post_init__(self):
        if self.k < 0:
            raise ValueError(f"DelayedObs: the delay k must be >= 0, got {self.k}")

    @property
    def obs_dim(self) -> int:
        return self.env.obs_dim + self.k * self.env.action_dim

    def _observe(self, s: DelayedState) -> jax.Array:
        return jnp.concatenate([s.obs_hist[self.k], s.act_hist.reshape(-1)])

    def reset(self, key: jax.Array) -> tuple[DelayedState, jax.Array]:
        inner, obs = self.env.reset(key)
        hold = self.env.hold_action(inner)
        s = DelayedState(inner, jnp.repeat(obs[None], self.k + 1, 0), jnp.repeat(hold[None], self.k, 0))
        return s, self._observe(s)

    def step(self, s: DelayedState, action: jax.Array, key: jax.Array):
        inner, obs, reward, done, info = self.env.step(s.inner, action, key)
        obs_hist = jnp.concatenate([obs[None], s.obs_hist[:-1]], 0)
        act_hist = jnp.concatenate([s.act_hist, jnp.asarray(action, jnp.float32)[None]], 0)[1:]
        s = DelayedState(inner, obs_hist, act_hist)
        return s, self._observe(s), reward, done, info

    def hold_action(self, s: DelayedState) -> jax.Array:
        return self.env.hold_action(s.inner)

    def current_obs(self, s: DelayedState) -> jax.Array:
        """The undelayed observation s_t."""
        return s.obs_hist[0]
