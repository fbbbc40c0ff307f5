"""Robots for the wall-clock runtime: a small protocol and a simulated robot (docs/design.md section 7).

A robot runs on its own clock. The runtime's control loop reads the latest observation, sends the
action for the next control step and asks for the hold action when nothing else is committed;
episode ends and success come from the robot (a simulator's env, or on hardware a callback or key).

`SimulatedRobot` runs any registered arli environment in real time: a thread steps the env at the
control rate with the most recent command, half a period after the control loop's tick (so a
command sent at tick k is applied at step k), and keeps stepping if no new command came (counted
as `stale_steps`; a command overwritten before it was applied counts as `dropped_commands`). An
image env's robot observes what its policies read, the env's `view` (its camera image in [0, 1],
then the state, `arli.envs.base`), drawn at every step as a camera would be. A host env (MuJoCo)
is called on one thread of its own: its state lives in one MjData, which the stepping thread and
`reset` (on the control loop's) would otherwise change at once, and a GL context (MuJoCo's EGL or
OSMesa) is current on one thread only.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol, runtime_checkable

import jax
import numpy as np

from arli.envs.base import Env, env_programs, is_host, seen_dim, view_image_shape


@dataclasses.dataclass(frozen=True)
class Observation:
    """The robot's latest state."""

    obs: np.ndarray
    """The observation `s_step` `[obs_dim]` (float32; an image env's `view`)."""
    step: int
    """Env steps of this episode so far (the observation is the state after them)."""
    done: bool
    """The episode has ended (success, failure or time-out)."""
    success: bool
    """The task was solved."""
    truncated: bool
    """The episode ended on a time-out (bootstrapped, not a terminal)."""
    reward: float
    """Env reward summed over the episode."""


@runtime_checkable
class Robot(Protocol):
    """What the runtime needs from a robot."""

    obs_dim: int
    action_dim: int

    def start(self, origin: float, period_s: float) -> None:
        """Start the robot's clock: step k happens at `origin + k * period_s` (perf_counter time)."""
        ...

    def reset(self) -> Observation:
        """Begin a new episode; returns its first observation."""
        ...

    def observe(self) -> Observation:
        """The latest observation."""
        ...

    def act(self, action: np.ndarray) -> None:
        """Command for the next control step."""
        ...

    def hold(self) -> np.ndarray:
        """The hold action now (zeros for torque/velocity control, the last target for position control)."""
        ...

    def stop(self) -> None:
        """Stop stepping."""
        ...


