"""Faults injected into real runtime processes on the loopback -> results/runtime/faults.json.

    python benchmarks/runtime_faults.py [--duration-s 14] [--out results/runtime/faults.json]

Every scenario runs the project's own commands as separate processes (`arli serve`, `arli robot`,
`arli online`) on 127.0.0.1 with the shipped toy base policy, injects one fault, and records what
the run reports. The robot runs at 20 Hz with d = 3, d_rl = 2 given (the faults are the subject
here, not the calibration):

- `server_killed`: `arli robot --server` runs; 3 s in, the server gets SIGKILL; 1 s later a new
  `arli serve` starts on the same port (it listens once its warm-up has compiled). Expected: a clear line on stderr, the robot holds, reconnects
  (after how long is recorded), the report is written and the exit code is 0.
- `server_never_back`: the same without the restart. Expected: the report is still written with
  the outage open, and `arli robot` exits with code 3 and a one-line message.
- `server_paused`: the server gets SIGSTOP for 5 s, then SIGCONT (under the client's 10 s timeout).
  Expected: no outage, exit code 0, the pause seen as late chunks.
- `learner_killed`: `arli online debug-toy` runs; 4 s after its learner starts, the learner gets
  SIGKILL (the handle restarts it from its checkpoint), and the run is resumed once more. Expected:
  every transition the actor recorded is in the learner's buffer at the end (transitions lost: 0).
- `worker_stalled_at_reset`: in this process, the wall-clock runtime with 12-step episodes whose
  inference worker stalls 60 ms before each decision late in an episode. Expected: the run goes on.

Runs are bounded (each process has a timeout) and everything listens on the loopback only.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from arli import checkpoint

ARLI = [sys.executable, "-m", "arli.cli"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def serve(port: int, log: Path) -> subprocess.Popen:
    """`arli serve` of the toy policy on `port`, once it listens."""
    proc = subprocess.Popen(ARLI + ["serve", "--env", "toy", "--port", str(port)], stdout=log.open("a"),
                            stderr=subprocess.STDOUT)
    deadline = time.time() + 120
    while time.time() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc
        if proc.poll() is not None:
            raise RuntimeError(f"arli serve exited with {proc.returncode}; see {log}")
        time.sleep(0.2)
    proc.kill()
    raise RuntimeError(f"arli serve did not listen on {port} within 120 s; see {log}")


def robot(port: int, duration_s: float, out: Path, log: Path) -> subprocess.Popen:
    return subprocess.Popen(ARLI + ["robot", "--env", "toy", "--server", f"127.0.0.1:{port}", "--duration-s",
                                    str(duration_s), "--rate-hz", "20", "--d", "3", "--d-rl", "2", "--server-timeout-s", "10",
                                    "--out", str(out)],
                            stdout=log.open("a"), stderr=subprocess.STDOUT)


def wait_for_run(proc: subprocess.Popen, log: Path, marker: str = "", timeout_s: float = 300) -> None:
    """Until the robot's control loop runs (after warm-up and calibration: `marker` in its log)."""
    deadline = time.time() + timeout_s
    while time.time() < deadline and proc.poll() is None:
        if marker in log.read_text():
            return
        time.sleep(0.2)


def server_scenario(name: str, work: Path, duration_s: float) -> dict:
    port = free_port()
    slog, rlog, out = work / f"{name}_serve.log", work / f"{name}_robot.log", work / f"{name}_report.json"
    rlog.write_text("")
    server = serve(port, slog)
    bot = robot(port, duration_s, out, rlog)
    wait_for_run(bot, rlog, "[arli robot] d=")  # after warm-up and calibration
    t_start = time.time()
    time.sleep(3.0)  # the fault lands 3 s into the run
    rec: dict = {"scenario": name}
    try:
        if name == "server_paused":
            os.kill(server.pid, signal.SIGSTOP)
            time.sleep(5.0)
            os.kill(server.pid, signal.SIGCONT)
            rec["paused_s"] = 5.0
        else:
            os.kill(server.pid, signal.SIGKILL)
            server.wait()
            rec["killed_at_s"] = time.time() - t_start
            if name == "server_killed":
                time.sleep(1.0)
                rec["restart_started_at_s"] = time.time() - t_start
                server = serve(port, slog)  # a new process: its warm-up compiles before it listens
                rec["listening_again_at_s"] = time.time() - t_start
        rc = bot.wait(timeout=duration_s + 300)
    finally:
        for p in (bot, server):
            if p.poll() is None:
                p.kill()
    rec["exit_code"] = rc
    rec["report_written"] = out.exists()
    report = json.loads(out.read_text()) if out.exists() else {}
    rec["outages"] = report.get("server_outages")
    rec["server_lost_at_end"] = report.get("server_lost_at_end")
    if rec["outages"]:
        o = rec["outages"][0]
        rec["reconnected_after_s"] = None if o["restored_at_s"] is None else o["restored_at_s"] - o["lost_at_s"]
    for k in ("steps", "chunks", "deadline_misses", "late_decisions", "hold_ticks", "refused_chunks", "blocked_actions"):
        rec[k] = report.get(k)
    rec["stderr_lines"] = [line for line in rlog.read_text().splitlines() if line.startswith(("[arli runtime]", "arli robot"))]
    return rec


