"""End to end: the CLI on the debug preset trains, resumes with a larger budget, evaluates, plots."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from arli import cli

pytestmark = pytest.mark.slow


def test_finetune_resume_eval_plot(tmp_path, capsys):
    run = str(tmp_path / "run")
    cli.main(["finetune", "--preset", "debug_toy", "--run-dir", run, "--env-steps", "240"])
    recs = [json.loads(x) for x in open(f"{run}/metrics.jsonl")]
    assert [r["iteration"] for r in recs] == [0, 14]  # warm-up 16 cycles x 2 envs x 4 steps, then 14 iterations
    cli.main(["finetune", "--preset", "debug_toy", "--run-dir", run, "--env-steps", "400", "--resume"])
    recs = [json.loads(x) for x in open(f"{run}/metrics.jsonl")]
    assert [r["iteration"] for r in recs] == [0, 14, 34]
    assert recs[-1]["env_steps_mean"] > recs[1]["env_steps_mean"]
    saved = json.load(open(f"{run}/config.json"))
    assert saved["config"]["env_steps"] == 400 and saved["arli_version"]
    capsys.readouterr()
    cli.main(["eval", "--run-dir", run, "--reproduce"])
    out = json.loads(capsys.readouterr().out)
    assert out["iteration"] == 34 and out["eval/success"] == recs[-1]["eval/success"]  # from the checkpoint
    cli.main(["plot", "--run-dirs", run, "--out", str(tmp_path / "p.png")])
    assert (tmp_path / "p.png").stat().st_size > 1000


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["finetune", "--preset", "nope"], "unknown preset"),
        (["finetune", "--preset", "debug_toy", "--timing.d", "6"], "d <= e"),
        (["finetune", "--preset", "debug_toy", "--method", "bogus"], "choose one of"),
        (["finetune", "--preset", "debug_toy", "--base-policy", "/nonexistent/p.msgpack"], "/nonexistent/p.msgpack"),
        (["eval", "--run-dir", "/nonexistent/run"], "config.json"),
        (["pretrain", "kinetix/l/mjc_swimmer", "--preset", "gpu"], "unknown pretrain preset"),
        (["pretrain", "toy"], "kinetix/<level>"),
    ],
)
def test_bad_input_gives_one_clear_error(tmp_path, args, fragment):
    if args[0] == "finetune":
        args = args + ["--run-dir", str(tmp_path / "r")]
    proc = subprocess.run([sys.executable, "-m", "arli.cli", *args], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert fragment in proc.stderr
    assert "Traceback" not in proc.stderr


def test_compare_runs_methods_in_processes_and_on_ray(tmp_path, monkeypatch):
    import dataclasses

    from arli import presets
    from arli.experiments import compare

    cfg = dataclasses.replace(presets.get_preset("debug_toy"), env_steps=200)
    local = compare.run_methods(cfg, ["dsrl", "arli"], tmp_path / "local", workers=2)
    # Ray starts its workers at niceness 15; beside a busy test worker they would hardly run
    monkeypatch.setenv("RAY_worker_niceness", "0")
    ray = compare.run_methods(cfg, ["arli"], tmp_path / "ray", ray_address="local")
    # same seeds, same CPU program: the same result wherever it ran
    assert local["arli"]["curve"] == ray["arli"]["curve"]
    summary = compare.summarise("toy", cfg, local, None)
    assert set(summary["methods"]) == {"dsrl", "arli"} and summary["seeds"] == [0]


def test_compare_workers_end_when_their_parent_is_killed(tmp_path):
    """A worker whose parent is SIGKILLed ends by itself. The bound on how long that may take comes
    from this machine's measured speed: the worker's parent-watch checks every second, and on a
    loaded machine it wakes late by about as much as starting the pool was slow, so it gets two
    checks plus twice the measured start-up; every timing is printed if it fails."""
    import os
    import signal
    import subprocess
    import sys
    import textwrap
    import time

    from arli import procs

    period_s = 1.0  # procs.exit_with_parent's default check period, which the initializer uses
    assert procs.exit_with_parent.__defaults__ == (period_s,)
    pid_file, script = tmp_path / "worker.pid", tmp_path / "parent.py"
    script.write_text(textwrap.dedent(f"""
        import concurrent.futures as cf, multiprocessing as mp, os, time
        from arli.experiments.compare import _exit_with_parent

        def work(path):
            open(path + ".tmp", "w").write(str(os.getpid()))
            os.replace(path + ".tmp", path)
            time.sleep(3600)  # far past any bound: it cannot end on its own within the test

        if __name__ == "__main__":
            with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn"), initializer=_exit_with_parent,
                                        initargs=(os.getpid(),)) as pool:
                pool.submit(work, {str(pid_file)!r}).result()
    """))

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        with open(f"/proc/{pid}/stat") as f:  # a zombie has ended
            return f.read().split()[2] != "Z"

    t0 = time.monotonic()
    parent = subprocess.Popen([sys.executable, str(script)])
    try:
        while not pid_file.exists() and parent.poll() is None and time.monotonic() - t0 < 600:
            time.sleep(0.05)
        startup_s = time.monotonic() - t0  # interpreter, imports and the spawned worker's start
        assert pid_file.exists(), f"the worker never started (parent exit code {parent.poll()}, {startup_s:.1f} s)"
        worker = int(pid_file.read_text())
        # the worker lives while its parent does: past two of its watch's checks, it is still there
        time.sleep(1.5 * period_s)
        assert alive(worker) and parent.poll() is None, "the worker ended although its parent is alive"
    finally:
        parent.send_signal(signal.SIGKILL)
        parent.wait()
    t_kill = time.monotonic()
    bound_s = 2 * period_s + 2 * startup_s
    while alive(worker) and time.monotonic() - t_kill < bound_s:
        time.sleep(0.05)
    ended_s = time.monotonic() - t_kill
    still = alive(worker)
    if still:
        os.kill(worker, signal.SIGKILL)
    assert not still, (f"the worker outlived its killed parent by {ended_s:.1f} s > bound {bound_s:.1f} s "
                       f"(= 2 checks of {period_s:.0f} s + 2 x the measured start-up {startup_s:.1f} s)")
    print(f"worker start-up {startup_s:.2f} s; ended {ended_s:.2f} s after its parent's SIGKILL (bound {bound_s:.1f} s)")


def _affinity(_):
    import os
    import time

    time.sleep(0.5)  # gives the other workers time to take a task
    return os.getpid(), sorted(os.sched_getaffinity(0))


def test_local_workers_are_pinned_one_core_each():
    import concurrent.futures as cf
    import multiprocessing as mp
    import os
    import time

    from arli.experiments.compare import _exit_with_parent

    cores = tuple(sorted(os.sched_getaffinity(0)))
    ctx = mp.get_context("spawn")
    n = min(2, len(cores))
    by_worker: dict[int, tuple] = {}
    with cf.ProcessPoolExecutor(n, mp_context=ctx, initializer=_exit_with_parent,
                                initargs=(os.getpid(), ctx.Value("i", 0), cores)) as pool:
        deadline = time.time() + 300  # on a busy CPU one worker may take every task until the other is up
        while len(by_worker) < n and time.time() < deadline:
            by_worker |= {pid: tuple(aff) for pid, aff in pool.map(_affinity, range(n))}
    seen = sorted(by_worker.values())
    assert seen == [(c,) for c in cores[:n]]  # one core each, and different ones


def test_pretrain_presets_set_the_budget_and_fields_override_them():
    cpu = cli._pretrain_args(["kinetix/l/car_launch"])
    assert cpu.config.level == "l/car_launch" and cpu.config.work_dir == "runs/pretrain"
    rtc = cli._pretrain_args(["kinetix/l/car_launch", "--preset", "rtc", "--bc-epochs", "32"]).config
    assert rtc.level == "l/car_launch" and rtc.work_dir == "runs/pretrain_rtc" and rtc.bc_epochs == 32
    assert rtc.ppo.total_timesteps == 65_536_000 and rtc.ppo.num_iterations == 500
    assert rtc.demos.num_envs * rtc.demos.num_steps == 1_048_576 and rtc.bc_batch_size == 512
