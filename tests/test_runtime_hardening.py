"""The runtime under hostile input and faults: nothing non-finite reaches a robot or leaves the
server, episode hand-over survives a stalled worker, a dead server is reported, survived and used
again once back, any RTC beta runs one compiled program, and the small serving conventions."""

from __future__ import annotations

import math
import socket
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from flax import nnx

from arli import mdp
from arli.agents import sac
from arli.agents.dsrl import NoiseConfig
from arli.config import ConfigError, Timing
from arli.drivers.host import Engine
from arli.policies import flow, rtc
from arli.policies.protocol import check_guidance, check_noise, check_obs
from arli.policies.rtc import RTCConfig
from arli.runtime import realtime as R
from arli.policies import wire
from arli.policies.remote import ConnectionLost, PolicyClient, RemoteBackend, ServerError
from arli.runtime.robot import Observation, Robot, SimulatedRobot
from arli.runtime.server import PolicyServer, ServerConfig, check_port_free
from conftest import TraceEnv, tiny_backend

OBS, A, H = 1, 2, 8


@pytest.fixture(scope="module")
def backend():
    return tiny_backend(OBS, A, H)


class NaNBackend:
    """A backend that returns an all-NaN chunk on every `every`-th denoise after the first `after`
    (a broken VLA; the warm-up calls come first)."""

    def __init__(self, inner, every: int = 2, after: int = 0):
        self.inner, self.metadata, self.every, self.after, self.calls = inner, inner.metadata, every, after, 0

    def encode(self, obs):
        return self.inner.encode(obs)

    def denoise(self, context, w, guidance=None):
        self.calls += 1
        out = self.inner.denoise(context, w, guidance)
        return np.full_like(out, np.nan) if self.calls > self.after and self.calls % self.every == 0 else out

    def warmup(self, beta=None):
        self.inner.warmup(beta)


class RecordingRobot(Robot):
    """A simulated robot that keeps every command it was sent."""

    def __init__(self, env):
        self.inner = SimulatedRobot(env)
        self.obs_dim, self.action_dim = self.inner.obs_dim, self.inner.action_dim
        self.sent: list[np.ndarray] = []

    def observe(self) -> Observation:
        return self.inner.observe()

    def act(self, action) -> None:
        self.sent.append(np.asarray(action, np.float32).copy())
        self.inner.act(action)

    def hold(self):
        return self.inner.hold()

    def reset(self) -> Observation:
        return self.inner.reset()

    def start(self, origin, period_s):
        self.inner.start(origin, period_s)

    def stop(self):
        self.inner.stop()


# ---- non-finite values ---------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_requests_are_refused(backend, bad):
    m = backend.metadata
    with pytest.raises(ValueError, match="non-finite"):
        check_obs(m, np.full(m.obs_shape, bad, np.float32))
    w = np.zeros(m.noise_shape, np.float32)
    w[3, 1] = bad
    with pytest.raises(ValueError, match="non-finite"):
        check_noise(m, w)
    y = np.zeros(m.chunk_shape, np.float32)
    y[0, 0] = bad
    with pytest.raises(ValueError, match="non-finite"):
        check_guidance(m, y, np.ones(m.H, np.float32), 5.0)
    with pytest.raises(ValueError, match="non-finite"):
        check_guidance(m, np.zeros(m.chunk_shape, np.float32), np.full(m.H, bad, np.float32), 5.0)
    with pytest.raises(ValueError, match="positive finite"):
        check_guidance(m, np.zeros(m.chunk_shape, np.float32), np.ones(m.H, np.float32), abs(bad))


