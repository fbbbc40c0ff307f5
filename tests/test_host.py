"""The finetuning loop on the host engine (`arli.loop.HostPrograms`) plays what the jitted loop plays."""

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


@dataclasses.dataclass(frozen=True)
class TrainingCycle:
    """One training cycle a step clock played: its run and environment, the decision it took
    (`StepClock.j` before it), the observations of its episode by step (`StepClock.obs`) and its
    `CycleOut`."""

    run: int
    env: int
    decision: int
    obs: dict
    out: object


def record_training_cycles(monkeypatch) -> list[TrainingCycle]:
    """Every training cycle the host programs play from now on, in order (evaluation cycles left
    out), taken from the step clocks themselves; also used by test_metrics.py and test_aloha.py."""
    from arli import loop
    from arli.drivers import host

    played, where = [], {}
    real_collect, real_cycle = loop.HostPrograms.collect, host.StepClock.cycle

    def collect(self, ts, act_mode):
        where["programs"] = self  # its clocks exist once its first collect has started them
        try:
            return real_collect(self, ts, act_mode)
        finally:
            where.pop("programs")

    def cycle(self, key):
        j, obs = self.j, self.obs  # an episode's dict: the clock starts a new one when it ends
        out = real_cycle(self, key)
        progs = where.get("programs")
        if progs is not None:
            r, i = next((r, i) for r, row in enumerate(progs.clocks) for i, c in enumerate(row) if c is self)
            played.append(TrainingCycle(r, i, j, obs, out))
        return out

    monkeypatch.setattr(loop.HostPrograms, "collect", collect)
    monkeypatch.setattr(host.StepClock, "cycle", cycle)
    return played


def run_state(cfg, run_dir):
    """A run directory's checkpointed `TrainState` (all seeds)."""
    import jax

    from arli import loop

    env, spec, _ = train.setup(cfg)
    template = jax.vmap(lambda s: loop.init_state(cfg, env, spec, s))(np.asarray(cfg.seeds))
    return train.load_run_state(run_dir, cfg, template)


def test_host_run_resumes_with_new_episodes(tmp_path, monkeypatch):
    """A host run's checkpoint holds no episodes: a resumed run goes on from its step count and
    buffer and starts new episodes; its budget is reached, and its last evaluation replays exactly.
    Counted from the cycles the resumed session's step clocks played: its env steps, transitions
    and buffer are the checkpoint's plus exactly those, the checkpoint's buffer rows untouched."""
    cfg = small("host/toy", method="arli")
    train.finetune(dataclasses.replace(cfg, env_steps=192), tmp_path, progress=False)
    rows_before = checkpoint.read_jsonl(tmp_path / "metrics.jsonl")
    before, meta_before = run_state(cfg, tmp_path)
    played = record_training_cycles(monkeypatch)
    summary = train.finetune(cfg, tmp_path, resume=True, progress=False)
    monkeypatch.undo()
    rows = checkpoint.read_jsonl(tmp_path / "metrics.jsonl")
    assert summary["env_steps"] >= 320 and rows[-1]["env_steps_mean"] >= 320
    assert [r["iteration"] for r in rows] == sorted({r["iteration"] for r in rows})
    assert rows[: len(rows_before)] == rows_before  # the rows up to the checkpoint are kept as they were
    after, meta = run_state(cfg, tmp_path)
    new_iterations = meta["iteration"] - meta_before["iteration"]
    assert new_iterations > 0 and len(played) == new_iterations * len(cfg.seeds) * cfg.num_envs
    for r in range(len(cfg.seeds)):
        mine = [(c.env, c.out) for c in played if c.run == r]
        first = {}
        for i, out in mine:
            first.setdefault(i, out.executed[0].t)
        assert first == {i: 0 for i in range(cfg.num_envs)}  # new episodes: each environment starts at step 0
        steps = sum(len(out.executed) for _, out in mine)
        new = [out.transition for _, out in mine if out.transition is not None]
        ended = [out.success for _, out in mine if out.episode_over]
        assert int(after.env_steps[r]) == int(before.env_steps[r]) + steps == rows[-1]["env_steps"][r]
        assert int(after.transitions[r]) == int(before.transitions[r]) + len(new) == rows[-1]["train/transitions"][r]
        assert int(after.episodes[r]) == int(before.episodes[r]) + len(ended)
        assert int(after.successes[r]) == int(before.successes[r]) + sum(ended)
        n0, n1 = int(before.buffer.size[r]), int(after.buffer.size[r])
        assert n0 > 0 and n1 == n0 + len(new) < cfg.buffer_capacity  # no wrap-around: rows are positions
        for name in before.buffer.data:
            got = np.asarray(after.buffer.data[name][r])
            np.testing.assert_array_equal(got[:n0], np.asarray(before.buffer.data[name][r, :n0]), err_msg=name)
            np.testing.assert_array_equal(got[n0:n1], np.stack([np.asarray(t[name]) for t in new]), err_msg=name)
            assert not got[n1:].any(), name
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
