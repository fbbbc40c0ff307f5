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
    """`cpu_toy` (d = 4, d_rl = 1, 3 seeds) at 8,000 env steps per seed.

    Compared per seed, in paired differences: a seed's ARLI, DSRL and base policy share that seed's
    evaluation episodes, so the base's evaluation noise cancels out of ARLI - base. Measured over
    seeds 0-5: ARLI - base 0.18 to 0.25 per seed (sd 0.027), ARLI - DSRL 0.12 on average (sd 0.045
    per seed), DSRL - base 0.10 (sd 0.04). Broken, seeds 0-2: a flipped reward sign gives ARLI - base
    -0.05 to -0.13; ARLI with its extra state zeroed gives ARLI - DSRL -0.04 on average. The
    thresholds lie between: 0.1 per seed (4.7 sd below the measured mean), and 0.04 for the mean of
    ARLI - DSRL, about 3.2 standard errors of a 3-seed mean from both the measured and the broken
    value, so a re-drawn random stream neither passes the broken nor fails the working method."""
    base = dataclasses.replace(presets.get_preset("cpu_toy"), env_steps=8000, eval_every=8000, eval_episodes=256)
    out = {m: train.finetune(dataclasses.replace(base, method=m), tmp_path / m, progress=False) for m in ("dsrl", "arli")}
    arli, dsrl = (np.asarray(out[m]["final_success"]) for m in ("arli", "dsrl"))
    start = np.asarray(out["arli"]["base_success"])
    np.testing.assert_array_equal(start, out["dsrl"]["base_success"])  # the pairing: one base evaluation per seed
    assert out["arli"]["env_steps"] >= 8000 and len(arli) == 3
    gain, over_dsrl, dsrl_gain = arli - start, arli - dsrl, dsrl - start  # per seed
    report = f"ARLI {arli}, DSRL {dsrl}, base {start}"
    assert gain.min() > 0.1, (gain, report)  # every seed improves on its own base
    assert over_dsrl.mean() > 0.04, (over_dsrl, report)  # the intermediate information pays
    assert dsrl_gain.mean() > 0.0, (dsrl_gain, report)  # DSRL learns too, less