def test_the_server_answers_non_finite_input_and_output_with_error_replies(backend):
    broken = NaNBackend(backend, every=1)
    for policy, kind in ((backend, "bad_request"), (broken, "non_finite")):
        server = PolicyServer(policy, ServerConfig(port=0))
        port = server.start()
        try:
            with PolicyClient("127.0.0.1", port) as c:
                if policy is backend:
                    for obs, noise in ((np.full(OBS, np.nan, np.float32), None),
                                       (np.zeros(OBS, np.float32), np.full((H, A), np.inf, np.float32))):
                        with pytest.raises(ServerError) as err:
                            c.infer(obs, noise)
                        assert err.value.kind == kind
                    with pytest.raises(ServerError, match="rtc_beta") as err:
                        c.infer(np.zeros(OBS, np.float32), None, rtc.Guidance(np.zeros((H, A), np.float32),
                                                                              np.ones(H, np.float32), math.inf))
                    assert err.value.kind == "bad_request"
                    with pytest.raises(ServerError) as err:  # an unhashable context handle
                        c.call({"method": "denoise", "context": [1, 2], "noise": np.zeros((H, A), np.float32)})
                    assert err.value.kind == "bad_request"
                else:
                    with pytest.raises(ServerError) as err:
                        c.infer(np.zeros(OBS, np.float32))
                    assert err.value.kind == "non_finite"
                    ctx = c.encode(np.zeros(OBS, np.float32))
                    with pytest.raises(ServerError) as err:
                        c.denoise(ctx, np.zeros((H, A), np.float32))
                    assert err.value.kind == "non_finite"
                assert c.infer(np.zeros(OBS, np.float32)) if policy is backend else True  # still serving
        finally:
            server.stop()


def test_the_engine_refuses_a_non_finite_chunk_and_plays_what_is_committed(backend):
    spec = mdp.RolloutSpec(timing=Timing(H, 4, 2, 1), noise=NoiseConfig("full"))
    eng = Engine(spec, backend)
    hold = np.full(A, -5.0, np.float32)
    eng.start_episode(hold)
    assert not eng.commit(0, np.full((H, A), np.nan, np.float32), hold)
    assert eng.counts["refused_chunks"] == 1
    for t in range(6):  # the hold, then (chunk 0 never came) the hold again: finite throughout
        assert np.isfinite(eng.action(t, hold).action).all()


def test_a_backend_returning_nan_never_reaches_the_robot(backend):
    env = TraceEnv(max_steps=100_000, action_dim=A)
    robot = RecordingRobot(env)
    spec = mdp.RolloutSpec(timing=Timing(H, 4, 2, 1), noise=NoiseConfig("full"), rtc=RTCConfig())
    report, rt = R.run(robot, NaNBackend(backend, every=2), spec, R.RealtimeConfig(rate_hz=50, duration_s=2.0, d=2, d_rl=1))
    assert robot.sent and all(np.isfinite(a).all() for a in robot.sent)
    assert report["refused_chunks"] > 3 and report["chunks"] > 3  # every other chunk refused, the rest played


# ---- episode hand-over ---------------------------------------------------------------------------
def test_a_worker_stalled_at_an_episode_reset_does_not_end_the_run(backend):
    """Short episodes, and the worker stalls 60 ms before every decision late in an episode: it
    keeps crossing episode ends while it waits; the run goes on and every episode gets chunks."""
    env = TraceEnv(max_steps=12, action_dim=A)
    robot = RecordingRobot(env)
    spec = mdp.RolloutSpec(timing=Timing(H, 4, 2, 1), noise=NoiseConfig("full"))

    def stall(rt):
        if rt.clock.t >= 8:
            time.sleep(0.06)

    report, rt = R.run(robot, backend, spec, R.RealtimeConfig(rate_hz=50, duration_s=3.0, d=2, d_rl=1),
                       hooks=R.Hooks(before_decision=stall))
    assert rt.worker_error is None
    assert report["episodes"] >= 8
    assert len({d["episode"] for d in rt.decisions}) >= report["episodes"] // 2
    for d in rt.decisions:  # each decision saw one episode's observations (obs = [robot step]): later, not earlier
        gap = float(d["obs_rl"][0]) - float(d["obs_b"][0])
        assert 0 <= gap <= d["rl_step"] - d["backbone_step"] + 2, d


