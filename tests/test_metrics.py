"""The paper's successes-per-hour estimate, by hand and from a finetuning run's episodes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from arli import checkpoint, loop, presets, train
from arli.envs.toy import ToyEnv
from arli.metrics import successes_per_hour


def test_successes_per_hour_counts_a_failure_at_twice_the_mean_success():
    # successes of 10 s and 30 s (mean 20 s), two failures at 40 s each: 2 successes in 120 s
    assert successes_per_hour([10, 30, 99, 99], [True, True, False, False]) == pytest.approx(60.0)
    assert successes_per_hour([5.0, 7.0], [False, False]) == 0.0
    assert successes_per_hour([36.0], [True]) == pytest.approx(100.0)


def test_finetuning_records_the_last_episodes_and_their_throughput(tmp_path, monkeypatch):
    """The run's window of ended training episodes and its successes per hour, against the episodes
    its step clocks played (host/toy plays what the jitted toy plays, tests/test_host.py), over a
    run long enough that the RECENT_EPISODES ring wraps around: it holds the last ones, slot by slot."""
    from test_host import record_training_cycles, run_state

    cfg = dataclasses.replace(presets.get_preset("debug_toy"), env="host/toy", env_steps=1000, eval_every=1000,
                              eval_episodes=2, control_hz=10.0)
    played = record_training_cycles(monkeypatch)
    out = train.finetune(cfg, tmp_path / "run", progress=False)
    monkeypatch.undo()
    # the episodes as played: per environment, the steps since its episode started, in the order
    # the run absorbs them (cycle by cycle, environment by environment)
    steps_so_far, episodes = {}, []
    assert {c.run for c in played} == {0}  # one seed
    for c in played:
        n = steps_so_far.get(c.env, 0) + len(c.out.executed)
        steps_so_far[c.env] = 0 if c.out.episode_over else n
        if c.out.episode_over:
            episodes.append((n, bool(c.out.success)))
    K = loop.RECENT_EPISODES
    assert len(episodes) > K  # the ring has wrapped
    steps, ok = (np.array(x) for x in zip(*episodes))
    assert (steps == ToyEnv().fall_steps).all()  # every toy episode lasts until the ball lands
    assert 0 < ok.sum() < len(ok)

    ts, _ = run_state(cfg, tmp_path / "run")
    rows = checkpoint.read_jsonl(tmp_path / "run" / "metrics.jsonl")
    assert rows[-1]["train/episodes"] == [int(ts.episodes[0])] == [len(episodes)]
    assert rows[-1]["train/successes"] == [int(ts.successes[0])] == [int(ok.sum())]
    assert rows[-1]["env_steps"] == [sum(len(c.out.executed) for c in played)]
    assert int(ts.recent.size[0]) == K and int(ts.recent.ptr[0]) == len(episodes) % K
    slot = np.arange(len(episodes)) % K  # episode k went to slot k mod K: the last K are in the ring
    np.testing.assert_array_equal(np.asarray(ts.recent.data["steps"][0])[slot[-K:]], steps[-K:])
    np.testing.assert_array_equal(np.asarray(ts.recent.data["success"][0])[slot[-K:]], ok[-K:])
    expected = successes_per_hour(steps[-K:] / cfg.control_hz, ok[-K:])
    assert out["successes_per_hour"] == [pytest.approx(expected)] == rows[-1]["train/successes_per_hour"]
