"""The compared methods (paper section 4): how each one acts under latency."""

from __future__ import annotations

import dataclasses
from typing import Literal

from arli.config import ConfigError


@dataclasses.dataclass(frozen=True)
class Method:
    """One finetuning method: execution mode, what pi_rl sees, and whether RTC guides denoising."""

    mode: Literal["async", "sync"]
    """Synchronous (hold during inference) or asynchronous execution."""
    rl_state: Literal["naive", "actions", "state", "full"]
    """pi_rl's state: naive s_{t-d}; actions (+a_{t-d:t}); state (+s_{t-d_rl}); full (ARLI)."""
    rtc: bool
    """RTC inpainting guidance towards the committed actions."""
    description: str = ""
    residual: bool = False
    """Residual RL on the executed actions instead of noise steering (docs/design.md section 6)."""


METHODS: dict[str, Method] = {
    "sync": Method("sync", "naive", False, "DSRL with synchronous inference (robot holds during inference)"),
    "dsrl": Method("async", "naive", False, "DSRL, asynchronous, pi_rl on the stale s_{t-d}"),
    "dsrl_rtc": Method("async", "naive", True, "DSRL, asynchronous, with RTC guidance"),
    "arli_actions": Method("async", "actions", False, "ARLI ablation: s_{t-d} + intermediate actions"),
    "arli_actions_rtc": Method("async", "actions", True, "ARLI ablation: s_{t-d} + intermediate actions, with RTC guidance"),
    "arli_state": Method("async", "state", False, "ARLI ablation: s_{t-d} + intermediate state s_{t-d_rl}"),
    "arli_state_rtc": Method("async", "state", True, "ARLI ablation: s_{t-d} + intermediate state, with RTC guidance"),
    "arli": Method("async", "full", False, "ARLI: s_{t-d}, intermediate actions and s_{t-d_rl}"),
    "arli_rtc": Method("async", "full", True, "ARLI with RTC guidance"),
    "residual": Method("async", "naive", False, "Residual RL (ResFiT-style) on s_t and the base action", residual=True),
}


def get_method(name: str) -> Method:
    """Look up a method by name with a helpful error."""
    if name not in METHODS:
        raise ConfigError(f"unknown method {name!r}; choose one of: {', '.join(METHODS)}")
    return METHODS[name]
