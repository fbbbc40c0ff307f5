"""`arli robot` end to end on the toy task: in process through the CLI, and against a policy server
on 127.0.0.1 (episodes end and restart at the wall clock)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arli import cli
from arli.agents import dsrl
from arli.runtime.cli import RobotArgs, robot
from arli.runtime import session
from arli.runtime.session import Session, local_backend
from arli.runtime.server import PolicyServer, ServerConfig


def test_arli_robot_in_process_writes_its_report(tmp_path):
    out = tmp_path / "report.json"
    # d fixed: a delay measured on a loaded CI machine may not fit e = 4 (that refusal is tested elsewhere)
    cli.main(["robot", "--env", "toy", "--duration-s", "1.5", "--d", "3", "--d-rl", "1", "--out", str(out)])
    r = json.loads(out.read_text())
    assert r["steps"] == 75 and r["rate_hz"] == 50.0 and r["backend"] == "in-process"
    assert r["episodes"] >= 1 and r["transitions"] > 0  # toy episodes are 40 steps: they end and restart
    assert {"encode", "pi_rl", "denoise"} == set(r["latency_ms"]) and 0 <= r["d_rl"] <= r["d"] <= 4
    assert set(r["max_action_jump"]) == {"boundary", "within_chunk"}


class RecordingBackend:
    """A served backend that keeps the noise and the chunk of every `denoise` it answers (the real
    backend computes them)."""

    def __init__(self, inner):
        self.inner, self.metadata, self.served = inner, inner.metadata, []

    def encode(self, obs):
        return self.inner.encode(obs)

    def denoise(self, context, w, guidance=None):
        chunk = self.inner.denoise(context, w, guidance)
        self.served.append((np.array(w), np.array(chunk)))
        return chunk

    def warmup(self, beta=None):
        self.inner.warmup(beta)


def test_arli_robot_against_a_policy_server(monkeypatch):
    """The actions come from the server: each chunk decided is one denoise request carrying that
    decision's noise, every tick plays the served chunk's entry the schedule names, and every
    chunk was ready in time (no late or skipped chunk, nothing filled in)."""
    backend = local_backend("toy", None, 0.0)
    backend.warmup(5.0)
    served = RecordingBackend(backend)
    server = PolicyServer(served, ServerConfig(port=0))
    port = server.start()
    runtimes = []  # what `arli robot` ran (the command returns only its report)
    run = session.run

    def kept_run(*args, **kwargs):
        report, runtime = run(*args, **kwargs)
        runtimes.append(runtime)
        return report, runtime

    monkeypatch.setattr(session, "run", kept_run)
    try:
        r = robot(RobotArgs(session=Session(env="toy", server=f"127.0.0.1:{port}"), duration_s=1.0, d=4, d_rl=2))
    finally:
        server.stop()
    assert r["steps"] == 50 and r["backend"].startswith("server") and (r["d"], r["d_rl"]) == (4, 2)
    assert r["chunks"] > 5
    rt = runtimes[0]
    assert len(rt.decisions) == r["chunks"]
    chunks = {}  # (episode, j) -> the chunk the server answered with for that decision's noise
    T, A = rt.engine.timing, rt.engine.A
    for dec in rt.decisions:  # pi_rl's w as the [H, A] noise the engine sends
        noise = np.asarray(dsrl.to_chunk_noise(dec["w"], rt.engine.spec.noise, T.H, A), np.float32)
        answers = [c for w, c in served.served if np.array_equal(w, noise)]
        assert len(answers) == 1, f"chunk {dec['j']} of episode {dec['episode']}: {len(answers)} server requests"
        chunks[dec["episode"], dec["j"]] = answers[0]
    timing = {k: r[k] for k in ("late_decisions", "deadline_misses", "skipped_chunks", "fallback_ticks", "hold_ticks")}
    assert not any(timing.values()), timing
    for episode, t, p in rt.played:  # so every chunk action played is the server's
        if p.source.kind == "chunk":
            assert p.how == "committed" and (episode, p.source.chunk) in chunks, (episode, t, str(p.source), p.how)
            np.testing.assert_array_equal(p.action, chunks[episode, p.source.chunk][p.source.index], err_msg=f"step {t}")


def test_arli_robot_refuses_a_bad_server_address(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["robot", "--env", "toy", "--server", "nowhere"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert "must be host:port, got 'nowhere'" in err, err  # refused while parsing, with what to pass
