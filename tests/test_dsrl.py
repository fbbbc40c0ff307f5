"""Tests of the DSRL noise space (src/arli/agents/dsrl.py) and residual pieces (agents/residual.py)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arli.agents import dsrl, residual, sac

H, A = 8, 6
REPEATED = dsrl.NoiseConfig(kind="repeated")
FULL = dsrl.NoiseConfig(kind="full")


def test_noise_config_validation():
    with pytest.raises(ValueError, match="kind"):
        dsrl.NoiseConfig(kind="diagonal")
    with pytest.raises(ValueError, match="warmup_sigma"):
        dsrl.NoiseConfig(warmup_sigma=0.0)
    with pytest.raises(ValueError, match="warmup_clip"):
        dsrl.NoiseConfig(warmup_clip=-1.0)
    with pytest.raises(ValueError, match="base_sigma"):
        dsrl.NoiseConfig(base_sigma=-0.1)
    assert hash(REPEATED) == hash(dsrl.NoiseConfig())


def test_w_dim_and_chunk_noise_shapes():
    assert dsrl.w_dim(REPEATED, H, A) == A
    assert dsrl.w_dim(FULL, H, A) == H * A
    w = jnp.arange(A, dtype=jnp.float32)
    chunk = dsrl.to_chunk_noise(w, REPEATED, H, A)
    assert chunk.shape == (H, A)
    np.testing.assert_array_equal(chunk, np.tile(np.arange(A), (H, 1)))  # same vector every step
    w_full = jnp.arange(H * A, dtype=jnp.float32)
    chunk = dsrl.to_chunk_noise(w_full, FULL, H, A)
    np.testing.assert_array_equal(chunk, np.arange(H * A).reshape(H, A))
    with pytest.raises(AssertionError):
        dsrl.to_chunk_noise(w, FULL, H, A)


def test_base_noise_is_the_flow_prior_unless_the_base_runs_colder():
    """The base acting on its own (residual RL's base actions, `base` mode) draws N(0, base_sigma^2 I):
    the same draws as N(0, I), scaled, so base_sigma 1 keeps every earlier run's keys and numbers."""
    keys = jax.random.split(jax.random.key(2), 4000)
    plain = jax.vmap(lambda k: dsrl.sample_base_noise(k, REPEATED, H, A))(keys)
    cold = dsrl.NoiseConfig(kind="repeated", warmup_sigma=0.3, base_sigma=0.3)
    w = jax.vmap(lambda k: dsrl.sample_base_noise(k, cold, H, A))(keys)
    assert abs(float(plain.std()) - 1.0) < 0.02 and abs(float(w.std()) - 0.3) < 0.01
    np.testing.assert_allclose(w, 0.3 * plain, rtol=1e-6)
    assert dsrl.base_noise_name(REPEATED) == "N(0, I)" and dsrl.base_noise_name(cold) == "N(0, 0.3^2 I)"
    zero = dsrl.NoiseConfig(base_sigma=0.0)  # the noise-free chunk, a control
    np.testing.assert_array_equal(dsrl.sample_base_noise(keys[0], zero, H, A), np.zeros(A))
    assert dsrl.PAPER_ALOHA_NOISE.base_sigma == 0.3 and dsrl.PAPER_KINETIX_NOISE.base_sigma == 1.0


@pytest.mark.parametrize("noise", [REPEATED, FULL])
def test_chunk_noise_under_vmap_and_batch(noise):
    ws = jax.random.normal(jax.random.key(0), (5, dsrl.w_dim(noise, H, A)))
    vm = jax.vmap(lambda w: dsrl.to_chunk_noise(w, noise, H, A))(ws)
    assert vm.shape == (5, H, A)
    np.testing.assert_array_equal(vm, dsrl.to_chunk_noise(ws, noise, H, A))


@pytest.mark.parametrize("b_w", [0.5, 1.0, 2.0])
def test_warmup_noise_inside_actor_support(b_w):
    noise = dsrl.NoiseConfig(kind="full", warmup_sigma=5.0)
    keys = jax.random.split(jax.random.key(0), 200)
    w = jax.vmap(lambda k: dsrl.sample_warmup_noise(k, noise, H, A, b_w))(keys)
    assert w.shape == (200, H * A)
    assert float(jnp.abs(w).max()) < b_w  # strictly inside: b_w tanh(u) never reaches b_w
    np.testing.assert_allclose(jnp.abs(w).max(), dsrl.SUPPORT_MARGIN * b_w, rtol=1e-6)
    # The actor can represent every stored w: arctanh(w / b_w) is finite.
    assert bool(jnp.all(jnp.isfinite(jnp.arctanh(w / b_w))))


def test_warmup_noise_distribution_and_clip():
    keys = jax.random.split(jax.random.key(1), 4000)
    noise = dsrl.NoiseConfig(kind="repeated", warmup_sigma=0.3)
    w = jax.vmap(lambda k: dsrl.sample_warmup_noise(k, noise, H, A, 2.0))(keys)
    assert w.shape == (4000, A)
    assert abs(float(w.std()) - 0.3) < 0.01 and abs(float(w.mean())) < 0.01
    clipped = dsrl.NoiseConfig(kind="repeated", warmup_sigma=1.0, warmup_clip=0.5)
    w = jax.vmap(lambda k: dsrl.sample_warmup_noise(k, clipped, H, A, 1.0))(keys)
    assert float(jnp.abs(w).max()) == pytest.approx(0.5)
    # With b_w below the clip, the support bound wins.
    w = jax.vmap(lambda k: dsrl.sample_warmup_noise(k, clipped, H, A, 0.4))(keys)
    assert float(jnp.abs(w).max()) == pytest.approx(0.999 * 0.4)


@pytest.mark.parametrize("noise", [REPEATED, FULL])
def test_base_noise_standard_normal(noise):
    keys = jax.random.split(jax.random.key(2), 3000)
    w = jax.vmap(lambda k: dsrl.sample_base_noise(k, noise, H, A))(keys)
    assert w.shape == (3000, dsrl.w_dim(noise, H, A))
    assert abs(float(w.std()) - 1.0) < 0.02 and abs(float(w.mean())) < 0.02
    assert float(jnp.abs(w).max()) > 3.0  # not clipped: the base policy's own distribution


def test_paper_presets_match_tables():
    k = dsrl.PAPER_KINETIX_SAC
    assert (k.hidden, k.depth, k.num_critics, k.batch_size, k.utd, k.b_w) == (256, 3, 10, 256, 20, 1.0)
    assert (k.actor_lr, k.critic_lr, k.temp_lr, k.tau, k.init_temperature) == (1e-4, 3e-4, 3e-4, 0.005, 1.0)
    assert k.critic_reduction == "mean" and not k.entropy_backup and k.target_entropy is None
    a, r = dsrl.PAPER_ALOHA_SAC, dsrl.PAPER_REAL_SAC
    assert (a.hidden, a.utd, a.b_w, a.num_critics) == (128, 25, 2.0, 10)
    assert (r.hidden, r.utd, r.b_w, r.num_critics) == (128, 20, 0.5, 10)
    # Target entropy -d/2 with d = dim(w): 6-dim repeated Kinetix noise -> -3.
    assert k.resolved_target_entropy(dsrl.w_dim(dsrl.PAPER_KINETIX_NOISE, 8, 6)) == -3.0
    assert dsrl.PAPER_ALOHA_NOISE.warmup_sigma == 0.3
    assert dsrl.PAPER_REAL_NOISE.warmup_clip == 0.5


def test_noise_agent_feeds_chunk_shape():
    """pi_rl is a SAC agent over w: its sample maps to an [H, A] chunk noise inside +-b_w."""
    cfg = dataclasses.replace(dsrl.PAPER_KINETIX_SAC, hidden=16, depth=1, num_critics=2, b_w=2.0)
    obs_dim = 7
    for noise in (REPEATED, FULL):
        agent = sac.create(jax.random.key(0), cfg, obs_dim, dsrl.w_dim(noise, H, A))
        w = sac.sample_actions(agent, jnp.ones((obs_dim,)), jax.random.key(1))
        chunk = dsrl.to_chunk_noise(w, noise, H, A)
        assert chunk.shape == (H, A) and float(jnp.abs(chunk).max()) <= 2.0


# ---------------------------------------------------------------- residual baseline


def test_residual_preset_and_validation():
    p = residual.PAPER_KINETIX_RESIDUAL_SAC
    assert (p.actor_lr, p.critic_lr, p.utd, p.num_critics, p.b_w) == (1e-6, 1e-4, 4, 10, 0.1)
    assert p.actor_zero_last
    assert residual.check_residual_config(p) is p
    big = dataclasses.replace(p, b_w=0.5)
    with pytest.raises(ValueError, match="b_w <= 0.1"):
        residual.check_residual_config(big)
    assert residual.check_residual_config(big, allow_large_b_w=True) is big


def test_residual_action_and_zero_init_actor():
    base = jnp.array([[0.2, -0.4, 1.0]])
    np.testing.assert_allclose(residual.residual_action(base, jnp.full((1, 3), 0.05)), base + 0.05)
    with pytest.raises(AssertionError):
        residual.residual_action(base, jnp.zeros((1, 2)))
    obs = jnp.ones((1, 4))
    x = residual.residual_obs(obs, base)
    assert x.shape == (1, 7)
    cfg = dataclasses.replace(residual.PAPER_KINETIX_RESIDUAL_SAC, hidden=16, depth=1, num_critics=2)
    agent = sac.create(jax.random.key(0), cfg, 7, 3)
    a_res = sac.sample_actions(agent, x, jax.random.key(1), deterministic=True)
    np.testing.assert_array_equal(a_res, np.zeros((1, 3)))  # last actor layer starts at zero
    stoch = sac.sample_actions(agent, x, jax.random.key(1))
    assert float(jnp.abs(stoch).max()) <= 0.1
