"""`arli pretrain` end to end on a real level at a tiny budget: stages, resume, and the work-dir guard."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from arli import train
from arli.config import ConfigError
from arli.envs import registry
from arli.policies import flow
from arli.presets import FinetuneConfig
from arli.pretrain import demos, ppo
from arli.pretrain.kinetix import PretrainConfig, model_card, pretrain, pretrain_auto


def _tiny(tmp_path) -> PretrainConfig:
    return PretrainConfig(
        level="l/mjc_swimmer", work_dir=str(tmp_path),
        ppo=ppo.PPOConfig(num_envs=4, num_steps=8, num_minibatches=2, update_epochs=1, total_timesteps=32, hidden=8),
        # an untrained expert solves nothing, so keep every episode
        demos=demos.DemoConfig(num_envs=4, num_steps=24, H=8, successful_only=False),
        expert_eval_episodes=2, bc_epochs=1, bc_hidden=16, bc_depth=1,
    )


def test_pipeline_end_to_end_resumes_and_guards_its_work_dir(tmp_path):
    cfg = _tiny(tmp_path)
    policy_path = pretrain(cfg)
    out = policy_path.parent
    assert out == tmp_path / "l_mjc_swimmer_k4"
    stages = [out / n for n in ("expert.msgpack", "demos.npz", "policy.msgpack")]
    assert all(p.exists() for p in stages) and (out / "pretrain_config.json").exists()
    assert not (out / "expert.ckpt.msgpack").exists()  # the PPO checkpoint is dropped once the expert is saved

    _, _, expert_meta = ppo.load_expert(out / "expert.msgpack")
    assert expert_meta["env"]["obs_delay"] == 4 and expert_meta["eval/episodes"] == 2
    assert expert_meta["devices"] == jax.device_count()  # recorded: a PPO run differs across device counts
    data, _ = demos.load_demos(out / "demos.npz")
    policy, meta = flow.load_policy(policy_path)
    assert meta["demo_samples"] == data["obs"].shape[0] > 0 and meta["bc_epochs"] == 1
    # the base policy drives the level it was made for
    env = registry.make_env("kinetix/l/mjc_swimmer")
    loaded, _ = train.load_base_policy(FinetuneConfig(env="kinetix/l/mjc_swimmer", base_policy=str(policy_path)), env)
    assert loaded.config.obs_dim == env.obs_dim and loaded.config.H == 8
    card = model_card(policy_path, {"0": {"async": 0.5, "rtc": 0.25, "sync": 0.125}}, 4, cfg)
    assert "| 0 | 0.500 | 0.250 | 0.125 |" in card and f"{meta['demo_samples']} chunks" in card
    assert f"on {jax.device_count()} XLA host device(s)" in card

    # a finished pipeline skips every stage; a deleted stage is redone alone, with the same result
    mtimes = [p.stat().st_mtime_ns for p in stages]
    assert pretrain(cfg) == policy_path and [p.stat().st_mtime_ns for p in stages] == mtimes
    params = jax.tree_util.tree_leaves(policy)
    policy_path.unlink()
    pretrain(cfg)
    assert [p.stat().st_mtime_ns for p in stages[:2]] == mtimes[:2]
    for a, b in zip(params, jax.tree_util.tree_leaves(flow.load_policy(policy_path)[0])):
        np.testing.assert_array_equal(a, b)

    # other settings for a finished stage are refused, not silently skipped
    with pytest.raises(ConfigError, match="bc_epochs"):
        pretrain(dataclasses.replace(cfg, bc_epochs=2))
    with pytest.raises(ConfigError, match="expert_start_prob"):
        pretrain(dataclasses.replace(cfg, expert_start_prob=0.25))
    with pytest.raises(ConfigError, match="env_action_noise"):
        pretrain(dataclasses.replace(cfg, env_action_noise=0.0))
    # once the stage that depends on the change is deleted, the pipeline redoes it
    policy_path.unlink()
    pretrain(dataclasses.replace(cfg, bc_epochs=2))
    assert flow.load_policy(policy_path)[1]["bc_epochs"] == 2


def test_an_expert_that_solves_nothing_stops_the_pipeline_with_the_next_recipe(tmp_path, capsys):
    """No traceback and no demonstration stage after a useless expert: one line naming what to change."""
    from arli import cli
    from arli.pretrain.kinetix import StageFailed

    cfg = dataclasses.replace(_tiny(tmp_path), demos=demos.DemoConfig(num_envs=4, num_steps=24, H=8))
    with pytest.raises(StageFailed, match=r"stage 1/3: the expert .* solved 0 of 2 episodes.*--expert-dense-scale 1.0"):
        pretrain(cfg)
    out = tmp_path / "l_mjc_swimmer_k4"
    assert (out / "expert.msgpack").exists() and not (out / "demos.npz").exists()
    # --recipe auto: the plain expert (kept) fails, then the walker's recipe, then start states
    # (their shooting solutions given here, which the recipe reads instead of searching)
    start = tmp_path / "l_mjc_swimmer_k4_dense1_start8"
    start.mkdir()
    np.savez(start / "shooting.npz", actions=np.zeros((1, 256, 6), np.float32), lengths=np.array([12]))
    capsys.readouterr()
    with pytest.raises(StageFailed, match="start states did not help"):
        pretrain_auto(cfg)
    said = capsys.readouterr().out
    assert "recipe 1/3 failed" in said and "--expert-dense-scale 1.0 --expert-start-solutions 8" in said, said
    for name in ("l_mjc_swimmer_k4", "l_mjc_swimmer_k4_dense1", "l_mjc_swimmer_k4_dense1_start8"):
        assert (tmp_path / name / "expert.msgpack").exists() and not (tmp_path / name / "demos.npz").exists(), name
    with pytest.raises(SystemExit) as code:
        cli.main(["pretrain", "kinetix/l/mjc_swimmer", "--work-dir", str(tmp_path), "--ppo.num-envs", "4",
                  "--ppo.num-steps", "8", "--ppo.num-minibatches", "2", "--ppo.update-epochs", "1",
                  "--ppo.total-timesteps", "32", "--ppo.hidden", "8", "--expert-eval-episodes", "2",
                  "--demos.num-envs", "4", "--demos.num-steps", "24"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code.value.code == 2 and len(err) == 1 and err[0].startswith("arli pretrain: error: stage 1/3")


def test_pretrain_runs_ppo_on_one_host_device_per_core_and_records_the_count(tmp_path):
    """`arli pretrain` in a new process splits PPO over one XLA host device per core it may use (or
    the count XLA_FLAGS gives); a process whose JAX already runs keeps its count, and asking for
    another is a clear error."""
    import os
    import subprocess
    import sys

    from arli import procs

    code = "from arli import procs; import jax; print(procs.host_devices(), jax.device_count())"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env).stdout.split()
    assert out == [str(len(os.sched_getaffinity(0)))] * 2
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env=env | {"XLA_FLAGS": f"{procs.DEVICE_FLAG}=3"}).stdout.split()
    assert out == ["3", "3"]
    have = jax.device_count()  # this process's JAX has started
    assert procs.host_devices() == have == procs.host_devices(have)
    with pytest.raises(ValueError, match="XLA_FLAGS"):
        procs.host_devices(have + 1)
