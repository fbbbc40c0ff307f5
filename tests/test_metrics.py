"""The paper's successes-per-hour estimate, by hand and from a finetuning run's episodes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from arli import presets, train
from arli.envs.toy import ToyEnv
from arli.metrics import successes_per_hour


def test_successes_per_hour_counts_a_failure_at_twice_the_mean_success():
    # successes of 10 s and 30 s (mean 20 s), two failures at 40 s each: 2 successes in 120 s
    assert successes_per_hour([10, 30, 99, 99], [True, True, False, False]) == pytest.approx(60.0)
    assert successes_per_hour([5.0, 7.0], [False, False]) == 0.0
    assert successes_per_hour([36.0], [True]) == pytest.approx(100.0)


def test_finetuning_records_the_last_episodes_and_their_throughput(tmp_path):
    cfg = dataclasses.replace(presets.get_preset("debug_toy"), env_steps=400, eval_every=160, control_hz=10.0)
    out = train.finetune(cfg, tmp_path / "run", progress=False)
    env, spec, _ = train.setup(cfg)
    template = __import__("jax").vmap(lambda s: train.init_state(cfg, env, spec, s))(np.asarray(cfg.seeds))
    ts, _ = train.load_run_state(tmp_path / "run", cfg, template)
    n = int(ts.recent.size[0])
    assert 0 < n <= train.RECENT_EPISODES
    steps, ok = np.asarray(ts.recent.data["steps"][0, :n]), np.asarray(ts.recent.data["success"][0, :n])
    assert (steps == ToyEnv().fall_steps).all()  # every toy episode lasts until the ball lands
    assert out["successes_per_hour"] == [pytest.approx(successes_per_hour(steps / 10.0, ok))]
