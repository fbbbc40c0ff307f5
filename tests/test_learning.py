"""Tier 2: finetuning improves on its base policy, and ARLI's state beats naive DSRL's (toy task).

A sign error in the reward, a broken RL state or a critic that scores the wrong thing would leave
these numbers at the base policy's level. Same seeds, same CPU result: the run is deterministic.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from arli import presets, train


@pytest.mark.slow
def test_arli_ends_above_its_base_and_above_naive_dsrl_on_the_toy_task(tmp_path):
    """`cpu_toy` (d = 4, d_rl = 1, 3 seeds) at 8,000 env steps per seed: measured here, ARLI ends near
    0.50 from a base near 0.26, DSRL on the stale state near 0.38."""
    base = dataclasses.replace(presets.get_preset("cpu_toy"), env_steps=8000, eval_every=8000, eval_episodes=256)
    out = {m: train.finetune(dataclasses.replace(base, method=m), tmp_path / m, progress=False) for m in ("dsrl", "arli")}
    arli, dsrl = (np.asarray(out[m]["final_success"]) for m in ("arli", "dsrl"))
    start = np.asarray(out["arli"]["base_success"])
    assert out["arli"]["env_steps"] >= 8000 and len(arli) == 3
    assert arli.min() > start.max() + 0.1, (arli, start)  # every seed improves on the base
    assert arli.mean() > dsrl.mean() + 0.05, (arli, dsrl)  # the intermediate information pays
    assert dsrl.mean() > start.mean(), (dsrl, start)  # DSRL learns too, less
