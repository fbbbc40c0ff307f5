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
