"""The finetuning loop on the host engine (`arli.rollout.host`) plays what the jitted loop plays."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from arli import checkpoint, presets, train
from arli.envs import registry
from arli.envs.base import HostEnv


def small(env: str, **kw) -> presets.FinetuneConfig:
    return dataclasses.replace(presets.get_preset("debug_toy"), env=env, env_steps=320, eval_every=64,
                               eval_episodes=4, seeds=(0, 1), **kw)


@pytest.mark.parametrize("method", ["arli_rtc", "residual"])
def test_host_loop_reproduces_the_jitted_loop(tmp_path, method):
    """`host/toy` (the toy task stepped from Python through the engine's step clocks) against `toy`
    (run_cycle under jit), same config and seeds: the same env steps, episodes, successes and
    evaluations at every row, and the same SAC losses up to float rounding; residual RL's per-step
    edits and transitions included."""
    assert isinstance(registry.make_env("host/toy"), HostEnv)
    runs = {}
    for env in ("toy", "host/toy"):
        cfg = small(env, method=method)
        train.finetune(cfg, tmp_path / env.replace("/", "_"), progress=False)
        runs[env] = checkpoint.read_jsonl(tmp_path / env.replace("/", "_") / "metrics.jsonl")
    jit, host = runs["toy"], runs["host/toy"]
    assert len(jit) == len(host) >= 3
    for a, b in zip(jit, host):
        for k in ("env_steps", "train/transitions", "train/episodes", "train/successes", "eval/success", "eval/success_sampled"):
            assert a.get(k) == b.get(k), (k, a["iteration"], a.get(k), b.get(k))
        for k in ("critic/loss", "actor/loss", "actor/temperature"):
            if k in a:
                np.testing.assert_allclose(a[k], b[k], rtol=1e-3, atol=1e-5, err_msg=k)


def test_host_run_resumes_with_new_episodes(tmp_path):
    """A host run's checkpoint holds no episodes: a resumed run goes on from its step count and
    buffer and starts new episodes; its budget is reached, and its last evaluation replays exactly."""
    cfg = small("host/toy", method="arli")
    train.finetune(dataclasses.replace(cfg, env_steps=192), tmp_path, progress=False)
    summary = train.finetune(cfg, tmp_path, resume=True, progress=False)
    rows = checkpoint.read_jsonl(tmp_path / "metrics.jsonl")
    assert summary["env_steps"] >= 320 and rows[-1]["env_steps_mean"] >= 320
    assert [r["iteration"] for r in rows] == sorted({r["iteration"] for r in rows})
    again = train.evaluate_run(tmp_path, 0, reproduce=True)  # the last evaluation, replayed from the checkpoint
    assert again["eval/success"] == rows[-1]["eval/success"]


def test_base_success_by_delay_on_the_host_equals_the_jitted_table():
    """The base table of a host env is played by the engine with the simulator's keys: on host/toy
    it equals the jitted table of toy, cell by cell."""
    from arli.experiments.compare import base_success_by_delay

    cfg = presets.get_preset("debug_toy")
    jit = base_success_by_delay(cfg, [0, 2], 6)
    host = base_success_by_delay(dataclasses.replace(cfg, env="host/toy"), [0, 2], 6)
    wins = lambda table: {d: {k: round(v * 6) for k, v in row.items()} for d, row in table.items()}  # noqa: E731
    assert wins(host) == wins(jit) and any(v > 0 for row in wins(jit).values() for v in row.values()), (host, jit)