def learner_scenario(work: Path) -> dict:
    run_dir = work / "online"
    preset = ["debug-toy", "--duration-s", "12", "--learner.checkpoint-every-s", "1.0"]
    log = work / "online.log"
    proc = subprocess.Popen(ARLI + ["online", "--run-dir", str(run_dir)] + preset, stdout=log.open("w"),
                            stderr=subprocess.STDOUT)
    killed = None
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and killed is None:
        time.sleep(0.5)
        text = log.read_text()
        if "[arli online] episode" in text:  # the learner is up and episodes flow
            time.sleep(2.0)
            kids = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
            for pid in kids:
                cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
                if "spawn_main" in cmdline and "resource_tracker" not in cmdline:
                    os.kill(int(pid), signal.SIGKILL)
                    killed = int(pid)
    rc = proc.wait(timeout=300)
    rc2 = subprocess.run(ARLI + ["online", "--run-dir", str(run_dir), "--resume"] + preset, stdout=log.open("a"),
                         stderr=subprocess.STDOUT, timeout=300).returncode
    summary = json.loads((run_dir / "summary.json").read_text())
    recorded = summary["episode/transitions"]
    in_buffer = summary["learner"].get("transitions")
    return {"scenario": "learner_killed", "killed_pid": killed, "exit_code": rc, "resume_exit_code": rc2,
            "sessions": summary["sessions"], "episodes": summary["episode/count"],
            "transitions_recorded": recorded, "transitions_in_learner": in_buffer,
            "transitions_lost": None if in_buffer is None else recorded - in_buffer,
            "learner_restarts": [json.loads(line).get("actor/learner_restarts")
                                 for line in (run_dir / "actor" / "sessions.jsonl").read_text().splitlines()]}


def stall_scenario() -> dict:
    import numpy as np
    from flax import nnx

    from arli import mdp
    from arli.agents.dsrl import NoiseConfig
    from arli.config import Timing
    from arli.envs.toy import ToyEnv
    from arli.policies import flow
    from arli.policies.protocol import FlowBackend
    from arli.runtime import realtime as R
    from arli.runtime.robot import SimulatedRobot

    env = ToyEnv()
    backend = FlowBackend(flow.FlowPolicy(flow.FlowPolicyConfig(obs_dim=env.obs_dim, action_dim=env.action_dim, H=8,
                                                                hidden=16, depth=1, context_dim=4), rngs=nnx.Rngs(0)))
    spec = mdp.RolloutSpec(timing=Timing(8, 4, 2, 1), noise=NoiseConfig("full"))
    stalls = []

    def stall(rt):
        if rt.clock.t >= 32:  # the toy episode lasts 40 steps
            stalls.append(rt.clock.t)
            time.sleep(0.06)

    report, rt = R.run(SimulatedRobot(env), backend, spec, R.RealtimeConfig(rate_hz=50, duration_s=8.0, d=2, d_rl=1),
                       hooks=R.Hooks(before_decision=stall))
    return {"scenario": "worker_stalled_at_reset", "stalls": len(stalls), "episodes": report["episodes"],
            "steps": report["steps"], "worker_error": None if rt.worker_error is None else repr(rt.worker_error),
            "chunks": report["chunks"], "deadline_misses": report["deadline_misses"], "run_went_on": rt.worker_error is None}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n", 1)[1])
    p.add_argument("--duration-s", type=float, default=30.0, help="length of each `arli robot` run after calibration")
    p.add_argument("--scenarios", nargs="+", default=["server_killed", "server_never_back", "server_paused",
                                                       "learner_killed", "worker_stalled_at_reset"])
    p.add_argument("--out", default="results/runtime/faults.json", help="where the records are written (JSON)")
    args = p.parse_args()
    work = Path(tempfile.mkdtemp(prefix="arli-faults-"))
    out = {"benchmark": "runtime_faults", "machine": checkpoint.machine(), "scenarios": {}}
    if Path(args.out).exists():  # scenarios run one call at a time are kept, each with its own command
        out = json.loads(Path(args.out).read_text())
    for name in args.scenarios:
        t0 = time.time()
        if name.startswith("server_"):
            rec = server_scenario(name, work, args.duration_s)
        elif name == "learner_killed":
            rec = learner_scenario(work)
        else:
            rec = stall_scenario()
        rec["wall_s"] = time.time() - t0
        rec["command"] = "python " + " ".join(sys.argv)
        rec["work_dir"] = str(work)
        out["scenarios"][name] = rec
        print(json.dumps(rec), flush=True)
        checkpoint.write_json(args.out, out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
