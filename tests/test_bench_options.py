"""The benchmarks' own option handling: config overrides and finding a task in a summary."""

import importlib.util
from pathlib import Path

import pytest

from arli import presets


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_set_overrides_fields_nested_and_typed():
    finetune = _load("kinetix_finetune")
    cfg = finetune.override(presets.get_preset("cpu_kinetix"),
                            ["reward=sum", "env_dense_reward=true", "noise.warmup_clip=0.5", "sac.actor_lr=3e-4",
                             "seeds=[4, 5]"])
    assert (cfg.reward, cfg.env_dense_reward, cfg.noise.warmup_clip, cfg.sac.actor_lr, cfg.seeds) == (
        "sum", True, 0.5, 3e-4, (4, 5))
    assert cfg.sac.num_critics == presets.get_preset("cpu_kinetix").sac.num_critics  # the rest is kept
    with pytest.raises(SystemExit, match="no field 'warmup_clipp'"):
        finetune.override(cfg, ["noise.warmup_clipp=0.5"])
    with pytest.raises(SystemExit, match="FIELD=VALUE"):
        finetune.override(cfg, ["reward"])


def test_base_control_finds_a_level_filed_without_its_env_prefix():
    control = _load("base_control")
    summary = {"tasks": {"l/mjc_swimmer": {}, "aloha/transfer_cube": {}}}
    assert control.summary_task(summary, "kinetix/l/mjc_swimmer") == "l/mjc_swimmer"
    assert control.summary_task(summary, "aloha/transfer_cube") == "aloha/transfer_cube"
    assert control.summary_task(summary, "kinetix/l/mjc_walker") is None and control.summary_task(None, "x") is None
