"""LeRobot robots behind arli's robot protocol (docs/design.md section 7).

LeRobot (huggingface/lerobot) drives hardware through its `Robot` class: `observation_features` and
`action_features` name every motor (`"shoulder_pan.pos": float`) and camera (`"front": (h, w, 3)`),
`connect()` / `disconnect()`, `get_observation() -> dict` and `send_action(dict) -> dict` (the
action actually sent, after any safety clipping). `LeRobotRobot` takes any object with that
interface (lerobot itself is not a dependency of arli) and runs it on the control clock:

- the state vector is the float features of `get_observation()` in `observation_features` order
  (cameras are left out; pass `state_keys` to choose), the action vector maps onto
  `action_features` in order (or `action_keys`);
- a background thread sends the newest command once per control period, half a period after the
  control tick, then reads the observation (`ClockedRobot`); without a new command it sends the
  last one again; the hold action is the last target the robot accepted, or at an episode's start
  the current positions of the action keys (position control: holding means staying put);
- a real robot does not know when a task succeeded or an episode ended: wrap it in
  `labels.LabeledRobot` (env / key press / callback labels, a time limit), as `arli online` does;
  `reset_fn(robot)` runs at each episode start (e.g. move home, or wait for the operator).

`load(spec)` builds one from `"module:factory"` (a callable returning a LeRobot robot), which is
what `--robot` of `arli robot` and `arli online` takes.
"""

from __future__ import annotations

import importlib
import time
from typing import Any, Callable, Sequence

import numpy as np

from arli.config import ConfigError
from arli.runtime.robot import ClockedRobot, Observation


class LeRobotRobot(ClockedRobot):
    """A LeRobot `Robot` on the control clock (module docstring)."""

    def __init__(self, robot: Any, state_keys: Sequence[str] | None = None, action_keys: Sequence[str] | None = None,
                 reset_fn: Callable[[Any], None] | None = None):
        for name in ("observation_features", "action_features", "get_observation", "send_action"):
            if not hasattr(robot, name):
                raise ConfigError(f"{type(robot).__name__} lacks `{name}`: pass a robot with LeRobot's Robot interface")
        feats = dict(robot.observation_features)
        self.state_keys = tuple(state_keys or (k for k, v in feats.items() if v is float))
        self.action_keys = tuple(action_keys or robot.action_features)
        missing = [k for k in self.state_keys if k not in feats] + [k for k in self.action_keys if k not in robot.action_features]
        if missing or not self.state_keys or not self.action_keys:
            raise ConfigError(f"state keys {self.state_keys} / action keys {self.action_keys}: {missing or 'empty'} "
                              f"not among the robot's features; pass state_keys / action_keys from "
                              f"{list(feats)} / {list(robot.action_features)}")
        super().__init__(len(self.state_keys), len(self.action_keys))
        self.robot, self.reset_fn = robot, reset_fn
        if not getattr(robot, "is_connected", True):
            robot.connect()
        self.reset()

    def _read(self) -> tuple[np.ndarray, dict]:
        raw = self.robot.get_observation()
        return np.asarray([float(raw[k]) for k in self.state_keys], np.float32), raw

    def reset(self) -> Observation:
        """`reset_fn`, then a new episode from the current observation; hold = where the arm is."""
        if self.reset_fn is not None:
            self.reset_fn(self.robot)
        obs, raw = self._read()
        with self._lock:
            self._hold = np.asarray([float(raw.get(k, 0.0)) for k in self.action_keys], np.float32)
            self._obs = Observation(obs, 0, False, False, False, 0.0)
            self._command, self._fresh = None, False
            return self._obs

    def _step_once(self) -> None:
        with self._lock:
            o = self._obs
            a = self._take_command()
        t0 = time.perf_counter()
        sent = self.robot.send_action({k: float(x) for k, x in zip(self.action_keys, a)})
        obs, _ = self._read()
        self.step_ms.append((time.perf_counter() - t0) * 1000.0)
        held = np.asarray([float((sent or {}).get(k, x)) for k, x in zip(self.action_keys, a)], np.float32)
        with self._lock:
            if self._obs.step != o.step:  # reset while stepping: drop the result
                return
            self._hold = held  # position control: the last target sent
            self._obs = Observation(obs, o.step + 1, False, False, False, 0.0)
            self.steps_total += 1

    def stop(self) -> None:
        super().stop()
        if getattr(self.robot, "is_connected", False) and hasattr(self.robot, "disconnect"):
            self.robot.disconnect()


def load(spec: str, **kwargs) -> LeRobotRobot:
    """`"module:factory"` -> the factory's LeRobot robot behind the protocol."""
    module, _, name = spec.partition(":")
    if not module or not name:
        raise ConfigError(f"--robot takes module:factory (a callable returning a LeRobot robot), got {spec!r}")
    try:
        factory = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as err:
        raise ConfigError(f"cannot load the robot factory {spec!r}: {err}") from None
    return LeRobotRobot(factory(), **kwargs)