def test_the_discount_spans_the_steps_between_decisions(backend):
    """A skipped chunk puts two cycles between recorded decisions: the transition is discounted by
    gamma to the steps between them, not by one cycle's."""
    env = TraceEnv(max_steps=100, action_dim=A)
    spec = mdp.RolloutSpec(timing=Timing(H, 4, 2, 1), noise=NoiseConfig("full"), gamma=0.9)
    eng = Engine(spec, backend)
    rt = R.Runtime(SimulatedRobot(env), eng, R.RealtimeConfig(d=2, d_rl=1))
    w, s = np.zeros(H * A, np.float32), np.zeros(3, np.float32)
    rt.decisions = [dict(episode=0, j=j, rl_step=step, s_rl=s, w=w) for j, step in ((0, 1), (1, 5), (3, 13))]
    rt.rewards = {1: 0.0, 5: 0.0, 13: 0.0}
    rt._close_episode(0, Observation(np.zeros(1, np.float32), 14, False, False, False, 0.0), finished=False)
    got = [float(t["discounts"]) for t in rt.episodes[-1]["transitions"]]
    np.testing.assert_allclose(got, [0.9 ** 4, 0.9 ** 8], rtol=1e-6)


# ---- the policy server: beta, faults, conventions --------------------------------------------------
def test_any_rtc_beta_runs_one_compiled_program(backend):
    m = backend.metadata
    ctx = backend.encode(np.zeros(m.obs_shape, np.float32))
    w = np.random.default_rng(0).standard_normal(m.noise_shape).astype(np.float32)
    y, wt = np.ones(m.chunk_shape, np.float32), np.ones(m.H, np.float32)
    before = backend._denoise_rtc._cache_size()
    chunks = [backend.denoise(ctx, w, rtc.Guidance(y, wt, b)) for b in (0.5, 1.0, 2.5, 7.25, 10.0, 33.0)]
    assert backend._denoise_rtc._cache_size() == before <= 1
    assert not np.array_equal(chunks[0], chunks[-1])  # beta acts
    policy = nnx.merge(backend._graphdef, backend._params)  # the same numbers as the static-beta sampler
    np.testing.assert_array_equal(chunks[3], np.asarray(flow.denoise(policy, ctx, w, rtc.Guidance(y, wt, 7.25))))


def test_a_killed_server_is_reported_and_a_restarted_one_used_again(backend):
    server = PolicyServer(backend, ServerConfig(port=0))
    port = server.start()
    remote = RemoteBackend(PolicyClient("127.0.0.1", port, timeout_s=2.0))
    assert remote.denoise(remote.encode(np.zeros(OBS, np.float32)), np.zeros((H, A), np.float32)).shape == (H, A)
    server.stop()
    with pytest.raises(ConnectionLost):
        remote.encode(np.zeros(OBS, np.float32))
    with pytest.raises(ConnectionError, match="no policy server"):
        remote.reconnect(timeout_s=0.3)
    again = PolicyServer(backend, ServerConfig(port=port))
    again.start()
    try:
        remote.reconnect(timeout_s=5.0)
        assert remote.denoise(remote.encode(np.zeros(OBS, np.float32)), np.zeros((H, A), np.float32)).shape == (H, A)
    finally:
        remote.client.close()
        again.stop()


