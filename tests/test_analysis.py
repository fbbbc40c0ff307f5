"""`arli analyze`: the KL, effective-dimension and top-share definitions, and a run kept with
--keep-checkpoints replayed end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arli import analysis, cli


def test_symmetric_kl_is_both_directions_of_the_gaussian_kl():
    rng = np.random.default_rng(0)
    m1, m2 = rng.normal(size=5), rng.normal(size=5)
    v1, v2 = rng.uniform(0.2, 2.0, 5), rng.uniform(0.2, 2.0, 5)
    kl = lambda ma, va, mb, vb: 0.5 * (np.log(vb / va) + (va + (ma - mb) ** 2) / vb - 1.0)  # noqa: E731
    np.testing.assert_allclose(analysis.symmetric_kl(m1, v1, m2, v2), kl(m1, v1, m2, v2) + kl(m2, v2, m1, v1))
    np.testing.assert_allclose(analysis.symmetric_kl(m1, v1, m1, v1), 0.0, atol=1e-12)


def test_effective_dimensions_and_top_share():
    assert analysis.effective_dimensions(np.ones(32)) == pytest.approx(32.0)
    assert analysis.effective_dimensions(np.eye(8)[2]) == pytest.approx(1.0)
    assert analysis.effective_dimensions([1.0, 1.0, 0.0, 0.0]) == pytest.approx(2.0)
    assert analysis.top_share(np.ones(10), 3) == pytest.approx(0.3)
    assert analysis.top_share([5.0, 1.0, 1.0, 1.0, 2.0], 3) == pytest.approx(0.8)


def test_analyze_replays_every_kept_checkpoint(tmp_path, capsys):
    run = str(tmp_path / "kept")
    cli.main(["finetune", "--preset", "debug_toy", "--run-dir", run, "--env-steps", "480", "--eval-every", "96",
              "--keep-checkpoints"])
    kept = analysis.kept_checkpoints(run)
    assert len(kept) >= 3
    cli.main(["analyze", "--run-dir", run, "--per-kind", "1", "--max-episodes", "16"])
    r = json.loads((tmp_path / "kept" / "analysis" / "analysis.json").read_text())
    assert r["checkpoint_iterations"] == sorted(r["checkpoint_iterations"]) and len(r["checkpoint_env_steps"]) == len(kept)
    assert r["episodes"] and {e["success"] for e in r["episodes"]} <= {True, False}
    for e in r["episodes"]:
        n, W = e["steps"], r["latent_dimensions"]
        assert np.asarray(e["mean_heatmap"]).shape == (len(kept), n) == np.asarray(e["var_heatmap"]).shape
        assert np.asarray(e["mean_std_across_checkpoints"]).shape == (n, W)
        assert len(e["kl_per_dimension"]) == W and 1.0 <= e["effective_dimensions"] <= W + 1e-6
        assert np.all(np.asarray(e["var_heatmap"]) > 0)
    assert len(list((tmp_path / "kept" / "analysis").glob("*.png"))) == len(r["episodes"])
    for p in kept[1:]:
        p.unlink()
    with pytest.raises(SystemExit):  # one checkpoint left: says what to pass
        cli.main(["analyze", "--run-dir", run])
    assert "--keep-checkpoints" in capsys.readouterr().err
