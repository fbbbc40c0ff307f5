"""Child processes that must not outlive the process that started them."""

from __future__ import annotations

import os
import threading
import time


def exit_with_parent(parent: int, period_s: float = 1.0) -> None:
    """End this process (exit code 1) once the process `parent` that started it is gone, killed
    and not just interrupted, checked every `period_s` on a daemon thread: no orphaned learner or
    finetuning worker keeps running (runs resume from their last checkpoint)."""

    def watch():
        while True:
            time.sleep(period_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="arli-parent-watch", daemon=True).start()


DEVICE_FLAG = "--xla_force_host_platform_device_count"


def host_devices(n: int | None = None) -> int:
    """Make JAX's CPU backend start with `n` XLA host devices (None: one per CPU core this process
    may use, or the count already in XLA_FLAGS) and return the count it runs with. Call it before
    anything computes with JAX: a backend that already started keeps its count, which is then
    returned when `n` is None and a ValueError (saying what to do) when `n` differs."""
    import re

    import jax

    flags = os.environ.get("XLA_FLAGS", "")
    given = re.search(rf"{DEVICE_FLAG}=(\d+)", flags)
    try:
        from jax._src import xla_bridge

        started = xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):  # another JAX: assume started, then the count is only read
        started = True
    if not started:
        want = n or (int(given.group(1)) if given else len(os.sched_getaffinity(0)))
        flags = re.sub(rf"{DEVICE_FLAG}=\d+", "", flags).strip()
        os.environ["XLA_FLAGS"] = f"{flags} {DEVICE_FLAG}={want}".strip()
    have = jax.device_count()
    if n is not None and have != n:
        raise ValueError(f"JAX already runs on {have} device(s) in this process, {n} were asked for; set "
                         f"XLA_FLAGS={DEVICE_FLAG}={n} before JAX starts (or run the command in a new process)")
    return have
