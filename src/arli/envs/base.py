"""The environment protocol every pure-JAX task implements (single environment; callers vmap).

An environment is a frozen, hashable dataclass (so it can be a static argument of `jax.jit`) with
pure functions over an explicit state pytree:

    reset(key) -> (state, obs)                        obs: [obs_dim] float32
    step(state, action, key) -> (state, obs, reward, done, info)
        action: [action_dim]; reward: float32 scalar; done: bool scalar (terminal or time-out);
        info: {"success": bool scalar, "truncated": bool scalar}
    hold_action(state) -> [action_dim]                what the robot does while it holds
                                                      (zeros for velocity/torque control)

`success` is true on the step the task is solved (the episode then ends); `truncated` is true on a
time-out step that is not a success.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax

EnvState = Any


class Env(Protocol):
    """A pure-JAX single environment (see module docstring)."""

    obs_dim: int
    action_dim: int
    max_steps: int

    def reset(self, key: jax.Array) -> tuple[EnvState, jax.Array]: ...

    def step(
        self, state: EnvState, action: jax.Array, key: jax.Array
    ) -> tuple[EnvState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]: ...

    def hold_action(self, state: EnvState) -> jax.Array: ...


class Wrapper:
    """Delegates the protocol to `self.env` (a field of the subclass); a wrapper overrides what it
    changes."""

    env: Env

    @property
    def obs_dim(self) -> int:
        return self.env.obs_dim

    @property
    def action_dim(self) -> int:
        return self.env.action_dim

    @property
    def max_steps(self) -> int:
        return self.env.max_steps

    @property
    def action_low(self) -> float:
        return float(getattr(self.env, "action_low", -1.0))

    @property
    def action_high(self) -> float:
        return float(getattr(self.env, "action_high", 1.0))

    def step(self, state, action: jax.Array, key: jax.Array):
        return self.env.step(state, action, key)

    def hold_action(self, state) -> jax.Array:
        return self.env.hold_action(state)
