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

A host env (`host = True`, e.g. MuJoCo) implements the same methods in plain Python; arli drives
it with the host engine's step clock instead of `jit`. An image env also has `view(obs)`, the
flat float32 vector its policies read (the `image_shape` image in [0, 1], row-major, channels last,
first; then the state vector), of size `view_dim`, and is finetuned by pixel SAC.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, ClassVar, Protocol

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


def is_host(env) -> bool:
    """Whether an env runs on the host (not traceable by JAX)."""
    return bool(getattr(env, "host", False))


def seen_dim(env) -> int:
    """Size of the observation vector the policies read: an image env's `view`, else `obs_dim`."""
    return int(getattr(env, "view_dim", env.obs_dim))


def view_image_shape(env) -> tuple[int, int, int] | None:
    """The image shape at the start of an image env's `view` (None: a vector env)."""
    return tuple(env.image_shape) if hasattr(env, "view") and hasattr(env, "image_shape") else None


@dataclasses.dataclass(frozen=True)
class HostEnv(Wrapper):
    """A pure-JAX env run as a host env (`host/<name>` in the registry): its jitted methods called one
    step at a time from Python, so everything a MuJoCo env goes through (the host engine's step
    clocks, `arli.loop.HostPrograms`) can be checked against the jitted loop on the same task."""

    env: Env
    host: ClassVar[bool] = True

    def _programs(self):
        return env_programs(self.env)  # the inner env's jitted (step, reset, hold_action)

    def reset(self, key):
        return self._programs()[1](key)

    def step(self, state, action, key):
        return self._programs()[0](state, action, key)

    def hold_action(self, state):
        return self._programs()[2](state)


@functools.lru_cache(maxsize=16)
def env_programs(env: Env) -> tuple[Callable, Callable, Callable]:
    """Jitted (step, reset, hold_action) of an env, compiled once per env (envs are hashable); a
    host env (`env.host`, e.g. MuJoCo) keeps its own methods."""
    if is_host(env):
        return env.step, env.reset, env.hold_action
    return jax.jit(env.step), jax.jit(env.reset), jax.jit(env.hold_action)
