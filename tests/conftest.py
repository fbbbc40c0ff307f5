"""Shared test fixtures: tiny deterministic environments and policies; one JAX compilation cache
per test session, shared by the xdist workers and the processes tests start, so that a program
compiled by one test is reused by the others (every test still traces and runs its programs)."""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile

import jax
import jax.numpy as jnp
import pytest
from flax import nnx, struct

from arli.policies import flow

_CACHE_ENV = "ARLI_TEST_COMPILATION_CACHE"


def pytest_configure(config):
    if _CACHE_ENV not in os.environ:  # the controller (or a plain run) makes it; xdist workers inherit it
        os.environ[_CACHE_ENV] = tempfile.mkdtemp(prefix="arli-test-jax-cache-")
        config._arli_cache_owner = True
    # through the environment as well, so that the processes tests start (sweep workers, Ray
    # workers, CLI subprocesses) read and fill the same cache
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ[_CACHE_ENV]
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.2"
    jax.config.update("jax_compilation_cache_dir", os.environ[_CACHE_ENV])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def pytest_unconfigure(config):
    if getattr(config, "_arli_cache_owner", False):
        shutil.rmtree(os.environ.pop(_CACHE_ENV), ignore_errors=True)


@struct.dataclass
class TraceState:
    t: jax.Array
    log: jax.Array  # [max_steps, A] executed actions


@dataclasses.dataclass(frozen=True)
class TraceEnv:
    """obs = [t]; records every executed action; succeeds at `success_step` and fails (a terminal
    that is neither success nor time-out) at `fail_step` (each if >= 0)."""

    max_steps: int = 20
    action_dim: int = 2
    success_step: int = -1
    obs_dim: int = 1
    fail_step: int = -1

    def reset(self, key):
        s = TraceState(jnp.zeros((), jnp.int32), jnp.full((self.max_steps, self.action_dim), jnp.nan))
        return s, jnp.zeros((1,), jnp.float32)

    def step(self, s, action, key):
        log = s.log.at[s.t].set(action)
        t = s.t + 1
        success = t == self.success_step
        failed = (t == self.fail_step) & ~success
        timeout = (t >= self.max_steps) & ~success & ~failed
        obs = t.astype(jnp.float32)[None]
        return TraceState(t, log), obs, success.astype(jnp.float32), success | failed | timeout, {
            "success": success, "truncated": timeout}

    def hold_action(self, s):
        return jnp.full((self.action_dim,), -5.0)  # distinguishable from any noise value


def identity_policy(obs_dim: int, action_dim: int, H: int) -> flow.FlowPolicy:
    """A flow policy whose velocity is zero, so that denoise(w) == w exactly."""
    cfg = flow.FlowPolicyConfig(obs_dim=obs_dim, action_dim=action_dim, H=H, hidden=8, depth=1, context_dim=4)
    policy = flow.FlowPolicy(cfg, rngs=nnx.Rngs(0))
    policy.expert.out.kernel[...] = jnp.zeros_like(policy.expert.out.kernel[...])
    policy.expert.out.bias[...] = jnp.zeros_like(policy.expert.out.bias[...])
    return policy


@pytest.fixture
def trace_env():
    return TraceEnv()
