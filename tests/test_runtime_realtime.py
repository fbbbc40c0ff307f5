"""Wall-clock runtime: delays measured in control ticks, late chunks counted and never stalling or
jumping the robot, recovery once inference is fast again; the simulated robot's clock."""

from __future__ import annotations

import time

import numpy as np
import pytest
from flax import nnx

from arli import schedule
from arli.config import ConfigError, Timing
from arli.policies import flow
from arli import mdp
from arli.policies.rtc import RTCConfig
from arli.runtime import realtime as R
from arli.policies.protocol import FlowBackend, SlowBackend
from arli.runtime.robot import Robot, SimulatedRobot
from conftest import TraceEnv

LONG = TraceEnv(max_steps=100_000)  # one episode for the whole run


def tiny_backend(H):
    cfg = flow.FlowPolicyConfig(obs_dim=1, action_dim=2, H=H, hidden=16, depth=1, context_dim=4)
    return FlowBackend(flow.FlowPolicy(cfg, rngs=nnx.Rngs(0)))


@pytest.fixture(scope="module")
def backend():
    return tiny_backend(8)


def test_ticks_consumed_and_delays_from_percentiles():
    assert R.ticks_consumed(10, 10) == 1  # done before the next tick: used one tick later
    assert R.ticks_consumed(10, 13) == 4
    assert R.derive_delays([1] * 9 + [3], [1] * 10, 99, 0) == (3, 1)
    assert R.derive_delays([2, 2, 2], [1, 1, 2], 50, 1) == (3, 2)
    assert R.derive_delays([1], [2], 99, 0) == (2, 2)  # d >= d_rl
    t = R.realtime_timing(Timing(8, 4, 4, 1), 3, 2, 50)
    assert (t.d, t.d_rl) == (3, 2)
    with pytest.raises(ConfigError, match="measured d=5.*Lower the control rate"):
        R.realtime_timing(Timing(8, 4, 4, 1), 5, 2, 50)
    with pytest.raises(ConfigError, match="zero-latency"):
        R.realtime_timing(Timing(8, 4, 2, 1, first_chunk="zero_latency"), 2, 1, 50)
    with pytest.raises(ConfigError, match="both"):
        R.RealtimeConfig(d=2)


def test_the_wall_clock_runtime_refuses_residual_rl(backend):
    """Residual RL edits every tick; the control loop does not call pi_rl per tick, so it is refused."""
    with pytest.raises(ConfigError, match="residual RL"):
        R.run(SimulatedRobot(LONG), backend, mdp.RolloutSpec(residual=True), R.RealtimeConfig(d=4, d_rl=1))


def test_simulated_robot_steps_in_real_time_with_the_latest_command():
    """The robot steps at origin + P/2 + k P. Its step count is bounded by the measured elapsed time,
    not by the sleeps asked for (a loaded machine overshoots them): never more steps than the clock
    allows by the time it stopped; every slot until then stepped (but the last two, which the stop
    may cut) unless the robot reports overruns (a step more than a period late is skipped)."""
    P = 0.02
    robot = SimulatedRobot(LONG)
    assert isinstance(robot, Robot)
    robot.act(np.array([1.0, 2.0], np.float32))
    origin = time.perf_counter() + P
    robot.start(origin, P)
    time.sleep(0.5)
    s2 = robot.observe().step
    robot.act(np.array([3.0, 4.0], np.float32))
    time.sleep(0.1)
    t_wait = time.perf_counter()
    while robot.observe().step < s2 + 2 and time.perf_counter() - t_wait < 60:  # a step begun after the command
        time.sleep(P)
    t_flag = time.perf_counter()
    robot.stop()
    t_stop = time.perf_counter()
    o = robot.observe()
    slots = lambda t: max(0, int(np.floor((t - origin - P / 2) / P)) + 1)  # step times origin + P/2 + k P <= t
    allowed = slots(t_stop)
    lower = slots(t_flag) - 2 if robot.overruns == 0 else s2 + 2
    timing = (f"{o.step} steps, {s2} before the second command; the clock allows {allowed} by the stop "
              f"({t_stop - origin:.3f} s after the origin), {slots(t_flag)} by its call; overruns {robot.overruns}, "
              f"step p99 {np.percentile(robot.step_ms, 99) if robot.step_ms else float('nan'):.2f} ms")
    assert lower <= o.step <= allowed, timing  # ~30 steps at 50 Hz; never more than the clock allows
    log = np.asarray(robot._state.log)[: o.step]
    np.testing.assert_array_equal(log[0], [1.0, 2.0])  # the command, repeated while no new one came
    np.testing.assert_array_equal(log[-1], [3.0, 4.0])
    assert robot.stale_steps == o.step - 2
    robot.reset()
    assert robot.observe().step == 0 and not robot.observe().done


