"""The LeRobot adapter: LeRobot's Robot interface (feature dicts, get_observation / send_action)
mapped onto arli's robot protocol, run on the control clock and by the realtime engine."""

from __future__ import annotations

import bisect
import sys
import time
import types

import numpy as np
import pytest
from flax import nnx

from arli.config import ConfigError, Timing
from arli.policies import flow
from arli import mdp
from arli.policies.rtc import RTCConfig
from arli.runtime import lerobot, realtime
from arli.policies.protocol import FlowBackend
from arli.runtime.robot import Robot


class Arm:
    """A two-joint position-controlled arm with LeRobot's Robot interface: each step moves the
    joints halfway to the target, which the robot clips to +-1 (as a safety limit would), and a
    camera feature that the state vector must leave out."""

    name = "two_joint_arm"

    def __init__(self):
        self.q = np.array([0.3, -0.2])
        self.is_connected = False
        self.sent: list[dict] = []
        self.sent_at: list[float] = []  # perf_counter time of each send

    @property
    def observation_features(self):
        return {"elbow.pos": float, "front": (4, 4, 3), "shoulder.pos": float}

    @property
    def action_features(self):
        return {"shoulder.pos": float, "elbow.pos": float}

    def connect(self, calibrate: bool = True):
        self.is_connected = True

    def disconnect(self):
        self.is_connected = False

    def get_observation(self):
        return {"elbow.pos": float(self.q[1]), "front": np.zeros((4, 4, 3), np.uint8), "shoulder.pos": float(self.q[0])}

    def send_action(self, action):
        target = np.clip([action["shoulder.pos"], action["elbow.pos"]], -1.0, 1.0)
        self.q = self.q + 0.5 * (target - self.q)
        self.sent.append(dict(action))
        self.sent_at.append(time.perf_counter())
        return {"shoulder.pos": float(target[0]), "elbow.pos": float(target[1])}


def test_features_map_onto_vectors_and_hold_is_where_the_arm_is():
    arm = Arm()
    bot = lerobot.LeRobotRobot(arm)
    assert isinstance(bot, Robot) and arm.is_connected
    assert bot.state_keys == ("elbow.pos", "shoulder.pos") and bot.action_keys == ("shoulder.pos", "elbow.pos")
    np.testing.assert_allclose(bot.observe().obs, [-0.2, 0.3])  # state keys' order, the camera left out
    np.testing.assert_allclose(bot.hold(), [0.3, -0.2])  # action keys' order: the current positions
    bot.act(np.array([2.0, 0.5], np.float32))
    bot._step_once()
    assert arm.sent[-1] == {"shoulder.pos": 2.0, "elbow.pos": 0.5}
    np.testing.assert_allclose(bot.hold(), [1.0, 0.5])  # the target the robot accepted (clipped)
    np.testing.assert_allclose(bot.observe().obs, [0.15, 0.65], atol=1e-6)
    bot._step_once()  # no new command: the last one again, counted as stale
    assert arm.sent[-1] == arm.sent[-2] and bot.stale_steps == 1 and bot.observe().step == 2
    with pytest.raises(ValueError, match=r"takes \(2,\)"):
        bot.act(np.zeros(3))
    bot.stop()
    assert not arm.is_connected


def test_bad_robots_and_specs_say_what_to_change():
    with pytest.raises(ConfigError, match="lacks `send_action`"):
        lerobot.LeRobotRobot(types.SimpleNamespace(observation_features={}, action_features={}, get_observation=dict))
    with pytest.raises(ConfigError, match="wrist.pos.*not among"):
        lerobot.LeRobotRobot(Arm(), state_keys=["wrist.pos"])
    with pytest.raises(ConfigError, match="module:factory"):
        lerobot.load("no_colon")
    with pytest.raises(ConfigError, match="cannot load"):
        lerobot.load("arli_no_such_module:make")


