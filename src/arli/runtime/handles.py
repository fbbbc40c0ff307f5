"""How the online actor talks to its learner (docs/design.md section 7): a local process over a pipe, or
a Ray actor. Both handles have the same methods: `start(obs_dim, w_dim, pixels)` (the sizes of s_rl
and w, and for an image env where pi_rl's images sit in s_rl, `learner.pixel_layout`), `wait_ready(timeout_s)`
(the learner's first publication, once it has opened its checkpoint, added the recorded episodes
and compiled), `poll()` (the newest publication or None, never blocking the inference worker),
`put_episode(name, data)`, `stop()` (the learner adds the last episodes, checkpoints and returns
its progress), and `restarts`.

- `LocalLearner`: `multiprocessing` with the spawn context. Publications come back on a one-way
  pipe whose only write end the child holds (a child killed mid-message reads as end of file, never
  as a hang); a sender thread in the child sends the newest one whenever the pipe is free. A
  supervisor thread restarts a learner that dies (SIGKILL included) from its checkpoint; the run
  directory is shared, so episodes need not be sent. Scripts that start one need
  `if __name__ == "__main__":` (spawn imports the main module again).
- `RayLearnerHandle`: `arli.runtime.learner.RayLearner` as a Ray actor (ray is imported only here),
  on any node of the cluster (`num_gpus` for a GPU learner); the actor pushes every episode file
  to it, so its run directory may be on another machine. Ray restarts a dead actor from its
  checkpoint; the handle starts its training loop again.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from pathlib import Path

import jax

from arli import checkpoint, procs
from arli.runtime import learner as L


class PipePublisher:
    """The learner's side of the local pipe: a sender thread sends the newest message whenever the
    pipe is free (a message not sent yet is replaced by a newer one)."""

    def __init__(self, conn):
        self.conn, self._msg = conn, None
        self._cv = threading.Condition()
        threading.Thread(target=self._send, name="arli-publish", daemon=True).start()

    def __call__(self, msg: dict | None) -> None:
        if msg is not None:
            with self._cv:
                self._msg = msg
                self._cv.notify()

    def _send(self) -> None:
        while True:
            with self._cv:
                while self._msg is None:
                    self._cv.wait()
                msg, self._msg = self._msg, None
            try:
                self.conn.send(msg)
            except OSError:  # the actor is gone
                return


def local_learner_main(cfg: L.LearnerConfig, run_dir: str, obs_dim: int, w_dim: int, pixels: dict | None, conn,
                       stop_event, parent_pid: int, jax_cache_dir: str | None) -> None:
    """Entry point of the local learner process: open its checkpoint, add new episodes, compile,
    send hello, train until `stop_event` (then add what was recorded and checkpoint)."""
    procs.exit_with_parent(parent_pid)
    L.yield_cpu(cfg)
    if jax_cache_dir:
        jax.config.update("jax_compilation_cache_dir", jax_cache_dir)
    lr = L.Learner(cfg, run_dir, obs_dim, w_dim, pixels)
    lr.open()
    lr.ingest()
    lr.warm()
    publish = PipePublisher(conn)
    publish(lr.message())
    lr.run(stop_event.is_set, publish)


class LocalLearner:
    """A learner in a local process (spawn context), restarted from its checkpoint when it dies."""

    def __init__(self, cfg: L.LearnerConfig, run_dir: str | Path, max_restarts: int = 3):
        self.cfg, self.run_dir, self.max_restarts = cfg, Path(run_dir), max_restarts
        self.restarts = 0
        self.error: str | None = None
        self._ready = False
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self.proc = self.conn = self.stop_event = None

    def start(self, obs_dim: int, w_dim: int, pixels: dict | None = None) -> None:
        """Spawn the learner and a supervisor thread that restarts it."""
        self._dims = (obs_dim, w_dim, pixels)
        self._spawn()
        self._sup = threading.Thread(target=self._supervise, name="arli-learner-supervisor", daemon=True)
        self._sup.start()

    def _spawn(self) -> None:
        ctx = mp.get_context("spawn")
        reader, writer = ctx.Pipe(duplex=False)
        stop = ctx.Event()
        cache = jax.config.jax_compilation_cache_dir
        proc = ctx.Process(target=local_learner_main, name="arli-learner", daemon=True,
                           args=(self.cfg, str(self.run_dir), *self._dims, writer, stop, os.getpid(), cache))
        proc.start()
        writer.close()  # the child holds the only write end: its death reads as end of file
        with self._lock:
            self.proc, self.conn, self.stop_event = proc, reader, stop

    def _supervise(self) -> None:
        while not self._stopping.wait(0.5):
            proc = self.proc
            if proc.is_alive() or not self._ready:  # a learner that fails to start is reported, not restarted
                continue
            if self.restarts >= self.max_restarts:
                self.error = f"the learner process died {self.restarts + 1} times (last exit code {proc.exitcode})"
                return
            self.restarts += 1
            print(f"[arli online] learner process exited with code {proc.exitcode}; restarting it from its checkpoint "
                  f"({self.restarts}/{self.max_restarts})", flush=True)
            self._spawn()

    @property
    def pid(self) -> int | None:
        """Process id of the current learner."""
        return self.proc.pid if self.proc is not None else None

    def wait_ready(self, timeout_s: float) -> dict:
        """Block until the learner's first message (it has opened, ingested and compiled)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.poll(wait_s=0.5)
            if msg is not None:
                self._ready = True
                return msg
            if not self.proc.is_alive():
                raise RuntimeError(
                    f"the learner process exited with code {self.proc.exitcode} before it was ready (its error is "
                    "printed above); a script that calls run_online needs `if __name__ == '__main__':` around it "
                    "(multiprocessing's spawn start method imports the script again)")
        raise TimeoutError(f"the learner was not ready after {timeout_s:g} s; raise --startup-timeout-s or look at its "
                           "output above")

    def poll(self, wait_s: float = 0.0) -> dict | None:
        """The newest message on the pipe, or None (never blocks past `wait_s`)."""
        conn, latest = self.conn, None
        try:
            while conn.poll(wait_s if latest is None else 0):
                latest = conn.recv()
        except (EOFError, OSError):  # the learner died mid-message; the supervisor restarts it
            pass
        return latest

    def put_episode(self, name: str, data: bytes) -> None:
        """Nothing to send: the learner reads the shared run directory."""

    def stop(self, timeout_s: float = 120.0) -> dict:
        """Ask the learner to finish (add the last episodes, checkpoint) and wait; its progress."""
        self._stopping.set()
        if getattr(self, "_sup", None) is not None:
            self._sup.join(timeout=5.0)
        proc = self.proc
        if proc is None:
            return {}
        self.stop_event.set()
        deadline = time.monotonic() + timeout_s
        while proc.is_alive() and time.monotonic() < deadline:
            self.poll()  # keep the pipe drained so its sender never blocks the exit
            proc.join(0.1)
        if proc.is_alive():
            print("[arli online] the learner did not stop in time; terminating it (its last checkpoint stands)", flush=True)
            proc.terminate()
            proc.join(5.0)
        return checkpoint.read_meta(self.run_dir / "learner" / "checkpoint.msgpack").get("progress", {})


