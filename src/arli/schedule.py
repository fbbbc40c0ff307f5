"""The timing of asynchronous chunked execution as pure functions (docs/design.md section 2).

Absolute episode time. Chunk `A_j`'s inference starts at step `S_j` (the backbone sees `s_{S_j}`),
`pi_rl` sees `s_{S_j + d - d_rl}`, and position `i` of `A_j` belongs to step `chunk_step(j, i)`:

    async: S_j = j e,        position i <-> step S_j + i;  steps S_j+d .. S_j+d+e-1 play A_j[d : d+e]
    sync:  S_j = j (d + e),  position i <-> step S_j + d + i; the robot holds for d steps first

The steps `S_j .. S_j+d-1` are the intermediate actions of cycle `j`: committed before `A_j` exists
(the tail `A_{j-1}[e : e+d]` in steady-state async, the hold action at episode start and in sync).
The simulator (`arli.rollout`, through `cycle_plan` at trace time) and the runtime's host engine
ask these functions every timing question rather than re-deriving the timing.

Episode start: with `first_chunk="hold"` the first chunk is computed from `s_0` while the robot
holds for `d` steps. With `"zero_latency"` (RTC's Kinetix evaluation) a first chunk is computed
instantly from `s_0` (`pi_rl` also sees `s_0`) and plays positions 0..e-1 at steps 0..e-1; chunk 1
is inferred from `s_{e-d}` as in steady state and plays from step e, so for j >= 1
`S_j = j e - d` and the schedule is the hold rule's shifted d steps earlier.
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


def _zero_latency(timing: Timing) -> bool:
    return timing.mode == "async" and timing.first_chunk == "zero_latency"


def inference_start(timing: Timing, j: int) -> int:
    """S_j: the step whose observation the backbone encodes for chunk j."""
    if _zero_latency(timing) and j > 0:
        return j * timing.e - timing.d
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
    if j == 0 and _zero_latency(timing):
        return 0
    return inference_start(timing, j) + timing.rl_offset


def chunk_ready_step(timing: Timing, j: int) -> int:
    """T_j: the first step at which chunk j is executed."""
    if j == 0 and _zero_latency(timing):
        return 0
    return inference_start(timing, j) + timing.d


def source_at(timing: Timing, t: int) -> Source:
    """What plays at absolute step t of an episode."""
    if t < 0:
        raise ValueError(f"step must be >= 0, got {t}")
    if timing.mode == "sync":
        j, k = divmod(t, timing.cycle_length)
        return HOLD if k < timing.d else Source("chunk", j, k - timing.d)
    if t < chunk_ready_step(timing, 0):
        return HOLD
    j = 0  # the chunk that is playing: the last one ready at t (T_j <= t < T_{j+1})
    while chunk_ready_step(timing, j + 1) <= t:
        j += 1
    return Source("chunk", j, t - chunk_step(timing, j, 0))


def intermediate_steps(timing: Timing, j: int) -> range:
    """The steps whose actions are committed when chunk j's inference starts: [S_j, S_j + d)."""
    if j == 0 and _zero_latency(timing):
        return range(0)  # nothing is committed before a zero-latency first chunk
    s = inference_start(timing, j)
    return range(s, s + timing.d)


def intermediate_actions(timing: Timing, j: int) -> list[Source]:
    """a_{S_j : S_j+d}: the committed actions that play while chunk j is computed."""
    return [source_at(timing, t) for t in intermediate_steps(timing, j)]


def rtc_target(timing: Timing, j: int) -> list[Source | None]:
    """The RTC inpainting target of chunk j, position by position (None: zero weight).

    Position i's target is what was committed for step `chunk_step(j, i)` when inference started:
    the hold action at an episode start, else the not-yet-executed remainder of chunk j-1.
    """
    if timing.mode == "sync" or (j == 0 and _zero_latency(timing)):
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
    `[decision_step(j), decision_step(j+1))`: `cycle_length` environment steps, except a
    zero-latency first chunk's `e - d_rl`."""
    return rl_obs_step(timing, j)


@dataclasses.dataclass(frozen=True)
class CyclePlan:
    """Where every action of one decision cycle comes from, relative to the cycle (static).

    A cycle starts at decision j and runs `len(kind)` steps (`active` marks the `steps` that belong
    to it; the rest pad a shorter first cycle to the common length). Step k plays `chunk[index[k]]`
    (kind 0: the chunk just decided), `committed[index[k]]` (kind 1: what was committed for steps
    `S_j, S_j + 1, ...`) or `next_committed[index[k]]` (kind 2: past `S_{j+1}`, what is committed for
    the next cycle). `next_target[i]` says what is committed for step `S_{j+1} + i` once chunk j is
    decided: its position (>= 0), the hold action (-1) or nothing (-2). `prologue` are the
    committed indices played before decision 0 of an episode; `next_backbone` is `S_{j+1}` minus
    the decision step (where the next backbone observation lies in the cycle's observations).
    """

    kind: tuple[int, ...]
    index: tuple[int, ...]
    active: tuple[bool, ...]
    steps: int
    next_target: tuple[int, ...]
    next_backbone: int
    prologue: tuple[int, ...]


def cycle_plan(timing: Timing, first: bool) -> CyclePlan:
    """The plan of an episode's first cycle (`first`) or of any later one, from the functions above."""
    j = 0 if first else 1
    start, stop = decision_step(timing, j), decision_step(timing, j + 1)
    s_j, s_next = inference_start(timing, j), inference_start(timing, j + 1)
    L = timing.cycle_length
    kind, index = [], []
    for t in range(start, start + L):
        src = source_at(timing, t)
        if src.kind == "chunk" and src.chunk == j:
            kind.append(0), index.append(src.index)
        elif t < s_next:
            kind.append(1), index.append(t - s_j)
        else:
            kind.append(2), index.append(t - s_next)
    target = []
    for src in rtc_target(timing, j + 1):
        target.append(-2 if src is None else -1 if src.kind == "hold" else src.index)
    if timing.mode == "sync":  # nothing carries over a synchronous hold: the next cycle holds first
        target = [-1 if i < timing.d else -2 for i in range(timing.H)]
    prologue = tuple(t - s_j for t in range(decision_step(timing, 0))) if first else ()
    return CyclePlan(tuple(kind), tuple(index), tuple(start + k < stop for k in range(L)), stop - start,
                     tuple(target), s_next - start, prologue)


def episode_cycles(timing: Timing, max_steps: int) -> int:
    """The most decision cycles an episode of at most `max_steps` steps spans: one per cycle length
    it covers, plus one for its prologue (before the first decision) and one for a partial last cycle."""
    return -(-max_steps // timing.cycle_length) + 2


def table(timing: Timing, num_steps: int) -> list[str]:
    """Human-readable executed-source table for steps 0..num_steps-1 (docs and tests)."""
    return [str(source_at(timing, t)) for t in range(num_steps)]