def align_sends(sent: np.ndarray, played: np.ndarray) -> tuple[int, int, int]:
    """Walk the robot's sends against the engine's played actions, in order. Consecutive equal
    played actions form a run (the same command); each send is the current run's command (again:
    a stale step, when more sends than ticks fall in it) or a later run's, skipping runs whose
    commands were all overwritten before a step took them (dropped). Returns (stale sends at
    least, dropped commands at least, the last tick sent); an AssertionError where a send is
    neither the newest command nor a later one."""
    starts = [0] + [t for t in range(1, len(played)) if not np.array_equal(played[t], played[t - 1])]
    runs = [(played[a], a, b) for a, b in zip(starts, starts[1:] + [len(played)])]  # (action, first tick, end)
    r, n_in_run, stale, dropped = 0, 0, 0, 0
    for k, s in enumerate(sent):
        if not np.array_equal(s, runs[r][0]):
            later = [q for q in range(r + 1, len(runs)) if np.array_equal(s, runs[q][0])]
            assert later, (f"send {k} {s} is neither the newest played action {runs[r][0]} (ticks {runs[r][1]}.."
                           f"{runs[r][2] - 1}) nor a later one")
            dropped += sum(b - a for _, a, b in runs[r + 1 : later[0]])
            stale += max(0, n_in_run - (runs[r][2] - runs[r][1]))
            r, n_in_run = later[0], 0
        n_in_run += 1
    stale += max(0, n_in_run - (runs[r][2] - runs[r][1]))
    return stale, dropped, runs[r][1]


def test_engine_drives_a_lerobot_robot_at_the_wall_clock(monkeypatch):
    """`--robot module:factory` through the realtime engine: every tick sends one action, and what
    reached the robot is the engine's played actions in order (the newest command at each step: a
    repeat where no new one came, a skip only where the robot counted a dropped command)."""
    mod = types.ModuleType("arli_test_arm")
    mod.make = Arm
    monkeypatch.setitem(sys.modules, "arli_test_arm", mod)
    bot = lerobot.load("arli_test_arm:make")
    cfg = flow.FlowPolicyConfig(obs_dim=2, action_dim=2, H=8, hidden=16, depth=1, context_dim=4)
    backend = FlowBackend(flow.FlowPolicy(cfg, rngs=nnx.Rngs(0)))
    spec = mdp.RolloutSpec(timing=Timing(8, 4, 2, 1), rtc=RTCConfig())
    commands: list[tuple[float, np.ndarray]] = []  # (perf_counter time just before, action) of each act
    act = bot.act

    def timed_act(action):
        commands.append((time.perf_counter(), np.array(action, np.float32)))
        act(action)

    monkeypatch.setattr(bot, "act", timed_act)
    hold0 = np.array(bot.hold())  # what the robot sends before any command
    t0 = time.perf_counter()
    out, rt = realtime.run(bot, backend, spec, realtime.RealtimeConfig(duration_s=1.0, d=2, d_rl=1))
    assert out["steps"] == 50 and time.perf_counter() - t0 >= 1.0
    sent = np.asarray([[a["shoulder.pos"], a["elbow.pos"]] for a in bot.robot.sent], np.float32)
    played = np.asarray([p.action for _, _, p in rt.played], np.float32)
    assert len(sent) >= 45, len(sent)  # one send per control period
    assert len({a.tobytes() for a in played}) >= 10  # the chunks' actions differ: an out-of-order send shows
    np.testing.assert_array_equal(np.asarray([a for _, a in commands]), played)  # each tick commands what it played
    # by time: each send is the newest command given before it (or, racing a late tick, the one before)
    times, racing, commanded = [t for t, _ in commands], 0, 0
    for k, (ts, s) in enumerate(zip(bot.robot.sent_at, sent)):
        n = bisect.bisect_left(times, ts)
        newest, previous = (commands[n - 1][1] if n else hold0), (commands[n - 2][1] if n > 1 else hold0)
        assert np.array_equal(s, newest) or np.array_equal(s, previous), f"send {k} is not the newest command {newest}"
        racing += not np.array_equal(s, newest)
        commanded += n > 0
    assert commanded >= 45 and racing <= commanded // 4, f"{racing} of {commanded} sends lag the newest command"
    stale, dropped, last = align_sends(sent, played)
    # before the first tick the robot sends its hold, which is also what the first ticks play
    assert dropped <= bot.dropped_commands, f"{dropped} commands never reached the robot, it dropped {bot.dropped_commands}"
    assert stale <= bot.stale_steps, f"{stale} sends repeat a command, the robot counted {bot.stale_steps} stale steps"
    assert last >= len(played) - 2, f"the sends stop at tick {last} of {len(played)}"  # the run stops the robot
    assert not bot.robot.is_connected  # the run stopped the robot, which disconnected it
