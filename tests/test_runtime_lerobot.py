"""The LeRobot adapter: LeRobot's Robot interface (feature dicts, get_observation / send_action)
mapped onto arli's robot protocol, run on the control clock and by the realtime engine."""

from __future__ import annotations

import sys
import time
import types

import numpy as np
import pytest
from flax import nnx

from arli.config import ConfigError, Timing
from arli.policies import flow
from arli.rollout import simulate as sim
from arli.runtime import lerobot, realtime
from arli.runtime.protocol import FlowBackend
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


def test_engine_drives_a_lerobot_robot_at_the_wall_clock(monkeypatch):
    """`--robot module:factory` through the realtime engine: every tick sends one action, and the
    engine's played actions are what reached the robot."""
    mod = types.ModuleType("arli_test_arm")
    mod.make = Arm
    monkeypatch.setitem(sys.modules, "arli_test_arm", mod)
    bot = lerobot.load("arli_test_arm:make")
    cfg = flow.FlowPolicyConfig(obs_dim=2, action_dim=2, H=8, hidden=16, depth=1, context_dim=4)
    backend = FlowBackend(flow.FlowPolicy(cfg, rngs=nnx.Rngs(0)))
    spec = sim.RolloutSpec(timing=Timing(8, 4, 2, 1), rtc=sim.RTCConfig())
    t0 = time.perf_counter()
    out, rt = realtime.run(bot, backend, spec, realtime.RealtimeConfig(duration_s=1.0, d=2, d_rl=1))
    assert out["steps"] == 50 and time.perf_counter() - t0 >= 1.0
    sent = np.asarray([[a["shoulder.pos"], a["elbow.pos"]] for a in bot.robot.sent])
    played = np.asarray([p.action for _, _, p in rt.played])
    assert len(sent) >= 45, len(sent)  # one send per control period
    # each send is the newest action the engine played by then (the robot applies it half a period later)
    assert all(any(np.allclose(s, a, atol=1e-6) for a in played) for s in sent)
    assert not bot.robot.is_connected  # the run stopped the robot, which disconnected it
