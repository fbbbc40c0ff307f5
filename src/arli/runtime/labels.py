"""Success labels for online episodes: from the environment, a Python callable, or a key press
(docs/design.md section 7).

A labeler looks at each observation the control loop reads and answers True (success: the episode
ends now), False (failure: it ends now) or None (go on). `LabeledRobot` puts one in front of any
`Robot`: a label ends the episode at once (the observation reads `done`, with the label as
`success`, until the next reset); without one the robot's own `done` / `success` stand, and
`max_steps` ends an episode as a time-out (bootstrapped, not a terminal). Which source decided is
`label_source`: env | callback | key | timeout.

- `EnvLabeler`: nothing beyond the robot's own end and success (a simulator's env info).
- `CallbackLabeler(fn)`: `fn(observation) -> bool | None` (a success detector, a scripted check).
- `KeyLabeler(fd)`: a person presses `s` (success) or `f` (failure); reads single bytes from a file
  descriptor (stdin by default, switched to unbuffered keys while it runs when it is a terminal).
  A key pressed between episodes is dropped, never carried into the next one.
"""

from __future__ import annotations

import dataclasses
import os
import select
import sys
import threading
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from arli.runtime.robot import Observation, Robot


@runtime_checkable
class Labeler(Protocol):
    """Decides success (module docstring)."""

    name: str

    def start(self) -> None:
        """Begin listening (a key reader starts its thread)."""
        ...

    def reset(self) -> None:
        """A new episode begins: forget anything pending."""
        ...

    def label(self, o: Observation) -> bool | None:
        """True: success, False: failure (both end the episode now), None: no decision."""
        ...

    def close(self) -> None:
        """Stop listening and restore what `start` changed."""
        ...


class EnvLabeler:
    """The robot's own end and success flags decide (a simulator's env info)."""

    name = "env"

    def start(self) -> None:
        pass

    def reset(self) -> None:
        pass

    def label(self, o: Observation) -> bool | None:
        return None

    def close(self) -> None:
        pass


class CallbackLabeler:
    """A Python callable decides: `fn(observation) -> True | False | None`."""

    name = "callback"

    def __init__(self, fn: Callable[[Observation], bool | None]):
        if not callable(fn):
            raise TypeError(f"CallbackLabeler needs a callable, got {type(fn).__name__}")
        self.fn = fn

    def start(self) -> None:
        pass

    def reset(self) -> None:
        pass

    def label(self, o: Observation) -> bool | None:
        out = self.fn(o)
        if out is not None and not isinstance(out, (bool, np.bool_)):
            raise TypeError(f"a success callback must return True, False or None, got {out!r}")
        return None if out is None else bool(out)

    def close(self) -> None:
        pass


class KeyLabeler:
    """A key press decides: `success_keys` (default `s`) or `failure_keys` (default `f`)."""

    name = "key"

    def __init__(self, fd: int | None = None, success_keys: str = "sS", failure_keys: str = "fF"):
        if set(success_keys) & set(failure_keys):
            raise ValueError(f"a key cannot mean success and failure: {sorted(set(success_keys) & set(failure_keys))}")
        self.fd = sys.stdin.fileno() if fd is None else fd
        self.keys = {**{k: True for k in success_keys}, **{k: False for k in failure_keys}}
        self.pending: bool | None = None
        self.presses: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._tty_saved = None

    def start(self) -> None:
        if self._thread is not None:
            return
        if os.isatty(self.fd):  # keys without Enter while the run lasts
            import termios
            import tty

            self._tty_saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)
        self._thread = threading.Thread(target=self._read, name="arli-keys", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.fd], [], [], 0.1)
            if not ready:
                continue
            b = os.read(self.fd, 1)
            if not b:  # end of input: no more labels will come
                return
            ch = b.decode(errors="ignore")
            if ch in self.keys:
                with self._lock:
                    self.pending = self.keys[ch]
                    self.presses.append(ch)

    def reset(self) -> None:
        with self._lock:
            self.pending = None

    def label(self, o: Observation) -> bool | None:
        with self._lock:
            out, self.pending = self.pending, None
        return out

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._tty_saved is not None:
            import termios

            termios.tcsetattr(self.fd, termios.TCSADRAIN, self._tty_saved)
            self._tty_saved = None


def make_labeler(kind: str, callback: Callable[[Observation], bool | None] | None = None) -> Labeler:
    """`env`, `key` (stdin) or `callback` (needs `callback`)."""
    if kind == "env":
        return EnvLabeler()
    if kind == "key":
        return KeyLabeler()
    if kind == "callback":
        if callback is None:
            raise ValueError("labeler='callback' needs a callable (pass success_fn=... to arli.runtime.online.run_online)")
        return CallbackLabeler(callback)
    raise ValueError(f"labeler must be env | key | callback, got {kind!r}")


class LabeledRobot:
    """A robot whose episodes end and succeed by a labeler, or after `max_steps` (module docstring)."""

    def __init__(self, robot: Robot, labeler: Labeler, max_steps: int | None = None):
        if max_steps is not None and max_steps < 1:
            raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
        self.inner, self.labeler, self.max_steps = robot, labeler, max_steps
        self.obs_dim, self.action_dim = robot.obs_dim, robot.action_dim
        self._latched: Observation | None = None
        self.label_source = "env"
        self._lock = threading.Lock()

    def start(self, origin: float, period_s: float) -> None:
        self.labeler.start()
        self.inner.start(origin, period_s)

    def reset(self) -> Observation:
        with self._lock:
            self._latched, self.label_source = None, "env"
            self.labeler.reset()
            return self.inner.reset()

    def observe(self) -> Observation:
        """The inner observation, ended by a label or the step limit (latched until `reset`)."""
        with self._lock:
            if self._latched is not None:
                return self._latched
            o = self.inner.observe()
            lab = self.labeler.label(o)
            if lab is not None:
                self.label_source = self.labeler.name
                self._latched = dataclasses.replace(o, done=True, success=lab, truncated=False)
                return self._latched
            if o.done:
                self.label_source = "env"
                return o
            if self.max_steps is not None and o.step >= self.max_steps:
                self.label_source = "timeout"
                self._latched = dataclasses.replace(o, done=True, success=False, truncated=True)
                return self._latched
            return o

    def act(self, action: np.ndarray) -> None:
        self.inner.act(action)

    def hold(self) -> np.ndarray:
        return self.inner.hold()

    def stop(self) -> None:
        try:
            self.inner.stop()
        finally:
            self.labeler.close()

    def stats(self) -> dict:
        """The inner robot's robot/ metrics, if it has any."""
        return self.inner.stats() if hasattr(self.inner, "stats") else {}