def test_measured_delays_count_the_ticks_a_slow_backbone_consumes():
    """45 ms of backbone at 50 Hz cannot be ready within 2 ticks of 20 ms: d >= 3, d_rl covers pi_rl + denoise.

    The delays are the median of the 5 timed calls (not the 99th percentile, i.e. the slowest): one
    call slowed by a loaded machine cannot push d past e = 8, and d is checked against the ticks the
    calibration measured (printed with the latencies on failure)."""
    spec = mdp.RolloutSpec(timing=Timing(16, 8, 1, 1), rtc=RTCConfig())
    cfg = R.RealtimeConfig(duration_s=0.5, calibration_calls=5, warmup_calls=1, margin_ticks=0, percentile=50.0)
    try:
        out, rt = R.run(SimulatedRobot(LONG), SlowBackend(tiny_backend(16), encode_ms=45), spec, cfg)
    except ConfigError as err:  # the median call took more than e = 8 ticks (160 ms)
        pytest.fail(f"the calibration's median call did not fit e = 8: {err}")
    cal = out["calibration"]
    timing = f"d={out['d']}, d_rl={out['d_rl']}; ticks consumed {cal['ticks_consumed']}; latency ms {cal['latency_ms']}"
    total, rl = cal["ticks_consumed"]["total"]["p50"], cal["ticks_consumed"]["rl"]["p50"]
    assert (out["d"], out["d_rl"]) == (max(int(total), int(rl)), int(rl)), timing  # the medians, margin 0
    assert out["d"] >= 3 and 1 <= out["d_rl"] <= out["d"], timing
    assert total >= 3 and cal["latency_ms"]["encode"]["p50"] >= 45, timing
    assert out["steps"] == 25 and rt.T.d == out["d"], timing


class FirstCallsSlow(SlowBackend):
    """The real backend with `encode_ms` added to its first `calls` encodes only."""

    def __init__(self, inner, encode_ms, calls):
        super().__init__(inner, encode_ms=encode_ms)
        self.left = calls

    def encode(self, obs):
        self.left -= 1
        if self.left < 0:
            self.encode_ms = 0.0
        return super().encode(obs)


def test_late_chunks_are_counted_misses_not_a_stall_or_a_jump_and_the_runtime_recovers(backend):
    """A backbone of 250 ms with d = 2 at 20 Hz (deadline 100 ms) for its first 8 calls (~2 s), then fast.

    The ticks are long so that the fast calls meet their deadline also on a loaded machine."""
    slow = FirstCallsSlow(backend, encode_ms=250, calls=8)
    spec = mdp.RolloutSpec(timing=Timing(8, 4, 2, 1), rtc=RTCConfig())
    cfg = R.RealtimeConfig(rate_hz=20.0, duration_s=4.0, d=2, d_rl=1)
    robot = SimulatedRobot(LONG)
    out, rt = R.run(robot, slow, spec, cfg)
    assert out["steps"] == int(cfg.duration_s * cfg.rate_hz), "the control loop played every tick"
    assert out["deadline_misses"] > 3 and out["late_decisions"] > 3 and out["hold_ticks"] + out["fallback_ticks"] > 0
    assert out["jitter_ms"]["max"] < 100.0, "a 250 ms inference call must not block the control loop"
    # every executed action is what the schedule put at that absolute step: a chunk's position
    # t - chunk_step(c, 0) of some decided chunk c, or the hold action; nothing else, no skipping
    chunks, T = rt.engine.chunks, rt.T
    hold = np.full(2, -5.0, np.float32)
    for _, t, p in rt.played:
        if p.how == "hold" or (p.source.kind == "hold" and p.how == "committed"):
            np.testing.assert_array_equal(p.action, hold)
            continue
        ok = [c for c in chunks if 0 <= t - schedule.chunk_step(T, c, 0) < T.H
              and np.array_equal(chunks[c][t - schedule.chunk_step(T, c, 0)], p.action)]
        assert ok, f"tick {t} ({p.how}, {p.source}) played an action from no chunk at that absolute step"
    # recovery: the last decisions are on time and their ticks play as committed
    tail = rt.decisions[-5:]
    assert all(d["ready_step"] <= d["due_step"] for d in tail), tail
    assert all(p.how == "committed" for _, _, p in rt.played[-10:])


def test_a_server_that_goes_away_leaves_the_robot_holding(backend):
    """The policy server stops mid-run and never comes back: the control loop keeps its clock, the
    robot holds for the rest of the run, and the report says the server was lost (the worker kept
    trying to reconnect instead of dying or hanging)."""
    import threading

    from arli.policies.remote import PolicyClient, RemoteBackend
    from arli.runtime.server import PolicyServer, ServerConfig

    backend.warmup(5.0)
    server = PolicyServer(backend, ServerConfig(port=0))
    port = server.start()
    remote = RemoteBackend(PolicyClient("127.0.0.1", port, timeout_s=2.0))
    spec = mdp.RolloutSpec(timing=Timing(8, 4, 2, 1), rtc=RTCConfig())
    robot = SimulatedRobot(LONG)
    threading.Timer(1.0, server.stop).start()
    t0 = time.perf_counter()
    report, rt = R.run(robot, remote, spec, R.RealtimeConfig(duration_s=3.0, d=2, d_rl=1))
    assert time.perf_counter() - t0 >= 3.0, "the loop ran its whole duration"
    assert rt.worker_error is None and report["server_lost_at_end"], report["server_outages"]
    assert len(report["server_outages"]) == 1 and report["server_outages"][0]["tries"] >= 1
    steps = robot.observe().step
    log = np.asarray(robot._state.log)[:steps]
    assert steps >= 140, steps  # ~150 ticks at 50 Hz: the robot was stepped throughout
    np.testing.assert_array_equal(log[-50:], np.full((50, 2), -5.0))  # the last second: holding