def test_the_runtime_holds_through_a_server_outage_and_reports_it(backend):
    env = TraceEnv(max_steps=100_000, action_dim=A)
    robot = RecordingRobot(env)
    server = PolicyServer(backend, ServerConfig(port=0))
    port = server.start()
    remote = RemoteBackend(PolicyClient("127.0.0.1", port, timeout_s=2.0))
    spec = mdp.RolloutSpec(timing=Timing(H, 4, 2, 1), noise=NoiseConfig("full"))
    state = {"server": server}

    def outage(rt):  # 1 s in: the server goes away; 1 s later a new one listens on the same port
        now = time.perf_counter() - rt._t0
        if state["server"] is server and now > 1.0:
            server.stop()
            state["server"], state["down_at"] = None, now
        elif state["server"] is None and now > state["down_at"] + 1.0:
            state["server"] = PolicyServer(backend, ServerConfig(port=port))
            state["server"].start()

    import threading

    def restarter(rt):
        while not rt.clock.stop:
            outage(rt)
            time.sleep(0.05)

    hooks = R.Hooks(on_start=lambda rt: threading.Thread(target=restarter, args=(rt,), daemon=True).start())
    try:
        report, rt = R.run(robot, remote, spec, R.RealtimeConfig(rate_hz=50, duration_s=4.0, d=3, d_rl=2), hooks=hooks)
    finally:
        if state["server"] is not None:
            state["server"].stop()
        remote.client.close()
    assert rt.worker_error is None
    assert len(report["server_outages"]) == 1 and not report["server_lost_at_end"]
    out = report["server_outages"][0]
    assert out["restored_at_s"] is not None and out["restored_at_s"] - out["lost_at_s"] >= 0.5
    after = [d for d in rt.decisions if d["wall_time"] - rt.decisions[0]["wall_time"] > out["restored_at_s"] - 0.5]
    assert after, "no chunk was decided after the server came back"
    assert all(np.isfinite(a).all() for a in robot.sent) and report["steps"] == len(robot.sent)


def test_healthz_and_the_api_key(backend):
    server = PolicyServer(backend, ServerConfig(port=0, api_key="s3cret"))
    port = server.start()
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=5) as r:
            assert r.status == 200 and r.read().strip() == b"OK"
        with pytest.raises(ConnectionError, match="401"):
            PolicyClient("127.0.0.1", port, connect_timeout_s=2.0)
        with pytest.raises(ConnectionError, match="401"):
            PolicyClient("127.0.0.1", port, connect_timeout_s=2.0, api_key="wrong")
        with PolicyClient("127.0.0.1", port, api_key="s3cret") as c:
            assert c.infer(np.zeros(OBS, np.float32))["actions"].shape == (H, A)
    finally:
        server.stop()


def test_a_port_in_use_is_a_one_line_error():
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        port = held.getsockname()[1]
        with pytest.raises(OSError, match=f"cannot serve on 127.0.0.1:{port}.*choose another --port"):
            check_port_free("127.0.0.1", port)


def test_calibration_times_the_pi_rl_that_will_act(backend):
    env = TraceEnv(max_steps=100_000, action_dim=A)
    spec = mdp.RolloutSpec(timing=Timing.placeholder(H, 4), noise=NoiseConfig("full"))
    acting = sac.SACConfig(hidden=64, depth=2, num_critics=2)
    report, _ = R.run(SimulatedRobot(env), backend, spec, R.RealtimeConfig(rate_hz=50, duration_s=0.5, calibration_calls=30),
                      act_mode="warmup", acting=acting)
    assert report["calibration"]["pi_rl"] == "policy" and report["calibration"]["calls"] == 30
    report, _ = R.run(SimulatedRobot(env), backend, spec, R.RealtimeConfig(rate_hz=50, duration_s=0.5, calibration_calls=5),
                      act_mode="warmup")
    assert report["calibration"]["pi_rl"] == "warmup"


def test_the_placeholder_timing_says_what_to_change():
    assert Timing.placeholder(8, 4) == Timing(8, 4, 4, 0)
    assert Timing.placeholder(50, 20).d == 20 and Timing.placeholder(8, 4, "sync").d == 0
    with pytest.raises(ConfigError, match="lower --e below 8"):
        Timing.placeholder(8, 8)


