"""Online RL at the wall clock: the episode format, success labelers, the learner's phases and its
recovery from SIGKILL, and `arli online` end to end (a real actor on the toy task, a real learner
process, parameters synced between decisions, a resumed session)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import time

import jax
import numpy as np
import pytest

from arli import cli
from arli.agents import dsrl
from arli.agents.sac import SACConfig
from arli.config import ConfigError
from arli.runtime import episodes as E
from arli.runtime import learner as L
from arli.runtime import online
from arli.runtime.handles import LocalLearner
from arli.runtime.labels import CallbackLabeler, EnvLabeler, KeyLabeler, LabeledRobot
from arli.runtime import session
from arli.runtime.robot import SimulatedRobot
from arli.runtime.server import PolicyServer, ServerConfig
from conftest import TraceEnv

O, A, D, W = 3, 2, 2, 2  # obs, action, delay, noise sizes of the synthetic episodes
R = 2 * O + D * A  # s_rl of the full variant


def synthetic_episode(index: int, n: int, rng: np.random.Generator, finished: bool = True) -> E.Episode:
    """An episode of n decisions with random contents, built the way the actor builds one."""
    dec = [dict(obs_b=rng.normal(size=O), intermediate=rng.normal(size=(D, A)), obs_rl=rng.normal(size=O),
                s_rl=rng.normal(size=R), w=rng.uniform(-0.5, 0.5, W), j=i, backbone_step=4 * i, rl_step=4 * i + 1,
                ready_step=4 * i + 2, due_step=4 * i + 2, param_version=i // 2,
                latency_ms={"encode": 1.0, "pi_rl": 0.5, "denoise": 2.0}, wall_time=1e9 + i) for i in range(n)]
    m = n if finished else max(n - 1, 0)
    trans = [dict(obs=dec[i]["s_rl"], actions=dec[i]["w"], rewards=np.float32(-1), masks=np.float32(1),
                  discounts=np.float32(0.99), next_obs=rng.normal(size=R)) for i in range(m)]
    meta = dict(success=bool(index % 2), done=finished, truncated=False, finished=finished, label_source="env",
                steps=4 * n, duration_s=4 * n / 50.0)
    return E.from_decisions(index, dec, trans, meta, O, A, D, R, W)


# ---- episode format --------------------------------------------------------------------------------
def test_episode_format_round_trips_and_refuses_damaged_files(tmp_path):
    rng = np.random.default_rng(0)
    ep = synthetic_episode(7, 5, rng)
    path = E.write(tmp_path, ep)
    assert path.name == "000007.npz" and E.list_episodes(tmp_path) == [path]
    back = E.read(path)
    assert set(back.arrays) == set(E.DECISION_KEYS) | set(E.TRANSITION_KEYS)
    for k, v in ep.arrays.items():
        assert back.arrays[k].dtype == v.dtype and back.arrays[k].shape == v.shape, k
        np.testing.assert_array_equal(back.arrays[k], v, err_msg=k)
    assert back.meta == {"format": E.FORMAT, "version": E.VERSION, **ep.meta} and back.num_transitions == 5
    assert E.read_meta(path)["transitions"] == 5
    # plain numpy reads it (no pickles), with the documented shapes
    with np.load(path, allow_pickle=False) as z:
        assert z["a_inter"].shape == (5, D, A) and z["s_b"].shape == (5, O) and z["latency_ms"].shape == (5, 3)
    # an episode the run stopped: one transition fewer than decisions; an empty one keeps its shapes
    cut, empty = synthetic_episode(8, 3, rng, finished=False), synthetic_episode(9, 0, rng)
    E.write(tmp_path, cut), E.write(tmp_path, empty)
    assert E.read(E.episode_dir(tmp_path) / "000008.npz").num_transitions == 2
    assert E.read(E.episode_dir(tmp_path) / "000009.npz").arrays["obs"].shape == (0, R)
    assert E.next_index(tmp_path) == 10
    # a temporary file of a write in progress is not an episode; a damaged file says what to do
    (E.episode_dir(tmp_path) / ".000010.npz.abc.tmp").write_bytes(b"partial")
    assert [p.name for p in E.list_episodes(tmp_path)] == ["000007.npz", "000008.npz", "000009.npz"]
    (E.episode_dir(tmp_path) / "000011.npz").write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="restore it or delete it"):
        E.read(E.episode_dir(tmp_path) / "000011.npz")
    # put (what a Ray learner receives) is idempotent and refuses damaged bytes
    assert not E.put(tmp_path, "000007.npz", b"anything")  # already there: untouched
    assert E.put(tmp_path / "other", "000007.npz", E.to_bytes(ep))
    with pytest.raises(ValueError):
        E.put(tmp_path / "other", "000012.npz", b"not an npz")
    with pytest.raises(ValueError, match="lacks"):
        E.to_bytes(E.Episode(meta={"index": 0}, arrays={}))


def test_successes_per_hour_counts_a_failure_at_twice_the_mean_success_duration():
    rec = lambda s, t: {"success": s, "duration_s": t, "finished": True}
    # two successes of 10 s and 20 s (mean 15 s) and one failure (30 s): 2 per 60 s
    assert E.successes_per_hour([rec(True, 10), rec(False, 99), rec(True, 20)]) == pytest.approx(120.0)
    assert E.successes_per_hour([rec(False, 5)] * 3) == 0.0
    # only the last 20 ended episodes count; an unfinished one is left out
    recs = [rec(False, 1)] * 30 + [rec(True, 36)] * 20 + [{"success": False, "duration_s": 1, "finished": False}]
    assert E.successes_per_hour(recs) == pytest.approx(100.0)


# ---- labelers ----------------------------------------------------------------------------------------
def _run_until(robot, pred, timeout=3.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        o = robot.observe()
        if pred(o):
            return o
        time.sleep(0.005)
    raise AssertionError(f"no observation satisfied the condition in {timeout} s; last {robot.observe()}")


def _started(labeler, env=TraceEnv(max_steps=10_000), max_steps=None):
    robot = LabeledRobot(SimulatedRobot(env), labeler, max_steps)
    robot.start(time.perf_counter(), 0.005)  # 200 Hz
    return robot


def test_env_labeler_takes_success_from_the_env_and_max_steps_times_out():
    robot = _started(EnvLabeler(), TraceEnv(max_steps=10_000, success_step=6))
    try:
        o = _run_until(robot, lambda o: o.done)
        assert o.success and o.step == 6 and robot.label_source == "env"
    finally:
        robot.stop()
    robot = _started(EnvLabeler(), max_steps=4)  # a real robot's time-out: truncated, not a failure terminal
    try:
        o = _run_until(robot, lambda o: o.done)
        assert o.truncated and not o.success and o.step >= 4 and robot.label_source == "timeout"
    finally:
        robot.stop()


def test_callback_labeler_ends_episodes_with_its_verdict():
    seen = []  # every observation the labeler was shown, in order

    def verdict(o):
        seen.append(float(o.obs[0]))
        return True if o.obs[0] >= 5 else None

    robot = _started(CallbackLabeler(verdict))
    try:
        o = _run_until(robot, lambda o: o.done)
        # the label ends the episode on the first observation it was given for, whichever step the
        # robot thread had reached when the control loop read it (later on a loaded machine)
        assert o.success and robot.label_source == "callback"
        assert o.obs[0] == seen[-1] >= 5 and all(v < 5 for v in seen[:-1])
        time.sleep(0.05)
        assert robot.observe() == o, "the label stays until the next reset"
        assert not robot.reset().done and not robot.observe().done
    finally:
        robot.stop()
    with pytest.raises(TypeError, match="True, False or None"):
        CallbackLabeler(lambda o: 1).label(o)


def test_key_labeler_reads_s_and_f_and_drops_keys_pressed_between_episodes():
    r, w = os.pipe()
    keys = KeyLabeler(fd=r)
    robot = _started(keys)
    try:
        os.write(w, b"xq")  # not labels
        time.sleep(0.1)
        assert not robot.observe().done
        os.write(w, b"s")
        o = _run_until(robot, lambda o: o.done)
        assert o.success and robot.label_source == "key"
        os.write(w, b"f")  # pressed after the episode ended, before the reset: dropped
        time.sleep(0.1)
        robot.reset()
        time.sleep(0.1)
        assert not robot.observe().done
        os.write(w, b"F")
        o = _run_until(robot, lambda o: o.done)
        assert not o.success and not o.truncated and keys.presses == ["s", "f", "F"]
    finally:
        robot.stop()
        os.close(w), os.close(r)
    with pytest.raises(ValueError, match="cannot mean success and failure"):
        KeyLabeler(fd=0, success_keys="s", failure_keys="s")


# ---- learner -------------------------------------------------------------------------------------------
def test_learner_phases_warmup_offline_then_utd_per_online_transition():
    cfg = L.LearnerConfig(sac=SACConfig(utd=3), warmup_transitions=10, offline_steps=40)
    assert L.due(cfg, L.Progress(transitions=9)) == ("warmup", 0)
    assert L.due(cfg, L.Progress(transitions=10)) == ("offline", 40)
    assert L.due(cfg, L.Progress(transitions=12, offline_steps=40)) == ("online", 0)  # begins now
    assert L.due(cfg, L.Progress(transitions=15, offline_steps=40, online_start=12, online_steps=4)) == ("online", 5)
    assert L.due(cfg, L.Progress(transitions=15, offline_steps=40, online_start=12, online_steps=20)) == ("online", 0)
    assert online.newer(None, ("a", 1)) and online.newer(("a", 1), ("a", 2)) and not online.newer(("a", 2), ("a", 2))
    assert online.newer(("a", 9), ("b", 3)), "a restarted learner's older version still replaces a dead one's"
    assert not online.newer(("a", 9), ("a", 3))
    assert L.blocks(0) == [] and L.blocks(L.ADD_ROWS + 3) == [(0, L.ADD_ROWS), (L.ADD_ROWS, 3)]
    with pytest.raises(ConfigError, match="buffer-capacity"):
        L.LearnerConfig(warmup_transitions=100, buffer_capacity=50)


def test_the_paper_real_world_preset_and_its_warmup_noise_clip():
    p = online.get_preset("paper_real")
    assert (p.learner.warmup_transitions, p.learner.offline_steps) == (1200, 24_000)
    assert p.noise.warmup_clip == 0.5 and p.noise.warmup_sigma == 1.0
    s = p.learner.sac
    assert (s.hidden, s.depth, s.num_critics, s.utd, s.b_w, s.batch_size) == (128, 3, 10, 20, 0.5, 256)
    assert (p.e, p.rtc.beta) == (20, 10.0)
    w = np.stack([dsrl.sample_warmup_noise(jax.random.PRNGKey(i), p.noise, 50, 6, s.b_w) for i in range(64)])
    assert np.abs(w).max() <= 0.5 and np.mean(np.abs(w) >= 0.499) > 0.3  # N(0, 1) clipped to +-0.5
    with pytest.raises(ConfigError, match="lower --e below 8"):
        online.online_spec(p, 8)  # H = 8 (the shipped Kinetix policies) cannot execute 20 actions
    with pytest.raises(ConfigError, match="residual"):
        online.OnlineConfig(method="residual")


def _small_learner(**kw) -> L.LearnerConfig:
    return L.LearnerConfig(sac=SACConfig(hidden=16, depth=1, num_critics=2, batch_size=8, utd=2, b_w=0.5),
                           warmup_transitions=12, offline_steps=8, buffer_capacity=1000, block_steps=4,
                           checkpoint_every_s=1e6, poll_s=0.02, **kw)


def _wait(handle, pred, timeout=60.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        msg = handle.poll(wait_s=0.2)
        if msg is not None and pred(msg):
            return msg
    raise AssertionError("the learner never reported the expected state")


@pytest.mark.slow
def test_a_learner_killed_with_sigkill_restarts_from_its_checkpoint_with_every_recorded_transition(tmp_path):
    """Its checkpoint holds episodes 0-2 (written when the online phase began); 3-5 were only in its
    memory when it was killed. The restarted learner must hold all six, each once, in order."""
    rng = np.random.default_rng(1)
    eps = [synthetic_episode(i, 70 if i == 4 else 5 + i, rng) for i in range(6)]  # 70: more than one insert
    for ep in eps[:3]:
        E.write(tmp_path, ep)
    cfg = _small_learner()
    handle = LocalLearner(cfg, tmp_path, max_restarts=1)
    handle.start(R, W)
    try:
        hello = handle.wait_ready(120)
        assert hello["transitions"] == 18 and hello["params"] is None and hello["restored_episodes"] == 0
        first = _wait(handle, lambda m: m["params"] is not None)  # offline steps done, checkpoint written
        assert first["gradient_steps"] >= cfg.offline_steps
        for ep in eps[3:]:
            E.write(tmp_path, ep)
        total = sum(ep.num_transitions for ep in eps)
        busy = _wait(handle, lambda m: m["transitions"] == total and m["gradient_steps"] > first["gradient_steps"])
        pid = handle.pid
        os.kill(pid, signal.SIGKILL)
        again = _wait(handle, lambda m: m["pid"] != pid)  # the supervisor restarted it
        assert again["restored_episodes"] == 3, "the restart must come from the checkpoint, not from memory"
        assert again["transitions"] == total and again["gradient_steps"] >= first["gradient_steps"]
        assert handle.restarts == 1
    finally:
        progress = handle.stop()
    assert progress["episodes"] == [E.episode_name(i) for i in range(6)] and progress["transitions"] == total
    lr = L.Learner(cfg, tmp_path, R, W)
    assert lr.open()
    rows = jax.tree_util.tree_map(lambda x: np.asarray(x[: int(lr.buffer.size)]), lr.buffer.data)
    want = E.concat_transitions(eps)
    assert int(lr.buffer.size) == total
    for k in E.TRANSITION_KEYS:
        np.testing.assert_array_equal(rows[k], want[k].astype(np.float32), err_msg=k)


# ---- end to end ----------------------------------------------------------------------------------------
def _episodes(run_dir):
    return [E.read(p) for p in E.list_episodes(run_dir)]


def _learner_start_s(run_dir) -> float:
    """Seconds a debug_toy learner takes here and now from its spawn to ready (imports and its
    compilation, at its default nice 10): how fast this machine runs a learner at the moment. It
    also fills the test session's compilation cache for the session's own learner."""
    handle = LocalLearner(online.get_preset("debug_toy").learner, run_dir, max_restarts=0)
    t0 = time.monotonic()
    handle.start(12, 1)  # ARLI's s_rl (4 + d 4 x 1 + 4) and w (1, repeated noise) on the toy task
    try:
        handle.wait_ready(600)
        return time.monotonic() - t0
    finally:
        handle.stop()


def _learner_timeline(run) -> str:
    """The learner's logged rows (seconds after the first, phase, gradient steps, transitions)."""
    path = run / "learner" / "metrics.jsonl"
    rows = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
    return "; ".join(f"{r['time'] - rows[0]['time']:.1f}s {r['learner/phase']} {r['learner/gradient_steps']} steps "
                     f"{r['learner/transitions']} tr" for r in rows)


