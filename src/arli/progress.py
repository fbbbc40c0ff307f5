"""Progress of long jobs: a rich bar on a terminal, a plain line per interval elsewhere.

Under `nohup`, in CI or piped into a log, rich draws nothing useful; there `track` prints one line
(`[name] 12/40 (30%) <info> elapsed 1m 05s, eta 2m 31s`) at most every `interval_s` seconds
(`ARLI_PROGRESS_INTERVAL`, default 30) and at the end, flushed, so `tail -f` shows it. Processes
that share a terminal with others (sweep workers) set `ARLI_PROGRESS_PLAIN` to print lines too.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from typing import Iterator


def _clock(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h {s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m {s % 60:02d}s"


class Tracker:
    """What `track` yields: `update(completed=..., advance=..., info=...)`."""

    def __init__(self, name: str, total: int, completed: int, interval_s: float, bar=None, task=None,
                 stream=None, quiet: bool = False):
        self.name, self.total, self.completed, self.quiet = name, total, completed, quiet
        self.interval_s, self.bar, self.task = interval_s, bar, task
        self.stream = stream or sys.stdout
        self.info = ""
        self._t0 = self._last = time.monotonic()
        self._start = completed

    def update(self, completed: int | None = None, advance: int = 0, info: str | None = None) -> None:
        self.completed = (self.completed if completed is None else completed) + advance
        self.info = self.info if info is None else info
        if self.quiet:
            return
        if self.bar is not None:
            self.bar.update(self.task, completed=self.completed, info=self.info)
        elif time.monotonic() - self._last >= self.interval_s or self.completed >= self.total:
            self.line()

    def line(self) -> None:
        """Print the plain progress line now."""
        self._last = now = time.monotonic()
        done, elapsed = self.completed - self._start, now - self._t0
        eta = f", eta {_clock(elapsed / done * (self.total - self.completed))}" if 0 < done and self.completed < self.total else ""
        pct = 100.0 * self.completed / max(self.total, 1)
        info = f" {self.info}" if self.info else ""
        print(f"[{self.name}] {self.completed}/{self.total} ({pct:.0f}%){info} elapsed {_clock(elapsed)}{eta}",
              file=self.stream, flush=True)


@contextlib.contextmanager
def track(name: str, total: int, completed: int = 0, enabled: bool = True, interval_s: float | None = None,
          terminal: bool | None = None) -> Iterator[Tracker]:
    """A progress display for `total` units of work, `completed` already done (a resumed job)."""
    interval = float(os.environ.get("ARLI_PROGRESS_INTERVAL", 30.0)) if interval_s is None else interval_s
    if terminal is None:  # worker processes sharing a terminal print lines, not bars over each other
        terminal = sys.stdout.isatty() and not os.environ.get("ARLI_PROGRESS_PLAIN")
    if not enabled:
        yield Tracker(name, total, completed, float("inf"), quiet=True)
        return
    if not terminal:
        tracker = Tracker(name, total, completed, interval)
        tracker.line()
        yield tracker
        return
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    columns = [TextColumn(f"[bold]{name}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
               TextColumn("{task.fields[info]}"), TimeElapsedColumn(), TimeRemainingColumn()]
    with Progress(*columns, transient=False) as bar:
        task = bar.add_task(name, total=total, completed=completed, info="")
        yield Tracker(name, total, completed, interval, bar=bar, task=task)
