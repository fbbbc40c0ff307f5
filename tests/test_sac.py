"""Tests of the SAC core (src/arli/agents/sac.py): losses by hand, shapes, determinism, learning."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arli.agents import sac
from arli.data import replay

OBS, ACT, B = 5, 3, 16
SMALL = sac.SACConfig(hidden=32, depth=2, num_critics=4, batch_size=B, b_w=0.5)  # one compile, reused


def _batch(key, b=B, obs_dim=OBS, act_dim=ACT):
    k = jax.random.split(key, 6)
    return {
        "obs": jax.random.normal(k[0], (b, obs_dim)),
        "actions": jnp.tanh(jax.random.normal(k[1], (b, act_dim))),
        "rewards": jax.random.normal(k[2], (b,)),
        "masks": (jax.random.uniform(k[3], (b,)) > 0.3).astype(jnp.float32),
        "discounts": jnp.full((b,), 0.99**4),
        "next_obs": jax.random.normal(k[4], (b, obs_dim)),
    }


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


# ---------------------------------------------------------------- config


def test_config_hashable_and_validated():
    assert hash(SMALL) == hash(dataclasses.replace(SMALL))
    with pytest.raises(ValueError, match="num_critics"):
        sac.SACConfig(num_critics=0)
    with pytest.raises(ValueError, match="subset_size"):
        sac.SACConfig(num_critics=2, critic_reduction="min_subset", subset_size=3)
    with pytest.raises(ValueError, match="critic_reduction"):
        sac.SACConfig(critic_reduction="max")
    with pytest.raises(ValueError, match="tau"):
        sac.SACConfig(tau=0.0)
    with pytest.raises(ValueError, match="b_w"):
        sac.SACConfig(b_w=-1.0)
    with pytest.raises(ValueError, match="log_std_min"):
        sac.SACConfig(log_std_min=2.0, log_std_max=2.0)


def test_target_entropy_default_is_minus_half_act_dim():
    assert sac.SACConfig().resolved_target_entropy(6) == -3.0
    assert sac.SACConfig().resolved_target_entropy(32) == -16.0
    assert sac.SACConfig(target_entropy=-1.5).resolved_target_entropy(6) == -1.5


# ---------------------------------------------------------------- closed forms


@pytest.mark.parametrize("b_w", [1.0, 0.5, 2.0])
def test_squashed_log_prob_closed_form_and_normalised(b_w):
    mean, log_std = 0.3, math.log(0.7)
    u = np.linspace(-4.0, 4.0, 9)
    got = sac.squashed_log_prob(jnp.asarray(u)[:, None], jnp.full((9, 1), mean), jnp.full((9, 1), log_std), b_w)
    # Change of variables a = b_w tanh(u): p(a) = N(u; mean, std) / (b_w (1 - tanh(u)^2)).
    std = 0.7
    ref = -0.5 * ((u - mean) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi)) - np.log(b_w * (1 - np.tanh(u) ** 2))
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    # Density over a in (-b_w, b_w) integrates to one (checks the b_w Jacobian).
    a = np.linspace(-b_w, b_w, 200_001)[1:-1]
    ua = np.arctanh(a / b_w)
    dens = np.exp(np.asarray(sac.squashed_log_prob(
        jnp.asarray(ua, jnp.float32)[:, None], jnp.full((a.size, 1), mean), jnp.full((a.size, 1), log_std), b_w
    )))
    assert abs(np.trapezoid(dens, a) - 1.0) < 1e-3


def test_compute_target_q_against_numpy():
    rng = np.random.default_rng(0)
    E, b = 5, 7
    next_qs, r = rng.normal(size=(E, b)), rng.normal(size=b)
    masks, disc, logp = rng.integers(0, 2, b).astype(float), np.full(b, 0.9), rng.normal(size=b)
    alpha, key = 0.3, jax.random.key(0)
    args = [jnp.asarray(x, jnp.float32) for x in (next_qs, r, masks, disc, logp)]

    got = sac.compute_target_q(sac.SACConfig(num_critics=E), *args, alpha, key)
    np.testing.assert_allclose(got, r + disc * masks * next_qs.mean(0), rtol=1e-5, atol=1e-6)

    cfg = sac.SACConfig(num_critics=E, entropy_backup=True)
    got = sac.compute_target_q(cfg, *args, alpha, key)
    np.testing.assert_allclose(got, r + disc * masks * (next_qs.mean(0) - alpha * logp), rtol=1e-5, atol=1e-6)

    cfg = sac.SACConfig(num_critics=E, critic_reduction="min_subset", subset_size=2)
    got = np.asarray(sac.compute_target_q(cfg, *args, alpha, key))
    candidates = [r + disc * masks * np.minimum(next_qs[i], next_qs[j]) for i in range(E) for j in range(i + 1, E)]
    assert any(np.allclose(got, c, atol=1e-5) for c in candidates)  # one subset for the whole batch


def _np_critic(agent, obs, act):
    """Numpy reimplementation of the critic ensemble: [E, b]."""
    heads = agent.critic.heads
    x = np.concatenate([obs, act], -1)
    outs = []
    for e in range(agent.config.num_critics):
        h = x
        for layer, norm in zip(heads.hidden_layers, heads.norms):
            h = h @ np.asarray(layer.kernel[...])[e] + np.asarray(layer.bias[...])[e]
            mu, var = h.mean(-1, keepdims=True), h.var(-1, keepdims=True)
            h = (h - mu) / np.sqrt(var + 1e-6) * np.asarray(norm.scale[...])[e] + np.asarray(norm.bias[...])[e]
            h = np.maximum(h, 0.0)
        outs.append(h @ np.asarray(heads.out.kernel[...])[e] + np.asarray(heads.out.bias[...])[e])
    return np.stack(outs)[..., 0]


def test_critic_forward_and_loss_against_numpy():
    # With log-std clipped to ~-19 the sampled a' equals b_w tanh(mean(s')) up to ~1e-8.
    cfg = dataclasses.replace(SMALL, log_std_min=-20.0, log_std_max=-19.0)
    agent = sac.create(jax.random.key(0), cfg, OBS, ACT)
    batch = _batch(jax.random.key(1))
    np_b = {k: np.asarray(v, np.float64) for k, v in batch.items()}
    next_a = np.asarray(sac.sample_actions(agent, batch["next_obs"], jax.random.key(0), deterministic=True))

    qs = np.asarray(agent.critic(batch["obs"], batch["actions"]))
    np.testing.assert_allclose(qs, _np_critic(agent, np_b["obs"], np_b["actions"]), rtol=1e-4, atol=1e-5)

    next_q = _np_critic(agent, np_b["next_obs"], next_a).mean(0)
    target = np_b["rewards"] + np_b["discounts"] * np_b["masks"] * next_q
    loss = np.mean((_np_critic(agent, np_b["obs"], np_b["actions"]) - target) ** 2)
    _, metrics = sac.update(agent, batch, jax.random.key(2))
    np.testing.assert_allclose(metrics["critic/target_q_mean"], target.mean(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(metrics["critic/loss"], loss, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(metrics["critic/q_mean"], qs.mean(), rtol=1e-4, atol=1e-6)


def test_temperature_loss_and_direction():
    loss = sac.temperature_loss(jnp.log(2.0), jnp.array([1.0, 3.0]), -1.0)
    np.testing.assert_allclose(loss, -2.0 * (2.0 - 1.0), rtol=1e-6)
    # At init the entropy is above the default target -act_dim/2, so alpha must shrink.
    agent = sac.create(jax.random.key(0), SMALL, OBS, ACT)
    new, m = sac.update(agent, _batch(jax.random.key(1)), jax.random.key(2))
    assert float(m["actor/entropy"]) > SMALL.resolved_target_entropy(ACT)
    assert float(new.log_alpha) < float(agent.log_alpha)
    np.testing.assert_allclose(m["actor/temperature"], jnp.exp(new.log_alpha), rtol=1e-6)


# ---------------------------------------------------------------- shapes, purity, determinism


def test_shapes_and_ensemble_stacking():
    agent = sac.create(jax.random.key(0), SMALL, OBS, ACT)
    k0 = agent.critic.heads.hidden_layers[0].kernel[...]
    assert k0.shape == (SMALL.num_critics, OBS + ACT, SMALL.hidden)
    assert agent.critic(jnp.zeros((7, OBS)), jnp.zeros((7, ACT))).shape == (SMALL.num_critics, 7)
    assert not np.allclose(k0[0], k0[1])  # heads initialised independently
    out_agent, metrics = jax.eval_shape(sac.update, agent, _batch(jax.random.key(1)), jax.random.key(2))
    assert jax.tree_util.tree_structure(out_agent) == jax.tree_util.tree_structure(agent)
    for a, b in zip(jax.tree_util.tree_leaves(out_agent), jax.tree_util.tree_leaves(agent)):
        assert a.shape == b.shape and a.dtype == b.dtype
    assert {"critic/loss", "critic/q_mean", "actor/loss", "actor/entropy", "actor/temperature"} <= set(metrics)
    assert all(m.shape == () for m in metrics.values())


def test_sample_actions_shapes_bounds_deterministic():
    assert SMALL.b_w == 0.5
    agent = sac.create(jax.random.key(0), SMALL, OBS, ACT)
    obs = jax.random.normal(jax.random.key(1), (9, OBS)) * 10
    a = sac.sample_actions(agent, obs, jax.random.key(2))
    assert a.shape == (9, ACT) and float(jnp.abs(a).max()) <= 0.5
    assert sac.sample_actions(agent, obs[0], jax.random.key(2)).shape == (ACT,)
    det = sac.sample_actions(agent, obs, jax.random.key(3), deterministic=True)
    mean, _ = agent.actor(obs)
    np.testing.assert_allclose(det, 0.5 * jnp.tanh(mean), rtol=1e-6)
    np.testing.assert_array_equal(det, sac.sample_actions(agent, obs, jax.random.key(4), deterministic=True))


def test_update_is_pure_and_polyak():
    agent = sac.create(jax.random.key(0), SMALL, OBS, ACT)
    np.testing.assert_array_equal(  # target starts as a copy
        agent.target_critic.heads.out.kernel[...], agent.critic.heads.out.kernel[...]
    )
    before = _leaves(agent)
    new, _ = sac.update(agent, _batch(jax.random.key(1)), jax.random.key(2))
    for x, y in zip(before, _leaves(agent)):
        np.testing.assert_array_equal(x, y)  # the input agent is untouched
    tau = SMALL.tau
    for t_old, c_new, t_new in zip(
        _leaves(agent.target_critic), _leaves(new.critic), _leaves(new.target_critic)
    ):
        np.testing.assert_allclose(t_new, (1 - tau) * t_old + tau * c_new, rtol=1e-5, atol=1e-7)
    assert not np.allclose(_leaves(new.actor)[0], _leaves(agent.actor)[0])


def test_update_bitwise_deterministic_and_key_dependent():
    agent = sac.create(jax.random.key(0), SMALL, OBS, ACT)
    batch = _batch(jax.random.key(1))
    a1, m1 = sac.update(agent, batch, jax.random.key(5))
    a2, m2 = sac.update(agent, batch, jax.random.key(5))
    a3, _ = sac.update(agent, batch, jax.random.key(6))
    for x, y in zip(_leaves(a1), _leaves(a2)):
        np.testing.assert_array_equal(x, y)
    for k in m1:
        np.testing.assert_array_equal(m1[k], m2[k])
    assert any(not np.array_equal(x, y) for x, y in zip(_leaves(a1.actor), _leaves(a3.actor)))


def test_min_subset_and_entropy_backup_trace():
    # Numerics of both options are pinned by test_compute_target_q_against_numpy; this checks wiring.
    cfg = dataclasses.replace(SMALL, critic_reduction="min_subset", entropy_backup=True)
    agent = sac.create(jax.random.key(0), cfg, OBS, ACT)
    _, m = jax.eval_shape(sac.update, agent, _batch(jax.random.key(1)), jax.random.key(2))
    assert m["critic/loss"].shape == ()


def test_update_from_buffer_matches_loop_and_is_deterministic():
    agent = sac.create(jax.random.key(0), SMALL, OBS, ACT)
    example = jax.tree_util.tree_map(lambda x: x[0], _batch(jax.random.key(0)))
    buf = replay.add(replay.create(example, 64), _batch(jax.random.key(3), b=40))
    n, key = 3, jax.random.key(4)
    scanned, mean_metrics = sac.update_from_buffer(agent, buf, key, num_steps=n)
    again, _ = sac.update_from_buffer(agent, buf, key, num_steps=n)
    looped, losses = agent, []
    for k in jax.random.split(key, n):
        sample_key, update_key = jax.random.split(k)
        looped, m = sac.update(looped, replay.sample(buf, sample_key, SMALL.batch_size), update_key)
        losses.append(float(m["critic/loss"]))
    assert all(v.shape == () for v in mean_metrics.values())
    np.testing.assert_allclose(mean_metrics["critic/loss"], np.mean(losses), rtol=1e-4)
    for x, y, z in zip(_leaves(scanned), _leaves(looped), _leaves(again)):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-6)
        np.testing.assert_array_equal(x, z)


# ---------------------------------------------------------------- learning (tier 2)


@pytest.mark.slow
def test_learns_continuous_bandit():
    """One-step bandit r = -||a - f(s)||^2 (masks 0): the deterministic policy approaches f."""
    obs_dim, act_dim, n = 3, 2, 4096
    M = jnp.array([[1.0, -0.5], [0.5, 1.0], [-1.0, 0.3]])
    f = lambda s: 0.6 * jnp.tanh(s @ M)  # [b, a], inside the b_w = 1 support
    k = jax.random.split(jax.random.key(0), 4)
    obs = jax.random.normal(k[0], (n, obs_dim))
    actions = jax.random.uniform(k[1], (n, act_dim), minval=-1.0, maxval=1.0)
    data = {
        "obs": obs, "actions": actions,
        "rewards": -jnp.sum(jnp.square(actions - f(obs)), -1),
        "masks": jnp.zeros((n,)), "discounts": jnp.full((n,), 0.99), "next_obs": obs,
    }
    buf = replay.add(replay.create(jax.tree_util.tree_map(lambda x: x[0], data), n), data)
    cfg = sac.SACConfig(hidden=64, depth=2, num_critics=2, batch_size=128, actor_lr=1e-3, critic_lr=1e-3, temp_lr=1e-3)
    agent = sac.create(jax.random.key(1), cfg, obs_dim, act_dim)

    test_obs = jax.random.normal(k[2], (512, obs_dim))

    def err(agent):
        a = sac.sample_actions(agent, test_obs, k[3], deterministic=True)
        return float(jnp.mean(jnp.sum(jnp.square(a - f(test_obs)), -1)))

    untrained = err(agent)
    agent, metrics = sac.update_from_buffer(agent, buf, jax.random.key(2), num_steps=1200)
    trained = err(agent)
    assert untrained > 0.1, untrained
    assert trained < 0.03, (trained, untrained, {k: float(v) for k, v in metrics.items()})


def test_split_pixels_and_random_shift():
    """Images at given offsets of a flat state come out stacked along channels and the rest in order;
    a shift moves every image of a sample by one offset and leaves the other features alone."""
    from arli.nn import random_shift, split_pixels

    shape, n = (4, 5, 2), 40
    x = jnp.arange(2 * (3 + n + 2 + n + 1), dtype=jnp.float32).reshape(2, -1)
    offsets = (3, 3 + n + 2)
    images, state = split_pixels(x, shape, offsets)
    assert images.shape == (2, 4, 5, 4) and state.shape == (2, 6)
    np.testing.assert_array_equal(images[..., :2], x[:, 3:3 + n].reshape(2, 4, 5, 2))
    np.testing.assert_array_equal(images[..., 2:], x[:, offsets[1]:offsets[1] + n].reshape(2, 4, 5, 2))
    np.testing.assert_array_equal(state, np.concatenate([x[:, :3], x[:, 3 + n:offsets[1]], x[:, -1:]], 1))
    assert random_shift(jax.random.key(0), x, shape, offsets, pad=0) is x
    y = random_shift(jax.random.key(1), x, shape, offsets, pad=1)
    np.testing.assert_array_equal(split_pixels(y, shape, offsets)[1], state)
    for b in range(2):
        a = np.pad(np.asarray(images[b]), ((1, 1), (1, 1), (0, 0)), mode="edge")
        got = np.asarray(split_pixels(y, shape, offsets)[0][b])
        hits = [(i, j) for i in range(3) for j in range(3) if np.array_equal(a[i:i + 4, j:j + 5], got)]
        assert hits, f"sample {b} is not a crop of its padded images"  # one shift for both frames
    tiled = jnp.tile(x, (16, 1))  # 32 samples: some are shifted away from the centre crop
    assert not np.array_equal(np.asarray(random_shift(jax.random.key(2), tiled, shape, offsets, pad=1)), np.asarray(tiled))


def test_pixel_sac_learns_an_action_only_the_image_tells():
    """Pixel SAC: a one-step bandit whose best action (+-0.5) is given by which half of the image is
    lit, with a state vector that carries no information: the actor's CNN must read the image."""
    shape, n = (8, 8, 1), 2048
    k = jax.random.split(jax.random.key(0), 4)
    side = jax.random.bernoulli(k[0], 0.5, (n,))
    cols = jnp.arange(8) < 4
    img = jnp.where(side[:, None, None], cols[None, None, :], ~cols[None, None, :]).astype(jnp.float32)
    img = jnp.broadcast_to(img, (n, 8, 8)).reshape(n, 64)
    obs = jnp.concatenate([jax.random.normal(k[1], (n, 2)), img], axis=1)  # state first, then the image
    best = jnp.where(side, 0.5, -0.5)[:, None]
    actions = jax.random.uniform(k[2], (n, 1), minval=-1.0, maxval=1.0)
    data = {"obs": obs, "actions": actions, "rewards": -jnp.sum(jnp.square(actions - best), -1),
            "masks": jnp.zeros((n,)), "discounts": jnp.full((n,), 0.99), "next_obs": obs}
    buf = replay.add(replay.create(jax.tree_util.tree_map(lambda x: x[0], data), n), data)
    cfg = sac.SACConfig(hidden=32, depth=2, num_critics=2, batch_size=64, actor_lr=1e-3, critic_lr=1e-3, temp_lr=1e-3,
                        image_shape=shape, image_offsets=(2,), encoder_filters=8, encoder_layers=2,
                        encoder_features=16, random_shift=1)
    agent = sac.create(jax.random.key(1), cfg, obs.shape[1], 1)
    assert agent.actor.trunk is not None and agent.critic.trunk is not None

    def err(agent):
        a = sac.sample_actions(agent, obs[:256], k[3], deterministic=True)
        return float(jnp.mean(jnp.square(a - best[:256])))

    untrained = err(agent)
    agent, _ = sac.update_from_buffer(agent, buf, jax.random.key(2), num_steps=600)
    trained = err(agent)
    assert untrained > 0.15, untrained
    assert trained < 0.05, (trained, untrained)


def test_conv_encoder_strides_its_leading_layers():
    """`strided` leading stride-2 convolutions: the sizes follow VALID 3x3 arithmetic (64 -> 31 -> 15 ->
    7 -> 5), one strided layer is the paper's encoder, and a count beyond the layers is refused."""
    from flax import nnx

    from arli.nn import ConvEncoder

    paper = ConvEncoder((64, 64, 3), 8, rngs=nnx.Rngs(0), filters=4, layers=4)
    cheap = ConvEncoder((64, 64, 3), 8, rngs=nnx.Rngs(0), filters=4, layers=4, strided=3)
    assert paper.flat_dim == 25 * 25 * 4 and cheap.flat_dim == 5 * 5 * 4
    assert [c.strides for c in cheap.convs] == [2, 2, 2, 1]
    out = cheap(jnp.zeros((2, 3, 64, 64, 3)))
    assert out.shape == (2, 3, 8)
    with pytest.raises(ValueError, match="strided=5"):
        ConvEncoder((64, 64, 3), 8, rngs=nnx.Rngs(0), layers=4, strided=5)
