"""Hand-worked schedule tables (docs/design.md section 2)."""

import pytest

from arli import schedule as S
from arli.config import ConfigError, Timing


def chunk(j, i):
    return f"A{j}[{i}]"


def test_table_8_4_4_1_async_hold():
    t = Timing(H=8, e=4, d=4, d_rl=1)
    # steps 0-3 hold while A0 is computed from s_0; then each cycle plays A_j[4:8]
    expected = ["hold"] * 4 + [chunk(0, i) for i in range(4, 8)] + [chunk(1, i) for i in range(4, 8)]
    assert S.table(t, 12) == expected
    assert [S.backbone_obs_step(t, j) for j in range(3)] == [0, 4, 8]
    assert [S.rl_obs_step(t, j) for j in range(3)] == [3, 7, 11]
    assert [S.chunk_ready_step(t, j) for j in range(3)] == [4, 8, 12]
    assert [str(a) for a in S.intermediate_actions(t, 1)] == [chunk(0, i) for i in range(4, 8)]
    assert [str(a) for a in S.intermediate_actions(t, 0)] == ["hold"] * 4
    # RTC target for A1: remainder of A0 from position e=4, shifted to index 0
    assert [str(x) for x in S.rtc_target(t, 1)] == [chunk(0, i) for i in range(4, 8)] + ["None"] * 4
    assert [str(x) for x in S.rtc_target(t, 0)] == ["hold"] * 4 + ["None"] * 4


def test_table_50_25_20_10():
    t = Timing(H=50, e=25, d=20, d_rl=10)
    src = S.table(t, 80)
    assert src[:20] == ["hold"] * 20
    assert src[20:25] == [chunk(0, i) for i in range(20, 25)]
    # cycle 1 starts at 25: intermediate actions A0[25:45], then A1[20:25]
    assert src[25:45] == [chunk(0, i) for i in range(25, 45)]
    assert src[45:50] == [chunk(1, i) for i in range(20, 25)]
    assert src[50:70] == [chunk(1, i) for i in range(25, 45)]
    assert src[70:75] == [chunk(2, i) for i in range(20, 25)]
    assert [S.rl_obs_step(t, j) for j in range(3)] == [10, 35, 60]
    target = S.rtc_target(t, 1)
    assert [str(x) for x in target[:25]] == [chunk(0, i) for i in range(25, 50)]
    assert all(x is None for x in target[25:])


def test_table_50_20_10_7():
    t = Timing(H=50, e=20, d=10, d_rl=7)
    src = S.table(t, 60)
    assert src[:10] == ["hold"] * 10
    assert src[10:20] == [chunk(0, i) for i in range(10, 20)]
    assert src[20:30] == [chunk(0, i) for i in range(20, 30)]  # intermediates of cycle 1
    assert src[30:40] == [chunk(1, i) for i in range(10, 20)]
    assert src[40:50] == [chunk(1, i) for i in range(20, 30)]
    assert [S.backbone_obs_step(t, j) for j in range(3)] == [0, 20, 40]
    assert [S.rl_obs_step(t, j) for j in range(3)] == [3, 23, 43]
    assert list(S.intermediate_steps(t, 2)) == list(range(40, 50))
    # each executed position of a chunk plays exactly once, in order
    played = [(s.chunk, s.index) for s in map(lambda k: S.source_at(t, k), range(60, 200)) if s.kind == "chunk"]
    assert played == sorted(played)
    assert len(set(played)) == len(played)


def test_zero_latency_first_chunk():
    """RTC's Kinetix evaluation: a first chunk decided at s_0 plays e steps from position 0; chunk 1
    is inferred from s_{e-d} as in steady state (not a first chunk played for e + d steps)."""
    t = Timing(H=8, e=4, d=2, d_rl=1, first_chunk="zero_latency")
    assert S.table(t, 12) == ([chunk(0, i) for i in range(4)] + [chunk(1, i) for i in range(2, 6)]
                              + [chunk(2, i) for i in range(2, 6)])
    assert [S.backbone_obs_step(t, j) for j in range(3)] == [0, 2, 6]
    assert [S.rl_obs_step(t, j) for j in range(3)] == [0, 3, 7]
    assert [S.chunk_ready_step(t, j) for j in range(3)] == [0, 4, 8]
    assert S.intermediate_actions(t, 0) == []
    assert [str(x) for x in S.intermediate_actions(t, 1)] == [chunk(0, 2), chunk(0, 3)]
    assert all(x is None for x in S.rtc_target(t, 0))
    assert [str(x) for x in S.rtc_target(t, 1)] == [chunk(0, i) for i in range(2, 8)] + ["None", "None"]
    # the first latent transition is e - d_rl steps long, every later one e
    assert [S.decision_step(t, j + 1) - S.decision_step(t, j) for j in range(3)] == [3, 4, 4]


def test_sync_mode_holds_every_cycle():
    t = Timing(H=8, e=4, d=4, d_rl=1, mode="sync")
    assert S.table(t, 16) == (["hold"] * 4 + [chunk(0, i) for i in range(4)]
                              + ["hold"] * 4 + [chunk(1, i) for i in range(4)])
    assert t.cycle_length == 8
    assert [S.backbone_obs_step(t, j) for j in range(2)] == [0, 8]
    assert all(x is None for x in S.rtc_target(t, 1))


def test_decision_steps_are_one_cycle_apart():
    for t in [Timing(8, 4, 4, 1), Timing(50, 25, 20, 10), Timing(50, 20, 10, 7), Timing(8, 4, 2, 0, mode="sync")]:
        steps = [S.decision_step(t, j) for j in range(1, 6)]
        assert all(b - a == t.cycle_length for a, b in zip(steps, steps[1:]))


@pytest.mark.parametrize(
    "kwargs, fragment",
    [
        (dict(H=8, e=4, d=5, d_rl=1), "d <= e"),
        (dict(H=8, e=5, d=4, d_rl=1), "d + e <= H"),
        (dict(H=8, e=4, d=2, d_rl=3), "d_rl <= d"),
        (dict(H=8, e=4, d=2, d_rl=-1), "0 <= d_rl"),
        (dict(H=4, e=5, d=2, d_rl=1, mode="sync"), "e <= H"),
        (dict(H=8, e=4, d=2, d_rl=1, mode="sync", first_chunk="zero_latency"), "zero_latency"),
        (dict(H=8, e=4, d=2, d_rl=1, mode="bogus"), "mode"),
    ],
)
def test_invalid_timing_names_the_inequality(kwargs, fragment):
    with pytest.raises(ConfigError, match=fragment.replace("+", r"\+")):
        Timing(**kwargs)


def test_sync_allows_d_larger_than_e():
    Timing(H=8, e=4, d=6, d_rl=2, mode="sync")
