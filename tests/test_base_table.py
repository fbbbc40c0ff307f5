"""The base-table benchmark's summary survives calls that measure other levels at once into the
same folder (one per core): each write keeps the levels the others wrote, never cells measured
under other conditions."""

from __future__ import annotations

import importlib.util
import json
import threading
from pathlib import Path

_SPEC = importlib.util.spec_from_file_location("kinetix_base", Path(__file__).parents[1] / "benchmarks" / "kinetix_base.py")
kinetix_base = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(kinetix_base)


def _call(episodes: int = 512) -> dict:
    """A call's summary as `main` starts it: its conditions, no levels yet."""
    return {"benchmark": "kinetix_base", "episodes": episodes, "preset": "cpu_kinetix", "rtc": {"beta": 5.0},
            "levels": {}, "missing": []}


def _level(success: float) -> dict:
    return {"by_noise": {"repeated": {"4": {"sync": 0.0, "async": success, "rtc": success}}}}


def _on_disk(outdir: Path) -> dict:
    return json.loads((outdir / "summary.json").read_text())


def test_calls_on_other_levels_keep_each_others_cells(tmp_path):
    walker, car = _call(), _call()  # both started before either wrote
    walker["levels"]["l/mjc_walker"] = _level(0.1)
    kinetix_base.write(walker, tmp_path, ["l/mjc_walker"])
    car["levels"]["l/car_launch"] = _level(0.2)
    car["missing"].append({"level": "l/other", "reason": "no policy"})
    kinetix_base.write(car, tmp_path, ["l/car_launch"])
    walker["levels"]["l/mjc_walker"] = _level(0.3)  # walker's next delay
    kinetix_base.write(walker, tmp_path, ["l/mjc_walker"])
    disk = _on_disk(tmp_path)
    assert sorted(disk["levels"]) == ["l/car_launch", "l/mjc_walker"]
    assert disk["levels"]["l/mjc_walker"]["success"]["4"]["async"] == 0.3
    assert disk["levels"]["l/car_launch"]["success"]["4"]["async"] == 0.2
    assert disk["missing"] == [{"level": "l/other", "reason": "no policy"}]


def test_a_level_measured_again_does_not_take_back_its_old_missing_entry(tmp_path):
    first = _call()
    first["missing"].append({"level": "l/mjc_walker", "reason": "no policy file"})
    kinetix_base.write(first, tmp_path, ["l/mjc_walker"])
    again = _call()  # as `main` starts it: its own level's old entry dropped, a new reason recorded
    again["missing"].append({"level": "l/mjc_walker", "reason": "another reason"})
    kinetix_base.write(again, tmp_path, ["l/mjc_walker"])
    assert _on_disk(tmp_path)["missing"] == [{"level": "l/mjc_walker", "reason": "another reason"}]


def test_cells_of_other_conditions_are_not_taken(tmp_path):
    old = _call(episodes=128)
    old["levels"]["l/mjc_swimmer"] = _level(0.5)
    kinetix_base.write(old, tmp_path, ["l/mjc_swimmer"])
    new = _call(episodes=512)
    new["levels"]["l/mjc_walker"] = _level(0.1)
    kinetix_base.write(new, tmp_path, ["l/mjc_walker"])
    assert list(_on_disk(tmp_path)["levels"]) == ["l/mjc_walker"]


def test_concurrent_writers_lose_no_level(tmp_path):
    levels = [f"l/level_{i}" for i in range(4)]

    def measure(level: str) -> None:
        out = _call()
        for k in range(25):
            out["levels"][level] = _level(k / 24)
            kinetix_base.write(out, tmp_path, [level])

    threads = [threading.Thread(target=measure, args=(lv,)) for lv in levels]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    disk = _on_disk(tmp_path)
    assert sorted(disk["levels"]) == levels
    assert all(r["success"]["4"]["async"] == 1.0 for r in disk["levels"].values())