@pytest.mark.slow
def test_arli_online_end_to_end_records_episodes_trains_syncs_and_resumes(tmp_path, capsys):
    """The session lengths scale with the measured learner start-up: a learner at nice 10 must get
    past its warm-up (16 transitions) and 20 offline steps into the online phase within the first
    session, which on an unloaded machine takes a few seconds of the 12 s; on a loaded one the
    learner runs slower by about as much as its start-up did (measured beside busy processes on both
    cores: the online phase began 24 s into a learner whose start-up took over 60 s, and 3.4 s into
    one whose start-up took 14 s), so the session lasts one start-up when that is longer than 12 s
    (timings printed on failure)."""
    start_s = _learner_start_s(tmp_path / "probe")
    duration = min(120.0, max(12.0, start_s))
    run = tmp_path / "run"
    args = ["online", "--run-dir", str(run), "debug-toy", "--duration-s", f"{duration:.1f}"]
    cli.main(args)
    timing = lambda: (f"learner start-up {start_s:.1f} s, session {duration:.1f} s; learner log: "
                      f"{_learner_timeline(run)}")
    eps = _episodes(run)
    s = json.loads((run / "summary.json").read_text())
    assert len(eps) >= 4 and s["episode/count"] == sum(e.meta["finished"] for e in eps)
    assert {"episode/success", "episode/successes_per_hour_last20"} <= set(s)
    assert s["learner"]["gradient_steps"] > 20 and s["learner"]["online_steps"] > 0, (s["learner"], timing())
    assert s["learner"]["transitions"] == sum(e.num_transitions for e in eps) > 16
    a = s["actor"]
    assert a["actor/param_syncs"] >= 2 and a["actor/first_params_digest"] != a["actor/last_params_digest"], (a, timing())
    for e in eps:  # what the latent MDP needs, for every decision
        n, m = e.arrays["w"].shape[0], e.num_transitions
        assert m == (n if e.meta["finished"] else max(n - 1, 0)) and e.arrays["a_inter"].shape == (n, 4, 1)
        np.testing.assert_array_equal(e.arrays["obs"], e.arrays["s_rl"][:m])
        np.testing.assert_array_equal(e.arrays["actions"], e.arrays["w"][:m])
        np.testing.assert_array_equal(e.arrays["next_obs"][: m - 1], e.arrays["s_rl"][1:m])
        np.testing.assert_array_equal(e.arrays["s_rl"], np.concatenate(  # ARLI's full state, in order
            [e.arrays["s_b"], e.arrays["a_inter"].reshape(n, 4), e.arrays["s_rl_obs"]], axis=1))
        assert np.all(np.diff(e.arrays["param_version"]) >= 0)
    versions = np.concatenate([e.arrays["param_version"] for e in eps])
    w = np.concatenate([e.arrays["w"] for e in eps])
    assert (versions == 0).any() and (versions > 0).any(), "warm-up noise first, then pi_rl"
    assert np.abs(w[versions == 0]).max() <= 0.5, "warm-up noise is clipped at 0.5 (paper real-world table)"
    assert any(e.meta["success"] for e in eps) and all(e.meta["label_source"] in ("env", "none") for e in eps)
    # the learner's final checkpoint holds exactly the recorded transitions
    cfg = online.get_preset("debug_toy")
    lr = L.Learner(cfg.learner, run, eps[0].arrays["obs"].shape[1], 1)
    assert lr.open() and int(lr.buffer.size) == s["learner"]["transitions"]
    np.testing.assert_array_equal(np.asarray(lr.buffer.data["obs"][: int(lr.buffer.size)]),
                                  E.concat_transitions(eps)["obs"])

    with pytest.raises(SystemExit):  # the directory holds a run: continuing it is explicit
        cli.main(args)
    assert "--resume" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["online", "--run-dir", str(run), "--resume", "debug-toy", "--e", "3"])
    assert "e differ" in capsys.readouterr().err

    cpus = sorted(os.sched_getaffinity(0))
    split = ["--split-cores"] if len(cpus) >= 2 else []
    duration2 = min(20.0, max(2.0, start_s / 6))  # a few episodes and one more block of updates
    server = PolicyServer(session.local_backend("toy", None), ServerConfig(port=0))  # the base policy behind `arli serve`
    port = server.start()
    try:  # the second session's base policy is behind the server
        cli.main(["online", "--run-dir", str(run), "--resume", "debug-toy", "--duration-s", f"{duration2:.1f}",
                  "--server", f"127.0.0.1:{port}", *split])
        assert server.connections >= 1
        deadline = time.monotonic() + 10
        while server.num_clients() and time.monotonic() < deadline:  # the session let go of its connection
            time.sleep(0.05)
        assert server.num_clients() == 0
        # `arli robot --run-dir` plays the trained pi_rl (its mean) with the run's delays, through the server too
        cli.main(["robot", "--run-dir", str(run), "--server", f"127.0.0.1:{port}", "--duration-s", "2",
                  "--out", str(tmp_path / "play.json")])
    finally:
        server.stop()
    report = json.loads((tmp_path / "play.json").read_text())
    assert report["pi_rl"] == f"{run} (mean)" and report["backend"] == f"server 127.0.0.1:{port}"
    assert (report["d"], report["d_rl"]) == (4, 1) and report["chunks"] > 0 and report["deadline_misses"] == 0
    assert sorted(os.sched_getaffinity(0)) == cpus, "the actor's cores are restored after the session"
    eps2 = _episodes(run)
    s2 = json.loads((run / "summary.json").read_text())
    assert [e.index for e in eps2] == list(range(len(eps2))) and len(eps2) > len(eps)
    assert s2["sessions"] == 2 and s2["learner"]["gradient_steps"] > s["learner"]["gradient_steps"], \
        (s2["learner"], f"second session {duration2:.1f} s", timing())
    sessions = [json.loads(x) for x in (run / "actor" / "sessions.jsonl").read_text().splitlines()]
    assert sessions[1]["learner_at_start"]["episodes"] == len(eps), "the resumed learner starts from every episode"
    assert sessions[1]["learner_at_start"]["phase"] == "online" and eps2[len(eps)].arrays["param_version"][0] > 0
    if split:  # the learner ran on the cores the actor left it
        assert sessions[1]["learner_at_start"]["cores"] == cpus[1:], sessions[1]["learner_at_start"]
    print(f"{timing()}; second session {duration2:.1f} s")


@pytest.mark.slow
def test_online_with_a_ray_learner(tmp_path, monkeypatch):
    """The learner as a Ray actor on a local Ray: the actor sends it every episode and takes its
    publications without blocking."""
    monkeypatch.setenv("RAY_worker_niceness", "0")  # Ray's default 15 starves it beside a busy test
    # the learner at the actor's priority (by default it runs at nice 10, and beside busy processes
    # on every core it would barely run within the session)
    preset = online.get_preset("debug_toy")
    cfg = dataclasses.replace(preset, ray_address="local", duration_s=4.0, verbose=False,
                              learner=dataclasses.replace(preset.learner, nice=0))
    s = online.run_online(cfg, tmp_path)
    eps = _episodes(tmp_path)
    assert len(eps) >= 3 and s["learner"]["transitions"] == sum(e.num_transitions for e in eps)
    assert s["learner"]["online_steps"] > 0 and s["actor"]["actor/param_syncs"] >= 1, s