class ClockedRobot:
    """A robot stepped by a background thread at the control rate, half a period after each control
    tick (so a command sent at tick k is applied at step k); a step more than a period late is
    skipped, not caught up (counted as an overrun). Subclasses define `_step_once`."""

    def __init__(self, obs_dim: int, action_dim: int):
        self.obs_dim, self.action_dim = obs_dim, action_dim
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._running = False
        self._command: np.ndarray | None = None
        self._fresh = False
        self._obs: Observation | None = None
        self._hold = np.zeros(action_dim, np.float32)
        self.stale_steps = self.dropped_commands = self.overruns = self.steps_total = 0
        self.step_ms: list[float] = []

    def _step_once(self) -> None:
        raise NotImplementedError

    def observe(self) -> Observation:
        """The latest observation (thread-safe)."""
        with self._lock:
            return self._obs

    def act(self, action: np.ndarray) -> None:
        """Command for the next step; replaces a command not yet applied (counted)."""
        a = np.asarray(action, np.float32)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action of shape {a.shape}; this robot takes ({self.action_dim},)")
        with self._lock:
            if self._fresh:
                self.dropped_commands += 1
            self._command, self._fresh = a, True

    def hold(self) -> np.ndarray:
        """The hold action in the current state."""
        with self._lock:
            return self._hold

    def _take_command(self) -> np.ndarray:
        """The command to apply now: the newest one (repeated, counted as stale, if none came since the
        last step), the hold action before any; under the lock."""
        a = self._command if self._command is not None else self._hold
        if not self._fresh:
            self.stale_steps += 1
        self._fresh = False
        return a

    def _loop(self, origin: float, period: float) -> None:
        k = 0
        while self._running:
            target = origin + k * period
            delay = target - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period:  # more than a period late: skip the missed steps, do not catch up
                self.overruns += 1
                k = int((time.perf_counter() - origin) / period) + 1
                continue
            if not self._running:
                break
            self._step_once()
            k += 1

    def start(self, origin: float, period_s: float) -> None:
        """Step at `origin + period_s / 2 + k period_s`, half a period after each control tick."""
        if self._thread is not None:
            raise RuntimeError(f"{type(self).__name__}.start called twice; create a new robot per run")
        self._running = True
        self._thread = threading.Thread(target=self._loop, args=(origin + period_s / 2, period_s), name="arli-robot",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the stepping thread."""
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def stats(self) -> dict:
        """robot/ metrics of the run."""
        s = np.asarray(self.step_ms) if self.step_ms else np.zeros(1)
        return {"robot/steps": self.steps_total, "robot/stale_steps": self.stale_steps,
                "robot/dropped_commands": self.dropped_commands, "robot/overruns": self.overruns,
                "robot/step_ms_p50": float(np.percentile(s, 50)), "robot/step_ms_p99": float(np.percentile(s, 99))}


class SimulatedRobot(ClockedRobot):
    """An arli env stepped in real time by a background thread (module docstring)."""

    def __init__(self, env: Env, seed: int = 0):
        super().__init__(seen_dim(env), env.action_dim)
        self.env = env
        self.image_shape = view_image_shape(env)
        """The image at the start of each observation (None: a vector env)."""
        own = is_host(env) or hasattr(env, "view")
        self._env_thread = ThreadPoolExecutor(1, thread_name_prefix="arli-env") if own else None
        self._step_fn, self._reset_fn, self._hold_fn = (self._on_env_thread(f) for f in env_programs(env))
        self._view = self._on_env_thread(env.view) if hasattr(env, "view") else None
        self._rng = jax.random.PRNGKey(seed)
        self._episodes = 0
        self.reset()
        self.warmup()

    def warmup(self) -> None:
        """Compile step and hold on a reset and a stepped state (not counted as steps)."""
        a = np.asarray(self._hold_fn(self._state), np.float32)
        s1 = self._step_fn(self._state, a, self._key(0))[0]
        jax.block_until_ready((self._step_fn(s1, a, self._key(1)), self._hold_fn(s1)))

    def _on_env_thread(self, fn):
        """`fn`, called on the env's own thread (a host env's) or as it is."""
        if self._env_thread is None:
            return fn
        return lambda *args: self._env_thread.submit(fn, *args).result()

    def _seen(self, obs) -> np.ndarray:
        """The observation the runtime gets: the env's, or an image env's `view` of it."""
        return np.asarray(obs if self._view is None else self._view(obs), np.float32)

    def _key(self, step: int) -> jax.Array:
        """Step `step`'s env key (-1: the reset's) within the current episode."""
        return jax.random.fold_in(self._episode_key, step + 1)

    def reset(self) -> Observation:
        """A fresh env episode (new reset key per episode)."""
        with self._lock:
            self._episodes += 1
            self._episode_key = jax.random.fold_in(self._rng, self._episodes)
            self._state, obs = self._reset_fn(self._key(-1))
            self._hold = np.asarray(self._hold_fn(self._state), np.float32)
            self._obs = Observation(self._seen(obs), 0, False, False, False, 0.0)
            self._command, self._fresh = None, False
            return self._obs

    def _step_once(self) -> None:
        with self._lock:
            o = self._obs
            if o.done:
                return
            a = self._take_command()
            state, step = self._state, o.step
        t0 = time.perf_counter()
        state, obs, r, done, info = self._step_fn(state, a, self._key(step))
        obs = self._seen(obs)
        self.step_ms.append((time.perf_counter() - t0) * 1000.0)
        with self._lock:
            if self._obs.step != step:  # reset while stepping: drop the result
                return
            self._state = state
            self._hold = np.asarray(self._hold_fn(state), np.float32)
            self._obs = Observation(obs, step + 1, bool(done), bool(info["success"]), bool(info["truncated"]), o.reward + float(r))
            self.steps_total += 1

    def stop(self) -> None:
        """Stop stepping; an image env's renderer is freed on the thread that drew with it."""
        super().stop()
        self._free_renderer()

    def _free_renderer(self) -> None:
        if self._view is not None and hasattr(self.env, "close"):
            self._on_env_thread(self.env.close)()


class LockstepRobot(SimulatedRobot):
    """A simulated robot with no clock of its own: it steps once per command, when it gets it. Under
    `arli.runtime.realtime.Runtime.run_lockstep` a wall-clock run is then deterministic (inference
    taking exactly its scheduled ticks), which is how its transitions are compared with the step
    clock's."""

    def start(self, origin: float, period_s: float) -> None:
        """Nothing to start: steps happen in `act`."""

    def stop(self) -> None:
        """Nothing to stop (an image env's renderer is freed)."""
        self._free_renderer()

    def act(self, action: np.ndarray) -> None:
        """Apply the command: one env step now."""
        super().act(action)
        self._step_once()
