"""Shared test fixtures: tiny deterministic environments and policies; one JAX compilation cache
per test session, shared by the xdist workers and the processes tests start, so that a program
compiled by one test is reused by the others (every test still traces and runs its programs)."""

from __future__ import annotations

import dataclasses
import fnmatch
import os
import shutil
import tempfile

import jax
import jax.numpy as jnp
import pytest
from flax import nnx, struct

from arli.policies import flow

_CACHE_ENV = "ARLI_TEST_COMPILATION_CACHE"


def _load_triton_before_mesa() -> None:
    """Triton (torch's kernel compiler, which LeRobot's torchvision import pulls in through
    torch._dynamo) carries its own LLVM in libtriton.so; loading it into a process that has already
    loaded Mesa's llvmpipe (MuJoCo's EGL renderer, in the Aloha tests) segfaults while libtriton
    loads, while the other order works. A test process runs both, so it loads triton first. The
    product never does: the LeRobot backend runs in `arli serve`'s own process."""
    try:
        import triton  # noqa: F401
    except ImportError:
        pass


def pytest_configure(config):
    _load_triton_before_mesa()
    if not hasattr(config, "workerinput"):  # the controller (or a plain run) sees every worker's reports
        config.pluginmanager.register(SkipGate(), "arli-skip-gate")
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


# ---- CI: a suite that cannot go green by skipping ------------------------------------------------

ALLOWED_SKIPS: dict[str, str] = {}
"""Skips CI accepts: node-id glob (fnmatch, e.g. "tests/test_x.py::test_y[*]") -> why that skip is
expected on the CI machine. Keep it empty: every test dependency is in the `test` extra, the
reference levels are in `../shared/reference` (or `ARLI_REFERENCE_DIR`), and a test that cannot run
in CI should say so here, with its reason, instead of skipping silently."""


def in_ci() -> bool:
    """The environment variable CI is set (to anything but "", 0, false or no): `.ci/run` sets it."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


class SkipGate:
    """Collects every skip (of a test or of a whole module at collection) and, under CI, turns any
    skip not in `ALLOWED_SKIPS` into a failing exit status with the skipped tests and their reasons."""

    def __init__(self):
        self.skips: dict[str, str] = {}  # node id -> reason

    @staticmethod
    def _reason(report) -> str:
        lr = report.longrepr
        msg = lr[2] if isinstance(lr, tuple) and len(lr) == 3 else str(lr)
        return msg[len("Skipped: "):] if msg.startswith("Skipped: ") else msg

    def _record(self, report) -> None:
        if report.skipped and not hasattr(report, "wasxfail"):  # an xfail is not a skip
            self.skips.setdefault(report.nodeid or "<session>", self._reason(report))

    def pytest_runtest_logreport(self, report):
        self._record(report)

    def pytest_collectreport(self, report):
        self._record(report)

    def unexpected(self) -> dict[str, str]:
        return {n: r for n, r in self.skips.items() if not any(fnmatch.fnmatchcase(n, g) for g in ALLOWED_SKIPS)}

    def pytest_sessionfinish(self, session, exitstatus):
        if in_ci() and self.unexpected() and exitstatus in (pytest.ExitCode.OK, pytest.ExitCode.NO_TESTS_COLLECTED):
            session.exitstatus = pytest.ExitCode.TESTS_FAILED

    def pytest_terminal_summary(self, terminalreporter):
        bad = self.unexpected()
        if not (in_ci() and bad):
            return
        tr = terminalreporter
        tr.write_sep("=", f"CI: {len(bad)} unexpected skip(s) fail this run", red=True, bold=True)
        for nodeid, reason in sorted(bad.items()):
            tr.write_line(f"SKIPPED {nodeid}: {reason}")
        tr.write_line("A skip in CI hides a broken install or a missing input. Fix the cause, or list the test in "
                      "ALLOWED_SKIPS (tests/conftest.py) with the reason it cannot run in CI.")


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


def tiny_backend(obs_dim: int, action_dim: int, H: int, beta: float | None = 5.0):
    """A small random flow policy in process (`FlowBackend`), warmed up (guided too with `beta`)."""
    from arli.policies.protocol import FlowBackend

    cfg = flow.FlowPolicyConfig(obs_dim=obs_dim, action_dim=action_dim, H=H, hidden=16, depth=1, context_dim=4)
    b = FlowBackend(flow.FlowPolicy(cfg, rngs=nnx.Rngs(0)), name="tiny")
    b.warmup(beta=beta)
    return b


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
