"""The timing of asynchronous chunked execution as pure functions (DESIGN.md section 2).

Absolute episode time. Chunk `A_j`'s inference starts at step `S_j` (the backbone sees `s_{S_j}`),
`pi_rl` sees `s_{S_j + d - d_rl}`, and position `i` of `A_j` belongs to step `chunk_step(j, i)`:

    async: S_j = j e,        position i <-> step S_j + i;  steps S_j+d .. S_j+d+e-1 play A_j[d : d+e]
    sync:  S_j = j (d + e),  position i <-> step S_j + d + i; the robot holds for d steps first

The steps `S_j .. S_j+d-1` are the intermediate actions of cycle `j`: committed before `A_j` exists
(the tail `A_{j-1}[e : e+d]` in steady-state async, the hold action at episode start and in sync).
The simulator (`arli.rollout`) and the runtime use these functions (and `Timing.rl_offset`,
`Timing.cycle_length`) rather than re-deriving the timing.

Episode start: with `first_chunk="hold"` the first chunk is computed from `s_0` while the robot
holds for `d` steps; with `"zero_latency"` the first chunk is computed instantly from `s_0` and
played from position 0 (then `pi_rl` also sees `s_0`).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from arli.config import Timing


@dataclasses.dataclass(frozen=True)
class Source:
    """What is executed at one step: the hold action, or position `index` of chunk `chunk`."""

    kind: Literal["hold", "chunk"]
    chunk: int | None = None
    index: int | None = None

    def __str__(self) -> str:
        return "hold" if self.kind == "hold" else f"A{self.chunk}[{self.index}]"


HOLD = Source("hold")


def inference_start(timing: Timing, j: int) -> int:
    """S_j: the step whose observation the backbone encodes for chunk j."""
    return j * timing.cycle_length


def chunk_step(timing: Timing, j: int, i: int) -> int:
    """The absolute step that position i of chunk j belongs to."""
    offset = 0 if timing.mode == "async" else timing.d
    return inference_start(timing, j) + offset + i


def backbone_obs_step(timing: Timing, j: int) -> int:
    """Which step's observation the backbone (encode) receives for chunk j: s_{S_j}."""
    return inference_start(timing, j)


def rl_obs_step(timing: Timing, j: int) -> int:
    """Which step's observation pi_rl receives for chunk j: s_{S_j + d - d_rl}."""
    if j == 0 and timing.first_chunk == "zero_latency":
        return 0
    return inference_start(timing, j) + timing.rl_offset


def chunk_ready_step(timing: Timing, j: int) -> int:
    """T_j: the first step at which chunk j is executed."""
    if j == 0 and timing.first_chunk == "zero_latency":
        return 0
    return inference_start(timing, j) + timing.d


def source_at(timing: Timing, t: int) -> Source:
    """What plays at absolute step t of an episode."""
    if t < 0:
        raise ValueError(f"step must be >= 0, got {t}")
    L, d = timing.cycle_length, timing.d
    j, k = divmod(t, L)
    if timing.mode == "sync":
        return HOLD if k < d else Source("chunk", j, k - d)
    if k >= d:
        return Source("chunk", j, k)
    if j == 0:
        return Source("chunk", 0, k) if timing.first_chunk == "zero_latency" else HOLD
    return Source("chunk", j - 1, timing.e + k)


def intermediate_steps(timing: Timing, j: int) -> range:
    """The steps whose actions are committed when chunk j's inference starts: [S_j, S_j + d)."""
    s = inference_start(timing, j)
    return range(s, s + timing.d)


def intermediate_actions(timing: Timing, j: int) -> list[Source]:
    """a_{S_j : S_j+d}: the committed actions that play while chunk j is computed."""
    if j == 0 and timing.first_chunk == "zero_latency":
        return []  # nothing is committed before a zero-latency first chunk
    return [source_at(timing, t) for t in intermediate_steps(timing, j)]


def rtc_target(timing: Timing, j: int) -> list[Source | None]:
    """The RTC inpainting target of chunk j, position by position (None: zero weight).

    Position i's target is what was committed for step `chunk_step(j, i)` when inference started:
    the hold action at an episode start, else the not-yet-executed remainder of chunk j-1.
    """
    if timing.mode == "sync" or (j == 0 and timing.first_chunk == "zero_latency"):
        return [None] * timing.H
    out: list[Source | None] = []
    for i in range(timing.H):
        t = chunk_step(timing, j, i)
        if j == 0:
            out.append(HOLD if i < timing.d else None)
            continue
        prev = t - chunk_step(timing, j - 1, 0)
        out.append(Source("chunk", j - 1, prev) if prev < timing.H else None)
    return out


def decision_step(timing: Timing, j: int) -> int:
    """The step at which decision j (pi_rl -> w_j) is taken; latent-MDP transition j spans
    `[decision_step(j), decision_step(j+1))`, i.e. `cycle_length` environment steps."""
    return rl_obs_step(timing, j)


def table(timing: Timing, num_steps: int) -> list[str]:
    """Human-readable executed-source table for steps 0..num_steps-1 (docs and tests)."""
    return [str(source_at(timing, t)) for t in range(num_steps)]
