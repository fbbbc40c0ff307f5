"""Metrics shared by the simulated finetuning loop and the wall-clock runtime."""

from __future__ import annotations

import numpy as np


def successes_per_hour(durations_s, successes) -> float:
    """The paper's throughput estimate over a window of ended episodes (its real-world figure uses
    the last 20): successes per hour of robot time, each success taking its own duration and each
    failure twice the mean success duration (the time after which a failure is declared); 0 when
    the window holds no success."""
    d = np.asarray(durations_s, float)
    ok = np.asarray(successes, bool)
    if not ok.any():
        return 0.0
    mean_success = d[ok].mean()
    total = d[ok].sum() + (~ok).sum() * 2.0 * mean_success
    return float(3600.0 * ok.sum() / total)
