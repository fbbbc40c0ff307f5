"""`arli analyze`: the KL, effective-dimension and top-share definitions, and a run kept with
--keep-checkpoints replayed end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest

from arli import analysis, checkpoint, cli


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


def test_analyze_replays_every_kept_checkpoint(tmp_path, capsys, monkeypatch):
    """Each episode's numbers equal a direct computation: every kept checkpoint loaded on its own,
    pi_rl's pre-tanh Gaussian evaluated at the episode's RL states, and the summaries taken by hand;
    the kept checkpoints are the run's actor after each evaluation, the last one its final actor."""
    import jax
    import jax.numpy as jnp

    from arli import loop, train

    run = str(tmp_path / "kept")
    cli.main(["finetune", "--preset", "debug_toy", "--run-dir", run, "--env-steps", "480", "--eval-every", "96",
              "--keep-checkpoints"])
    kept = checkpoint.kept_checkpoints(run)
    assert len(kept) >= 3
    held_out = []
    real = analysis.held_out_episodes
    monkeypatch.setattr(analysis, "held_out_episodes", lambda *a, **k: held_out.extend(real(*a, **k)) or list(held_out))
    cli.main(["analyze", "--run-dir", run, "--per-kind", "1", "--max-episodes", "16"])
    monkeypatch.undo()
    r = json.loads((tmp_path / "kept" / "analysis" / "analysis.json").read_text())
    rows = checkpoint.read_jsonl(tmp_path / "kept" / "metrics.jsonl")
    # a checkpoint after every evaluation, in order, with its iteration and env steps
    assert r["checkpoint_iterations"] == [row["iteration"] for row in rows[1:]]
    assert r["checkpoint_env_steps"] == [row["env_steps"][0] for row in rows[1:]]
    assert r["episodes"] and {e["success"] for e in r["episodes"]} <= {True, False}

    # every kept checkpoint on its own, seed 0
    cfg = train.run_config(run)
    env, spec, _ = train.setup(cfg)
    conf = loop.sac_config(cfg)
    template = jax.vmap(lambda s: loop.init_state(cfg, env, spec, s))(np.asarray(cfg.seeds))
    actors = [jax.tree_util.tree_map(lambda x: x[0], checkpoint.load(p, template.agent.actor)[0]) for p in kept]
    final, _ = train.load_run_state(run, cfg, template)
    for a, b in zip(jax.tree_util.tree_leaves(actors[-1]), jax.tree_util.tree_leaves(final.agent.actor)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b[0]))  # the last kept actor is the run's final one

    def gaussian(actor, states):
        mean, log_std = actor(jnp.asarray(states))
        log_std = jnp.clip(log_std, conf.log_std_min, conf.log_std_max)
        return np.asarray(mean, np.float64), np.exp(2.0 * np.asarray(log_std, np.float64))

    def kl(ma, va, mb, vb):
        return 0.5 * (np.log(vb / va) + (va + (ma - mb) ** 2) / vb - 1.0)

    assert [(e["episode"], e["success"]) for e in r["episodes"]] == [(h["episode"], h["success"]) for h in held_out]
    W = r["latent_dimensions"]
    for e, h in zip(r["episodes"], held_out):
        states = h["states"]
        n = e["steps"]
        assert states.shape == (n, spec.rl_state_dim(env.obs_dim, env.action_dim))
        stats = [gaussian(a, states) for a in actors]
        mean, var = np.stack([m for m, _ in stats]), np.stack([v for _, v in stats])  # [C, n, W]
        assert mean.shape == (len(kept), n, W)
        close = lambda got, want, what: np.testing.assert_allclose(np.asarray(got), want, rtol=2e-5, atol=1e-6, err_msg=what)
        close(e["mean_heatmap"], mean.mean(-1), "mean_heatmap")
        close(e["var_heatmap"], var.mean(-1), "var_heatmap")
        close(e["mean_std_across_checkpoints"], mean.std(0), "mean_std_across_checkpoints")
        close(e["var_std_across_checkpoints"], var.std(0), "var_std_across_checkpoints")
        want_kl = (kl(mean[0], var[0], mean[-1], var[-1]) + kl(mean[-1], var[-1], mean[0], var[0])).mean(0)
        close(e["kl_per_dimension"], want_kl, "kl_per_dimension")
        p = want_kl / want_kl.sum()
        assert e["effective_dimensions"] == pytest.approx(np.exp(-(p * np.log(p)).sum()), rel=1e-4)
        assert e["top3_share"] == pytest.approx(np.sort(want_kl)[-3:].sum() / want_kl.sum(), rel=1e-4)
        assert np.ptp(mean, axis=0).max() > 1e-3  # the checkpoints differ: pi_rl moved between evaluations
    assert len(list((tmp_path / "kept" / "analysis").glob("*.png"))) == len(r["episodes"])
    for p in kept[1:]:
        p.unlink()
    with pytest.raises(SystemExit):  # one checkpoint left: says what to pass
        cli.main(["analyze", "--run-dir", run])
    assert "--keep-checkpoints" in capsys.readouterr().err
