"""The ablation benchmark takes a finetuning matrix's cells only where they were measured under its
own conditions (preset, seeds, env noise, env steps), the same test that decides whether a cell of
its own summary counts as measured."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import pytest

from arli import presets

_SPEC = importlib.util.spec_from_file_location("ablations", Path(__file__).parents[1] / "benchmarks" / "ablations.py")
ablations = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(ablations)


def _method(final, base=0.1):
    return {"final_success_per_seed": final, "base_success_per_seed": [base] * len(final),
            "successes_per_hour_per_seed": [10.0] * len(final)}


def _summary(tmp_path: Path, name: str, **over) -> Path:
    s = {"benchmark": "kinetix", "preset": "cpu_kinetix", "seeds": [0, 1, 2], "env_action_noise": 0.1, "d": 4, "d_rl": 1,
         "machine": "m", "tasks": {"l/mjc_swimmer": {"env_steps": 100_000, "commands": ["python benchmarks/kinetix_finetune.py"],
                                                    "methods": {"arli_rtc": _method([0.9, 1.0, 0.95]),
                                                                "dsrl": _method([0.1, 0.2, 0.0]),
                                                                "residual": _method([0.0, 0.0, 0.0])}}}}
    s |= over
    path = tmp_path / name
    path.mkdir()
    (path / "summary.json").write_text(json.dumps(s))
    return path


def test_reuse_takes_matching_cells_only(tmp_path):
    cfg = dataclasses.replace(presets.get_preset("cpu_kinetix"), env_steps=100_000)
    good = _summary(tmp_path, "good")
    other_seeds = _summary(tmp_path, "seeds", seeds=[0, 1])
    other_noise = _summary(tmp_path, "noise", env_action_noise=0.0)
    got = ablations.reused([str(good), str(other_seeds), str(other_noise)], "cpu_kinetix", cfg)
    assert set(got) == {("l/mjc_swimmer", "arli", True, 4, 1), ("l/mjc_swimmer", "dsrl", False, 4, 1)}  # residual is no variant
    e = got[("l/mjc_swimmer", "arli", True, 4, 1)]
    assert e["final_success_mean"] == pytest.approx(0.95)
    assert e["final_success_stderr"] == pytest.approx(0.05 / 3**0.5, rel=1e-6)
    assert e["source"].endswith("good/summary.json") and e["successes_per_hour_mean"] == 10.0
    assert ablations.same_budget(e, "cpu_kinetix", cfg)
    assert not ablations.same_budget(e, "cpu_kinetix", dataclasses.replace(cfg, env_steps=200_000))
    assert ablations.reused([str(good)], "cpu_kinetix", dataclasses.replace(cfg, env_steps=50_000)) == {}


def test_reuse_refuses_what_is_not_a_finetuning_summary(tmp_path):
    cfg = presets.get_preset("cpu_kinetix")
    with pytest.raises(SystemExit, match="no summary.json"):
        ablations.reused([str(tmp_path / "missing")], "cpu_kinetix", cfg)
    bad = _summary(tmp_path, "ablation", benchmark="ablations")
    with pytest.raises(SystemExit, match="not a finetuning summary"):
        ablations.reused([str(bad)], "cpu_kinetix", cfg)