class RayLearnerHandle:
    """The learner as a Ray actor; publications are pulled without blocking, episodes are pushed."""

    def __init__(self, cfg: L.LearnerConfig, run_dir: str | Path, address: str, num_gpus: float = 0.0,
                 max_restarts: int = 3):
        self.cfg, self.run_dir, self.address = cfg, Path(run_dir).resolve(), address
        self.num_gpus, self.max_restarts = num_gpus, max_restarts
        self.restarts, self.error = 0, None
        self._pending = self._have = None
        self._puts: list = []

    def start(self, obs_dim: int, w_dim: int, pixels: dict | None = None) -> None:
        import ray

        self._owns_ray = not ray.is_initialized()
        ray.init(address=None if self.address == "local" else self.address, ignore_reinit_error=True)
        remote = ray.remote(num_cpus=1, num_gpus=self.num_gpus, max_concurrency=4,
                            max_restarts=self.max_restarts)(L.RayLearner)
        self.actor = remote.remote(self.cfg, str(self.run_dir), obs_dim, w_dim, pixels)
        self._run = self.actor.run.remote()

    def wait_ready(self, timeout_s: float) -> dict:
        import ray

        try:
            return ray.get(self.actor.latest.remote(None), timeout=timeout_s)
        except ray.exceptions.GetTimeoutError as err:
            raise TimeoutError(f"the Ray learner was not ready after {timeout_s:g} s; raise --startup-timeout-s") from err

    def poll(self, wait_s: float = 0.0) -> dict | None:
        import ray

        done, _ = ray.wait([self._run], timeout=0)
        if done:  # `run` ended before stop: the actor died (Ray restarts it from its checkpoint) or failed
            try:
                ray.get(self._run)
            except Exception as err:  # noqa: BLE001 - reported and retried
                if self.restarts >= self.max_restarts:
                    self.error = f"the Ray learner failed: {err!r}"
                    return None
            self.restarts += 1
            self._run, self._pending = self.actor.run.remote(), None
        if self._pending is None:
            self._pending = self.actor.latest.remote(self._have)
        ready, _ = ray.wait([self._pending], timeout=wait_s)
        if not ready:
            return None
        ref, self._pending = self._pending, None
        try:
            msg = ray.get(ref)
        except Exception:  # noqa: BLE001 - the actor is restarting
            return None
        if msg is not None:
            self._have = (msg["session"], msg["version"])
        return msg

    def put_episode(self, name: str, data: bytes) -> None:
        """Send an episode file to the learner's run directory (it keeps it unless it has it)."""
        self._puts = [r for r in self._puts if r is not None][-256:]
        self._puts.append(self.actor.put_episode.remote(name, data))

    def stop(self, timeout_s: float = 120.0) -> dict:
        import ray

        try:
            ray.get(self._puts, timeout=timeout_s)
            ray.get(self.actor.stop.remote(), timeout=timeout_s)
            return ray.get(self._run, timeout=timeout_s)
        except Exception as err:  # noqa: BLE001 - the episodes are on disk; the next session's learner adds them
            self.error = f"the Ray learner did not stop cleanly: {err!r}"
            print(f"[arli online] {self.error}", flush=True)
            return {}
        finally:
            if self._owns_ray:  # a local Ray this session started; a cluster it joined stays up
                ray.shutdown()
