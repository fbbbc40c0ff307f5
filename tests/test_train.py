"""Finetuning loop: determinism, one compile, checkpoint/resume without loss."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from arli import checkpoint, loop, presets, train
from arli.config import ConfigError
from arli.envs.toy import ToyEnv

CFG = presets.get_preset("debug_toy")


def _state(cfg, seed):
    env = ToyEnv()
    spec = train.rollout_spec(cfg)
    return env, spec, loop.init_state(cfg, env, spec, seed)


def test_same_seed_same_result_bitwise():
    env, spec, ts = _state(CFG, 0)
    policy, _ = train.load_base_policy(CFG, env)
    step = jax.jit(lambda p, t: loop.train_iteration(env, spec, p, 2, t))
    a, _ = step(policy, ts)
    b, _ = step(policy, loop.init_state(CFG, env, spec, 0))
    c, _ = step(policy, loop.init_state(CFG, env, spec, 1))
    la, lb, lc = (jax.tree_util.tree_leaves(x) for x in (a, b, c))
    assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))
    assert not all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lc) if x.shape == y.shape)


def _counted_programs():
    """The toy's block programs (two runs) on an env that counts how often it is traced ->
    (trace counter, env, spec, policy, (warm, train, evaluate), two runs' train state)."""
    traces = {"n": 0}

    @dataclasses.dataclass(frozen=True)
    class CountingToy(ToyEnv):
        def step(self, s, a, k):
            traces["n"] += 1  # runs only while tracing
            return super().step(s, a, k)

    env = CountingToy()
    spec = train.rollout_spec(CFG)
    policy, _ = train.load_base_policy(CFG, env)
    ts = jax.vmap(lambda s: loop.init_state(CFG, env, spec, s))(np.arange(2))
    return traces, env, spec, policy, loop.jitted_programs(env, spec, 2, 4), ts


def test_training_block_compiles_once():
    traces, _, _, policy, (_, train_j, _), ts = _counted_programs()
    ts, _ = train_j(policy, ts, np.ones(2, np.float32), 3)
    after_first = traces["n"]
    for n in (3, 3, 2, 1):  # a block of another length (the last, shorter one) runs the same program
        ts, metrics = train_j(policy, ts, np.ones(2, np.float32), n)
    assert after_first > 0 and traces["n"] == after_first
    assert all(np.shape(v) == (2,) for v in metrics.values())  # the last iteration's metrics, per run


def test_one_evaluation_program_serves_every_act_mode():
    """The act mode is a traced index: evaluating the base, the warm-up noise, pi_rl's mean and its
    samples traces once and gives what the program specialised to each mode gives."""
    from arli import mdp
    from arli.drivers import simulate as sim

    traces, env, spec, policy, (_, _, eval_j), ts = _counted_programs()
    keys, scale = train._eval_keys(np.arange(2), 3), np.ones(2, np.float32)
    got = {"base": np.asarray(eval_j(policy, ts.agent, keys, scale, "base"))}
    after_first = traces["n"]
    got |= {m: np.asarray(eval_j(policy, ts.agent, keys, scale, m)) for m in mdp.ACT_MODES if m != "base"}
    assert after_first > 0 and traces["n"] == after_first
    for m in ("base", "mean"):
        alone = jax.jit(jax.vmap(lambda a, k, mode=m: sim.evaluate(env, spec, policy, a, mode, k, 4)))(ts.agent, keys)
        np.testing.assert_array_equal(got[m], np.asarray(alone))
    with pytest.raises(ConfigError, match="act_mode must be one of"):
        eval_j(policy, ts.agent, keys, scale, "greedy")


SHORT_CFG = dataclasses.replace(CFG, env_steps=240, eval_every=160)


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """SHORT_CFG finetuned once, without interruption: its run directory, which the tests below
    copy (`_short_run_in`) and then resume, inspect or damage as they would a run of their own."""
    d = tmp_path_factory.mktemp("short") / "run"
    train.finetune(SHORT_CFG, d, progress=False)
    return d


def _short_run_in(tmp_path, short_run):
    import shutil

    return shutil.copytree(short_run, tmp_path / "run")


def test_resume_with_other_config_is_refused(tmp_path, short_run):
    cfg = SHORT_CFG
    _short_run_in(tmp_path, short_run)
    with pytest.raises(ValueError, match="different config"):
        train.finetune(dataclasses.replace(cfg, gamma=0.9), tmp_path / "run", resume=True, progress=False)


def test_a_checkpoint_from_before_a_config_field_was_added_still_loads(tmp_path):
    """A saved config that lacks fields a later version added (at their defaults) matches; one whose
    value differs is still refused."""
    import json

    from flax import serialization

    tree = {"x": np.arange(3.0)}
    checkpoint.save(tmp_path / "c.msgpack", tree, {"iteration": 1}, config=CFG)
    payload = serialization.msgpack_restore((tmp_path / "c.msgpack").read_bytes())
    old = json.loads(payload["config"])
    del old["keep_checkpoints"], old["sac"]["random_shift"], old["sac"]["image_offsets"]  # fields added later
    payload["config"] = json.dumps(old)
    (tmp_path / "c.msgpack").write_bytes(serialization.msgpack_serialize(payload))
    got, meta = checkpoint.load(tmp_path / "c.msgpack", tree, config=CFG)
    assert meta["iteration"] == 1 and np.array_equal(got["x"], tree["x"])
    with pytest.raises(ValueError, match="fields differ: sac"):
        checkpoint.load(tmp_path / "c.msgpack", tree, config=dataclasses.replace(CFG, sac=dataclasses.replace(CFG.sac, random_shift=2)))


def test_checkpoints_hold_only_the_filled_replay_rows(tmp_path, short_run):
    cfg = dataclasses.replace(SHORT_CFG, buffer_capacity=1000)
    assert cfg == SHORT_CFG  # debug_toy's capacity: the shared run is this config's run
    _short_run_in(tmp_path, short_run)
    meta = checkpoint.read_meta(tmp_path / "run" / "checkpoint.msgpack")
    recs = checkpoint.read_jsonl(tmp_path / "run" / "metrics.jsonl")
    assert meta["buffer_rows"] == max(recs[-1]["train/transitions"]) < cfg.buffer_capacity
    env, spec, _ = train.setup(cfg)
    template = jax.vmap(lambda s: loop.init_state(cfg, env, spec, s))(np.asarray(cfg.seeds))
    ts, _ = train.load_run_state(tmp_path / "run", cfg, template)
    assert ts.buffer.data["obs"].shape[1] == cfg.buffer_capacity  # restored to full capacity
    assert not np.asarray(ts.buffer.data["obs"][:, meta["buffer_rows"]:]).any()  # the rest are zeros
    assert np.asarray(ts.buffer.data["discounts"][:, : meta["buffer_rows"]]).all()  # filled rows came back


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
def test_a_damaged_checkpoint_is_refused_with_what_to_do(tmp_path, damage, capsys, short_run):
    cfg = SHORT_CFG
    _short_run_in(tmp_path, short_run)
    ckpt = tmp_path / "run" / "checkpoint.msgpack"
    raw = ckpt.read_bytes()
    ckpt.write_bytes({"truncated": raw[: len(raw) // 2], "garbage": b"\x00not msgpack" * 50, "empty": b""}[damage])
    with pytest.raises(ValueError, match="not a readable arli checkpoint|not an arli checkpoint|incomplete arli checkpoint") as err:
        train.finetune(cfg, tmp_path / "run", resume=True, progress=False)
    assert "restore a copy, or delete it" in str(err.value)
    from arli import cli

    with pytest.raises(SystemExit) as code:  # the CLI says it in one line, without a traceback
        cli.main(["eval", "--run-dir", str(tmp_path / "run")])
    assert code.value.code == 2 and "restore a copy, or delete it" in capsys.readouterr().err


def test_resume_on_a_changed_base_policy_file_is_refused(tmp_path):
    from arli.policies import flow

    policy, meta = train.load_base_policy(CFG, ToyEnv())
    path = tmp_path / "base.msgpack"
    flow.save_policy(path, policy, meta)
    cfg = dataclasses.replace(CFG, env_steps=240, eval_every=160, base_policy=str(path))
    first = train.finetune(cfg, tmp_path / "run", progress=False)
    assert first["base_policy_sha256"] == train.base_policy_digest(cfg)
    flow.save_policy(path, policy, {**meta, "retrained": True})
    with pytest.raises(ConfigError, match="another base policy"):
        train.finetune(dataclasses.replace(cfg, env_steps=400), tmp_path / "run", resume=True, progress=False)


def test_interrupt_then_resume_loses_nothing(tmp_path, monkeypatch, uninterrupted):
    cfg = dataclasses.replace(CFG, env_steps=560, eval_every=160)
    assert cfg == KILL_CFG  # the reference is the `uninterrupted` run of this config
    _, ref, ref_rows = uninterrupted
    calls = {"n": 0}
    real = train.checkpoint.append_jsonl

    def interrupt_after_two(path, rec):
        real(path, rec)
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(train.checkpoint, "append_jsonl", interrupt_after_two)
    with pytest.raises(KeyboardInterrupt):
        train.finetune(cfg, tmp_path / "run", progress=False)
    monkeypatch.setattr(train.checkpoint, "append_jsonl", real)
    resumed = train.finetune(cfg, tmp_path / "run", resume=True, progress=False)
    assert resumed["curve"] == ref["curve"]
    assert resumed["final_success"] == ref["final_success"]
    recs = checkpoint.read_jsonl(tmp_path / "run" / "metrics.jsonl")
    assert [r["iteration"] for r in recs] == [r["iteration"] for r in ref_rows]
    # the run's wall time adds up over both sessions, row by row, and reaches the summary
    walls = [r["time/wall_s"] for r in recs]
    assert walls == sorted(walls) and resumed["wall_s"] == walls[-1] > resumed["session_wall_s"]
    assert resumed["updates"] == ref["updates"] == recs[-1]["iteration"] * cfg.sac.utd * cfg.num_envs


def test_an_interrupt_before_a_blocks_metrics_row_resumes_from_the_last_checkpoint(tmp_path, monkeypatch, uninterrupted):
    """Ctrl-C after a block trained and was evaluated but before its metrics row is written (e.g.
    during the evaluation): no checkpoint ahead of the rows is saved, and the resume reruns that block."""
    cfg = KILL_CFG
    _, ref, ref_rows = uninterrupted
    calls = {"n": 0}
    real = train.checkpoint.append_jsonl

    def interrupt_second(path, rec):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        real(path, rec)

    monkeypatch.setattr(train.checkpoint, "append_jsonl", interrupt_second)
    with pytest.raises(KeyboardInterrupt):
        train.finetune(cfg, tmp_path / "run", progress=False)
    monkeypatch.setattr(train.checkpoint, "append_jsonl", real)
    rows = checkpoint.read_jsonl(tmp_path / "run" / "metrics.jsonl")
    assert checkpoint.read_meta(tmp_path / "run" / "checkpoint.msgpack")["iteration"] == rows[-1]["iteration"]
    resumed = train.finetune(cfg, tmp_path / "run", resume=True, progress=False)
    assert resumed["curve"] == ref["curve"] and resumed["final_success"] == ref["final_success"]
    assert [r["iteration"] for r in checkpoint.read_jsonl(tmp_path / "run" / "metrics.jsonl")] == \
        [r["iteration"] for r in ref_rows]


class _Killed(BaseException):
    """What a SIGKILL leaves: the process stops where it is and no handler runs (`finetune_batch`
    catches KeyboardInterrupt only, to save first)."""


KILL_CFG = dataclasses.replace(CFG, env_steps=560, eval_every=160)  # rows at iterations 0, 20, 40, 54


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """KILL_CFG run without interruption: (its directory, summary, metrics rows)."""
    d = tmp_path_factory.mktemp("uninterrupted") / "run"
    summary = train.finetune(KILL_CFG, d, progress=False)
    return d, summary, checkpoint.read_jsonl(d / "metrics.jsonl")


def _killed_in_second_save(tmp_path, monkeypatch):
    """Run KILL_CFG and kill it in its checkpoint save of iteration 40 (the third: the first is the
    iteration-0 checkpoint beside the base evaluation's row), before anything is written: the
    metrics row of iteration 40 is on disk, the checkpoint still at 20."""
    real, calls = train._Run.save, {"n": 0}

    def save(self, ts, iteration, digest):
        calls["n"] += 1
        if calls["n"] == 3:
            raise _Killed
        real(self, ts, iteration, digest)

    monkeypatch.setattr(train._Run, "save", save)
    with pytest.raises(_Killed):
        train.finetune(KILL_CFG, tmp_path / "run", progress=False)
    monkeypatch.undo()
    assert checkpoint.read_meta(tmp_path / "run" / "checkpoint.msgpack")["iteration"] == 20
    return tmp_path / "run"


def _assert_resumed_exactly(run, resumed, uninterrupted):
    ref_dir, ref, ref_rows = uninterrupted
    text = (run / "metrics.jsonl").read_text()
    assert text.endswith("\n")
    rows = checkpoint.read_jsonl(run / "metrics.jsonl")
    assert len(rows) == len(text.splitlines()), "a line of metrics.jsonl does not parse"  # no torn line remains, nor one glued to it
    no_wall = lambda rs: [{k: v for k, v in r.items() if k != "time/wall_s"} for r in rs]
    assert [r["iteration"] for r in rows] == [0, 20, 40, 54] == [r["iteration"] for r in ref_rows]
    assert no_wall(rows) == no_wall(ref_rows)  # the same metrics, row by row, SAC's included
    for k in ("curve", "train_curve", "final_success", "train_success", "successes_per_hour", "updates", "diagnostics"):
        assert resumed[k] == ref[k], k
    env, spec, _ = train.setup(KILL_CFG)
    template = jax.vmap(lambda s: loop.init_state(KILL_CFG, env, spec, s))(np.asarray(KILL_CFG.seeds))
    got, want = (train.load_run_state(d, KILL_CFG, template)[0] for d in (run, ref_dir))
    for x, y in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_kill_between_a_metrics_row_and_its_checkpoint_resumes_exactly(tmp_path, monkeypatch, uninterrupted):
    """A SIGKILL after a block's metrics row was appended and before its checkpoint was saved: the
    resumed run drops the row past the checkpoint, replays that block, and ends with the metrics
    and state of the run that was never interrupted."""
    run = _killed_in_second_save(tmp_path, monkeypatch)
    assert [r["iteration"] for r in checkpoint.read_jsonl(run / "metrics.jsonl")] == [0, 20, 40]  # a row ahead
    resumed = train.finetune(KILL_CFG, run, resume=True, progress=False)
    _assert_resumed_exactly(run, resumed, uninterrupted)


def test_a_torn_last_metrics_line_is_dropped_on_resume(tmp_path, monkeypatch, uninterrupted):
    """A SIGKILL in the middle of appending a row (a partial last line, past the checkpoint): the
    reader skips it and keeps every whole row, and the resumed run rewrites the file without it and
    ends as the uninterrupted run."""
    run = _killed_in_second_save(tmp_path, monkeypatch)
    path = run / "metrics.jsonl"
    raw = path.read_bytes()
    last = raw.rstrip(b"\n").rfind(b"\n") + 1
    path.write_bytes(raw[: last + (len(raw) - last) // 2])  # half of row 40, no newline
    assert [r["iteration"] for r in checkpoint.read_jsonl(path)] == [0, 20]
    resumed = train.finetune(KILL_CFG, run, resume=True, progress=False)
    _assert_resumed_exactly(run, resumed, uninterrupted)


def test_a_row_appended_after_a_torn_line_is_kept(tmp_path):
    path = tmp_path / "metrics.jsonl"
    checkpoint.write_jsonl(path, [{"iteration": 0}, {"iteration": 1}])
    with open(path, "a") as f:
        f.write('{"iteration": 2, "env_st')  # killed in the middle of an append
    assert [r["iteration"] for r in checkpoint.read_jsonl(path)] == [0, 1]
    checkpoint.append_jsonl(path, {"iteration": 3})
    assert [r["iteration"] for r in checkpoint.read_jsonl(path)] == [0, 1, 3]


def test_existing_run_dir_needs_resume(tmp_path):
    train.finetune(CFG, tmp_path / "r", progress=False)
    with pytest.raises(ConfigError, match="--resume"):
        train.finetune(CFG, tmp_path / "r", progress=False)


def test_mismatched_base_policy_is_refused(tmp_path):
    from arli.policies import flow
    from flax import nnx

    bad = flow.FlowPolicy(flow.FlowPolicyConfig(obs_dim=5, action_dim=1, H=8, hidden=8, depth=1), rngs=nnx.Rngs(0))
    flow.save_policy(tmp_path / "bad.msgpack", bad)
    cfg = dataclasses.replace(CFG, base_policy=str(tmp_path / "bad.msgpack"))
    with pytest.raises(ConfigError, match="obs_dim=5"):
        train.finetune(cfg, tmp_path / "r", progress=False)
    cfg = dataclasses.replace(CFG, base_policy=str(tmp_path / "missing.msgpack"))
    with pytest.raises(FileNotFoundError, match="missing.msgpack"):
        train.finetune(cfg, tmp_path / "r2", progress=False)


def test_unknown_preset_and_method():
    with pytest.raises(ConfigError, match="available"):
        presets.get_preset("nope")
    with pytest.raises(ConfigError, match="choose one of"):
        train.rollout_spec(dataclasses.replace(CFG, method="nope"))


def test_varying_observation_features_come_from_the_base_policy_file(tmp_path):
    from arli.policies import flow
    from arli.pretrain.demos import varying_features

    obs = np.array([[7.0, 0.0, -4.8, 1.0], [7.0, 1.0, -4.8, 1.0], [7.0, 2.0, -4.8, 1.5]], np.float32)
    assert varying_features(obs) == [1, 3]
    env = ToyEnv()
    policy, meta = train.load_base_policy(CFG, env)
    cfg = dataclasses.replace(CFG, rl_obs="varying")
    with pytest.raises(ConfigError, match="obs_varying_features"):
        train.rollout_spec(cfg, meta)
    path = tmp_path / "toy_pruned.msgpack"
    flow.save_policy(path, policy, {**meta, "obs_varying_features": [0, 2]})
    cfg = dataclasses.replace(cfg, base_policy=str(path))
    _, spec, _ = train.setup(cfg)
    assert spec.rl_features == (0, 2)
    ts = loop.init_state(cfg, env, spec, 0)
    assert ts.buffer.data["obs"].shape[-1] == spec.rl_state_dim(env.obs_dim, env.action_dim) < train.rollout_spec(CFG).rl_state_dim(env.obs_dim, env.action_dim)


def test_methods_of_equal_shapes_are_grouped():
    methods = ["dsrl", "dsrl_rtc", "arli", "arli_rtc", "residual", "sync"]
    assert train.batch_groups(CFG, methods) == [["dsrl", "dsrl_rtc"], ["arli", "arli_rtc"], ["residual"], ["sync"]]
    with pytest.raises(ConfigError, match="different shapes"):
        train.setup_batch([dataclasses.replace(CFG, method=m) for m in ("dsrl", "arli")])
    with pytest.raises(ConfigError, match="differ only in `method`"):
        train.setup_batch([dataclasses.replace(CFG, method="dsrl"), dataclasses.replace(CFG, method="dsrl_rtc", gamma=0.9)])


DSRL_TWO_SEEDS = dataclasses.replace(CFG, env_steps=400, eval_every=160, seeds=(0, 1), method="dsrl")


@pytest.fixture(scope="module")
def dsrl_two_seeds(tmp_path_factory):
    """DSRL_TWO_SEEDS finetuned alone, once for the module: (its run directory, summary)."""
    d = tmp_path_factory.mktemp("dsrl_two_seeds") / "dsrl"
    return d, train.finetune(DSRL_TWO_SEEDS, d, progress=False)


def test_a_batch_of_methods_reproduces_each_method_run_alone(tmp_path, dsrl_two_seeds):
    cfg = DSRL_TWO_SEEDS
    cfgs = [dataclasses.replace(cfg, method=m) for m in ("dsrl", "dsrl_rtc")]
    batch = train.finetune_batch(cfgs, [tmp_path / "batch" / c.method for c in cfgs], progress=False)
    for c, b in zip(cfgs, batch):
        if c == DSRL_TWO_SEEDS:  # dsrl alone: the module's run
            alone_dir, alone = dsrl_two_seeds
        else:
            alone_dir = tmp_path / "alone" / c.method
            alone = train.finetune(c, alone_dir, progress=False)
        assert b["method"] == c.method and b["batched_with"] == [x.method for x in cfgs if x is not c]
        assert b["curve"] == alone["curve"] and b["train_curve"] == alone["train_curve"]
        env, spec, _ = train.setup(c)
        template = jax.vmap(lambda s: loop.init_state(c, env, spec, s))(np.asarray(c.seeds))
        got, _ = train.load_run_state(tmp_path / "batch" / c.method, c, template)
        want, _ = train.load_run_state(alone_dir, c, template)
        for x, y in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)
    # the batch resumes as one program, each method from its own run directory
    longer = [dataclasses.replace(c, env_steps=560) for c in cfgs]
    resumed = train.finetune_batch(longer, [tmp_path / "batch" / c.method for c in cfgs], resume=True, progress=False)
    assert [r["curve"][: len(b["curve"])] for r, b in zip(resumed, batch)] == [b["curve"] for b in batch]
    assert all(len(r["curve"]) > len(b["curve"]) for r, b in zip(resumed, batch))


def test_windowed_training_success_adds_up_to_the_cumulative_rate(uninterrupted):
    cfg = dataclasses.replace(CFG, env_steps=560, eval_every=160)
    assert cfg == KILL_CFG  # the `uninterrupted` run is this config's run
    recs = uninterrupted[2]
    episodes, successes = 0, 0.0
    for r in recs:
        new = r["train/episodes"][0] - episodes
        if new:
            successes += r["train/episode_success"][0] * new
        else:
            assert r["train/episode_success"][0] is None
        episodes = r["train/episodes"][0]
        assert successes == pytest.approx(r["train/successes"][0])
        assert r["train/cumulative_episode_success"][0] == pytest.approx(successes / max(episodes, 1))


def test_sampled_noise_evaluation_is_added_beside_the_mean_one(tmp_path, dsrl_two_seeds):
    cfg = DSRL_TWO_SEEDS
    plain = dsrl_two_seeds[1]  # the module's run of this config, without eval_sampled
    both = train.finetune(dataclasses.replace(cfg, eval_sampled=True), tmp_path / "both", progress=False)
    assert "curve_sampled" not in plain
    assert both["curve"] == plain["curve"] and both["train_curve"] == plain["train_curve"]  # nothing else changes
    assert len(both["curve_sampled"]) == len(both["curve"])
    assert both["curve_sampled"][0] == both["curve"][0]  # the first point is the base policy
    # the last evaluations are those of the checkpointed pi_rl: re-run from the checkpoint with the
    # run's own keys, they give the logged numbers exactly
    recs = checkpoint.read_jsonl(tmp_path / "both" / "metrics.jsonl")
    again = train.evaluate_run(tmp_path / "both", cfg.eval_episodes, reproduce=True)
    assert again["eval/success"] == recs[-1]["eval/success"] == both["final_success"]
    assert again["eval/success_sampled"] == recs[-1]["eval/success_sampled"] == both["final_success_sampled"]



def test_a_fractional_utd_spreads_the_gradient_steps_over_cycles():
    """(a run's own count: `test_residual.py::test_residual_method_trains`)"""
    assert [loop.updates_per_cycle(u, n) for u, n in ((2, 8), (0.08, 25), (0.25, 8), (0.01, 25))] == [16, 2, 2, 1]
    with pytest.raises(ValueError, match="utd"):
        dataclasses.replace(CFG.sac, utd=0)
