"""`arli robot` end to end on the toy task: in process through the CLI, and against a policy server
on 127.0.0.1 (episodes end and restart at the wall clock)."""

from __future__ import annotations

import json

import pytest

from arli import cli
from arli.runtime.cli import RobotArgs, load_backend, robot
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


def test_arli_robot_against_a_policy_server():
    backend = load_backend("toy", None, 0.0)
    backend.warmup(5.0)
    server = PolicyServer(backend, ServerConfig(port=0))
    port = server.start()
    try:
        r = robot(RobotArgs(env="toy", server=f"127.0.0.1:{port}", duration_s=1.0, d=4, d_rl=2))
        assert r["steps"] == 50 and r["backend"].startswith("server") and (r["d"], r["d_rl"]) == (4, 2)
        assert r["chunks"] > 5
    finally:
        server.stop()


def test_arli_robot_refuses_a_bad_server_address():
    with pytest.raises(SystemExit):
        cli.main(["robot", "--env", "toy", "--server", "nowhere"])