def test_wire_round_trip_keeps_non_finite_detectable():
    """The wire format carries NaN faithfully, so the server's checks see what the client sent."""
    x = np.array([1.0, np.nan, np.inf], np.float32)
    y = wire.unpack(wire.pack({"obs": x}))["obs"]
    assert np.isnan(y[1]) and np.isinf(y[2])
    with pytest.raises(urllib.error.URLError):  # nothing listens there: the loopback refuses at once
        urllib.request.urlopen("http://127.0.0.1:9/healthz", timeout=1)


# ---- the wall-clock path against the step clock ----------------------------------------------------
@pytest.mark.parametrize("ending", ["success", "failure"])
def test_wall_clock_transitions_equal_the_step_clocks(backend, ending):
    """In lockstep (inference taking exactly its scheduled ticks, `Runtime.run_lockstep` on a
    `LockstepRobot`), the transitions the online learner would train on, built by the wall-clock
    runtime's worker and episode closing, equal the step clock's, across episode ends with a
    success or a failure terminal and with RTC guidance."""
    from arli.drivers.host import StepClock
    from arli.runtime.robot import LockstepRobot

    env = TraceEnv(max_steps=40, action_dim=A, **({"success_step": 18} if ending == "success" else {"fail_step": 13}))
    spec = mdp.RolloutSpec(timing=Timing(H, 4, 3, 1), noise=NoiseConfig("full"), rtc=RTCConfig(), gamma=0.97)
    agent = sac.create(jax_key(0), sac.SACConfig(hidden=16, depth=1, num_critics=2), spec.rl_state_dim(OBS, A), spec.w_dim(A))

    robot = LockstepRobot(env)
    rt = R.Runtime(robot, Engine(spec, backend, agent, "mean"), R.RealtimeConfig(d=3, d_rl=1))
    robot.reset()
    rt.engine.start_episode(robot.hold())
    rt.run_lockstep(70)
    wall = [tr for ep in rt.episodes if ep["done"] for tr in ep["transitions"]]
    ended = sum(ep["done"] for ep in rt.episodes)

    clock = StepClock(env, Engine(spec, backend, agent, "mean"), jax_key(1))
    steps, episodes = [], 0
    while episodes < ended:
        out = clock.cycle(jax_key(2 + len(steps)))
        if out.transition is not None:
            steps.append(out.transition)
        episodes += out.episode_over
    assert ended >= 2 and len(wall) == len(steps) > 0
    for k, (a, b) in enumerate(zip(wall, steps)):
        for field in ("obs", "actions", "rewards", "masks", "discounts", "next_obs"):
            np.testing.assert_array_equal(np.asarray(a[field]), np.asarray(b[field]), err_msg=f"transition {k}: {field}")
    assert any(float(t["masks"]) == 0.0 for t in wall)  # the terminal is among them


def jax_key(i):
    import jax

    return jax.random.PRNGKey(i)


def test_error_replies_of_a_server_lose_their_chunk_not_the_run(backend):
    """A served policy that returns NaN every third call after the warm-up (the client's two calls
    and the runtime's one decision): the server answers those with error replies, the runtime
    counts them, keeps playing what is committed and goes on deciding."""
    server = PolicyServer(NaNBackend(backend, every=3, after=3), ServerConfig(port=0))
    port = server.start()
    remote = RemoteBackend(PolicyClient("127.0.0.1", port, timeout_s=5.0))
    robot = RecordingRobot(TraceEnv(max_steps=100_000, action_dim=A))
    spec = mdp.RolloutSpec(timing=Timing(H, 4, 3, 2), noise=NoiseConfig("full"))
    try:
        report, rt = R.run(robot, remote, spec, R.RealtimeConfig(rate_hz=20, duration_s=2.5, d=3, d_rl=2))
    finally:
        remote.client.close()
        server.stop()
    assert rt.worker_error is None
    assert report["backend_errors"] >= 3 and report["chunks"] >= 3
    assert "non_finite" in report["backend_error_examples"][0]
    assert all(np.isfinite(a).all() for a in robot.sent)
