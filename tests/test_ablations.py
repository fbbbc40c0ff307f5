"""The ablation benchmark takes a finetuning matrix's cells only where they were measured under its
own conditions (preset, seeds, env noise, env steps), the same test that decides whether a cell of
its own summary counts as measured."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
import threading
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


def test_a_reused_cell_keeps_the_command_that_trained_its_method(tmp_path):
    """A merged matrix lists one command per call; each reused entry names its own method's."""
    run = "python benchmarks/kinetix_finetune.py --tasks l/mjc_swimmer --methods {} --workers 1 --out x"
    cmds = [run.format("arli_rtc"), run.format("dsrl dsrl_rtc"), run.format("residual")]
    cfg = dataclasses.replace(presets.get_preset("cpu_kinetix"), env_steps=100_000)
    path = _summary(tmp_path, "merged")
    s = json.loads((path / "summary.json").read_text())
    s["tasks"]["l/mjc_swimmer"]["commands"] = cmds
    (path / "summary.json").write_text(json.dumps(s))
    got = ablations.reused([str(path)], "cpu_kinetix", cfg)
    assert got[("l/mjc_swimmer", "arli", True, 4, 1)]["command"] == cmds[0]
    assert got[("l/mjc_swimmer", "dsrl", False, 4, 1)]["command"] == cmds[1]
    default = "python benchmarks/kinetix_finetune.py --tasks l/mjc_swimmer"  # no --methods: the default methods
    assert ablations.method_command({"commands": [cmds[2], default]}, "arli") == default
    assert ablations.method_command({"commands": [cmds[2], cmds[0]]}, "arli") is None  # no call trained it
    assert ablations.method_command({"command": cmds[2]}, "arli") == cmds[2]  # a record's only command stands
    own = {"commands": cmds, "methods": {"arli": {"command": cmds[1]}}}
    assert ablations.method_command(own, "arli") == cmds[1]  # a method record's own command comes first


def test_reuse_refuses_what_is_not_a_finetuning_summary(tmp_path):
    cfg = presets.get_preset("cpu_kinetix")
    with pytest.raises(SystemExit, match="no summary.json"):
        ablations.reused([str(tmp_path / "missing")], "cpu_kinetix", cfg)
    bad = _summary(tmp_path, "ablation", benchmark="ablations")
    with pytest.raises(SystemExit, match="not a finetuning summary"):
        ablations.reused([str(bad)], "cpu_kinetix", cfg)


def _entry(variant: str, rtc: bool = False, d: int = 4, final: float = 0.5) -> dict:
    return {"task": "l/mjc_swimmer", "variant": variant, "rtc": rtc, "d": d, "d_rl": d - 1 if d < 4 else 1,
            "final_success_mean": final, "final_success_stderr": 0.0, "env_steps": 100_000, "seeds": [0, 1, 2], "preset": "cpu_kinetix",
            "env_action_noise": 0.1}


def _one(e: dict) -> dict[tuple, dict]:
    return {ablations.entry_key(e): e}


def _written(out: Path) -> dict[tuple, dict]:
    return {ablations.entry_key(e): e for e in json.loads((out / "summary.json").read_text())["entries"]}


def test_calls_running_at_once_keep_each_others_cells(tmp_path):
    none_missing = lambda entries: []
    arli, dsrl = _entry("arli", final=0.3), _entry("dsrl", final=0.1)
    ablations.write(tmp_path, _one(arli), set(_one(arli)), none_missing)
    ablations.write(tmp_path, _one(dsrl), set(_one(dsrl)), none_missing)  # started before arli was written
    assert _written(tmp_path) == _one(arli) | _one(dsrl)
    # a call's stale copy of a cell it did not measure leaves the newer entry on disk alone
    newer = arli | {"final_success_mean": 0.4}
    ablations.write(tmp_path, _one(newer), set(_one(newer)), none_missing)
    ablations.write(tmp_path, _one(arli) | _one(dsrl), set(_one(dsrl)), none_missing)
    assert _written(tmp_path)[ablations.entry_key(arli)]["final_success_mean"] == 0.4
    # and `missing` is computed from the merged entries
    s = ablations.write(tmp_path, {}, set(), lambda entries: sorted(k[1] for k in entries))
    assert s["missing"] == ["arli", "dsrl"]

    def measure(d: int) -> None:
        for k in range(20):
            e = _entry("arli_state", d=d, final=k / 19)
            ablations.write(tmp_path, _one(e), set(_one(e)), none_missing)

    threads = [threading.Thread(target=measure, args=(d,)) for d in (2, 3, 4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    got = _written(tmp_path)
    assert len(got) == 5 and all(got[("l/mjc_swimmer", "arli_state", False, d, d - 1 if d < 4 else 1)]["final_success_mean"] == 1.0
                                 for d in (2, 3, 4))


def _main(monkeypatch, *args: str) -> None:
    monkeypatch.setattr(sys, "argv", ["ablations.py", *args])
    ablations.main()


def test_methods_restricts_what_trains_and_missing_still_names_every_cell(tmp_path, monkeypatch):
    out = tmp_path / "ab"
    with pytest.raises(SystemExit, match="--methods arli_state: not a method of the studies delay"):
        _main(monkeypatch, "--studies", "delay", "--methods", "arli_state", "--out", str(out))
    assert not out.exists()
    ablations.write(out, _one(_entry("dsrl", d=2)), set(), lambda e: [])  # a cell another call wrote
    _main(monkeypatch, "--studies", "delay", "--methods", "dsrl", "--no-train", "--out", str(out))
    s = json.loads((out / "summary.json").read_text())
    assert [(e["variant"], e["d"]) for e in s["entries"]] == [("dsrl", 2)]
    # `missing` names the 41 other distinct cells of all three studies, not only the delay study's
    assert len(s["missing"]) == 41 and "l/mjc_swimmer d=2 d_rl=1 dsrl" not in s["missing"]
    assert {"l/mjc_swimmer d=3 d_rl=2 arli_rtc", "l/car_launch d=4 d_rl=1 arli_state", "l/mjc_swimmer d=4 d_rl=0 arli"} <= set(s["missing"])
    assert (out / "delay.png").exists()


def test_a_trained_cell_is_recorded_at_its_budget_and_counts_as_measured():
    """A cell whose seeds ended a few env steps short of the budget (a cycle in which an episode
    ends counts only the steps before that end) is measured at that budget, so a rerun does not
    train it again."""
    cfg = dataclasses.replace(presets.get_preset("cpu_kinetix"), env_steps=100_000, seeds=(0, 1, 2))
    r = _method([0.2, 0.3, 0.4]) | {"env_steps": 99_764.0}
    e = ablations.trained_entry("l/mjc_swimmer", "dsrl", 2, 1, r, cfg, "cpu_kinetix", command="c")
    assert e["env_steps"] == 100_000 and e["env_steps_done"] == 99_764.0 and e["command"] == "c"
    assert ablations.same_budget(e, "cpu_kinetix", cfg)
    assert not ablations.same_budget(e, "cpu_kinetix", dataclasses.replace(cfg, env_steps=200_000))
