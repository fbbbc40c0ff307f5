"""Typed frozen configs shared across arli (timing of docs/design.md section 2)."""

from __future__ import annotations

import dataclasses
import types
import typing
import warnings
from typing import Any, Literal


class ConfigError(ValueError):
    """A configuration that cannot run; the message says what to change."""


def from_dict(cls: type, values: dict[str, Any]) -> Any:
    """Rebuild a saved (`dataclasses.asdict`) config of dataclass `cls`: nested configs (also
    optional ones) rebuilt by their annotated type, lists back to tuples; unknown fields are dropped
    with a warning, missing ones take their defaults."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    extra = sorted(set(values) - names)
    if extra:
        warnings.warn(f"saved {cls.__name__} has fields this version does not know ({', '.join(extra)}); ignoring them")
    kwargs = {}
    for k, v in values.items():
        if k not in names:
            continue
        t = hints[k]
        options = typing.get_args(t) if typing.get_origin(t) in (typing.Union, types.UnionType) else (t,)
        sub = next((o for o in options if dataclasses.is_dataclass(o)), None)
        if isinstance(v, dict) and sub is not None:
            v = from_dict(sub, v)
        elif isinstance(v, list) and any(typing.get_origin(o) is tuple or o is tuple for o in options):
            v = tuple(v)
        kwargs[k] = v
    return cls(**kwargs)


@dataclasses.dataclass(frozen=True)
class Timing:
    """Chunking and inference-latency timing (docs/design.md section 2; paper section 3)."""

    H: int = 8
    """Chunk length: actions predicted per chunk."""
    e: int = 4
    """Execute horizon: actions of each chunk that are executed."""
    d: int = 4
    """Inference delay in control steps (backbone + RL policy + action expert)."""
    d_rl: int = 1
    """Steps between calling pi_rl and the chunk being ready (RL inference + action expert)."""
    mode: Literal["async", "sync"] = "async"
    """`async`: the next chunk is computed while the current one plays; `sync`: the robot holds."""
    first_chunk: Literal["hold", "zero_latency"] = "hold"
    """Episode start: `hold` computes the first chunk from s_0 while holding for d steps;
    `zero_latency` plays a first chunk computed instantly from index 0 (RTC Kinetix evaluation)."""

    def __post_init__(self):
        H, e, d, d_rl = self.H, self.e, self.d, self.d_rl
        if min(H, e) < 1:
            raise ConfigError(f"need H >= 1 and e >= 1, got H={H}, e={e}")
        if not 0 <= d_rl:
            raise ConfigError(f"need 0 <= d_rl, got d_rl={d_rl}")
        if not d_rl <= d:
            raise ConfigError(f"need d_rl <= d (pi_rl runs inside the inference window), got d_rl={d_rl}, d={d}")
        if self.mode == "async":
            if not d <= e:
                raise ConfigError(
                    f"asynchronous execution needs d <= e (a chunk must be ready before the previous one "
                    f"runs out of executed actions), got d={d}, e={e}; lower d or raise e"
                )
            if not d + e <= H:
                raise ConfigError(
                    f"asynchronous execution needs d + e <= H (chunk positions d..d+e-1 are executed), "
                    f"got d + e = {d + e} > H = {H}; lower d or e, or raise H"
                )
        elif self.mode == "sync":
            if not e <= H:
                raise ConfigError(f"synchronous execution needs e <= H, got e={e}, H={H}")
            if self.first_chunk != "hold":
                raise ConfigError("first_chunk='zero_latency' applies to mode='async' only; use first_chunk='hold'")
        else:
            raise ConfigError(f"mode must be 'async' or 'sync', got {self.mode!r}")
        if self.first_chunk not in ("hold", "zero_latency"):
            raise ConfigError(f"first_chunk must be 'hold' or 'zero_latency', got {self.first_chunk!r}")

    @classmethod
    def placeholder(cls, H: int, e: int, mode: Literal["async", "sync"] = "async") -> Timing:
        """A valid timing of chunks `H` / `e` whose delays are not known yet (the wall clock measures
        d and d_rl, or takes them from the run): the largest d that fits (d <= e, d + e <= H), d_rl 0."""
        if mode == "async" and e >= H:
            raise ConfigError(f"e={e} leaves no room for a delay in a chunk of H={H} (async needs d + e <= H with "
                              f"d >= 1); lower --e below {H} or use a base policy with longer chunks (the paper's "
                              "real-world H is 50)")
        return cls(H=H, e=e, d=0 if mode == "sync" else min(e, H - e), d_rl=0, mode=mode)

    @property
    def cycle_length(self) -> int:
        """Environment steps between consecutive decision points (one latent-MDP step)."""
        return self.e if self.mode == "async" else self.d + self.e

    @property
    def rl_offset(self) -> int:
        """Steps after the backbone's observation at which pi_rl observes: d - d_rl."""
        return self.d - self.d_rl
