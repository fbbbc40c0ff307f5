"""RTC prefix weights, guidance weight and guided velocity (docs/design.md section 4)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from arli.policies import flow, rtc


@pytest.mark.parametrize(
    "d, e, schedule, expected",
    [
        (1, 4, "exp", [1, 0.488, 0.189, 0.041, 0, 0, 0, 0]),
        (2, 4, "exp", [1, 1, 0.368, 0.077, 0, 0, 0, 0]),
        (1, 4, "linear", [1, 0.75, 0.5, 0.25, 0, 0, 0, 0]),
        (2, 4, "linear", [1, 1, 2 / 3, 1 / 3, 0, 0, 0, 0]),
        (1, 4, "hard", [1, 0, 0, 0, 0, 0, 0, 0]),
        (0, 4, "linear", [0.8, 0.6, 0.4, 0.2, 0, 0, 0, 0]),
    ],
)
def test_prefix_weights_worked_examples(d, e, schedule, expected):
    w = np.asarray(rtc.prefix_weights(8, d, e, schedule))
    assert w.shape == (8,)
    np.testing.assert_allclose(w, expected, atol=5e-4)


@pytest.mark.parametrize("schedule", rtc.SCHEDULES)
def test_prefix_weights_d_equals_e_is_hard_for_every_schedule(schedule):
    w = np.asarray(rtc.prefix_weights(8, 4, 4, schedule))
    np.testing.assert_array_equal(w, [1, 1, 1, 1, 0, 0, 0, 0])


def test_prefix_weights_custom_end_and_monotone():
    w = np.asarray(rtc.prefix_weights(50, 10, 20, "exp", end=40))
    assert (w[:10] == 1).all() and (w[40:] == 0).all()
    assert (np.diff(w[10:40]) < 0).all() and (w[10:40] > 0).all()


def test_prefix_weights_traced_delay_under_vmap():
    ws = jax.jit(jax.vmap(lambda d: rtc.prefix_weights(8, d, 4, "exp")))(jnp.arange(1, 5))
    for d in range(1, 5):
        np.testing.assert_allclose(ws[d - 1], rtc.prefix_weights(8, d, 4, "exp"), atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(H=8, d=-1, e=4), "0 <= d <= H"),
        (dict(H=8, d=9, e=0), "0 <= d <= H"),
        (dict(H=8, d=1, e=9), "0 <= e <= H"),
        (dict(H=8, d=5, e=4), "d \\+ e <= H"),
        (dict(H=8, d=1, e=4, end=9), "0 <= end <= H"),
        (dict(H=8, d=1, e=4, schedule="cosine"), "schedule"),
        (dict(H=0, d=0, e=0), "positive int"),
    ],
)
def test_prefix_weights_invalid_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        rtc.prefix_weights(**kwargs)


def test_guidance_weight_worked_example():
    lam = rtc.guidance_weight(jnp.arange(5) / 5, 5.0)
    np.testing.assert_allclose(lam, [5, 4.25, 2.1667, 2.1667, 4.25], atol=1e-3)
    assert float(rtc.guidance_weight(1.0, 5.0)) == 5.0
    assert float(rtc.guidance_weight(0.0, 10.0)) == 10.0
    g = jax.grad(lambda t: rtc.guidance_weight(t, 5.0))(0.0)  # no NaN leaks through the guard
    assert np.isfinite(g)


def _policy(seed=0, H=8, A=2):
    cfg = flow.FlowPolicyConfig(obs_dim=3, action_dim=A, H=H, hidden=32, depth=2, context_dim=16)
    return flow.FlowPolicy(cfg, rngs=nnx.Rngs(seed))


def test_guidance_is_static_beta_and_hashable():
    g = rtc.Guidance(target=jnp.zeros((8, 2)), weights=jnp.ones(8), beta=5.0)
    leaves, treedef = jax.tree_util.tree_flatten(g)
    assert len(leaves) == 2
    hash(treedef)


def test_guided_velocity_matches_explicit_jacobian():
    pol = _policy()
    ctx = pol.encode(jnp.ones(3))
    x = jax.random.normal(jax.random.key(1), (8, 2))
    tau = 0.4
    y = jax.random.normal(jax.random.key(2), (8, 2))
    wts = rtc.prefix_weights(8, 2, 4, "exp")
    vf = lambda x_: pol.velocity(ctx, x_, tau)
    got = rtc.guided_velocity(vf, x, tau, rtc.Guidance(target=y, weights=wts, beta=5.0))
    xhat = lambda x_: x_ + (1 - tau) * vf(x_)
    J = jax.jit(jax.jacobian(xhat))(x).reshape(16, 16)  # d xhat / d x
    err = (wts[:, None] * (y - xhat(x))).reshape(16)
    want = vf(x) + rtc.guidance_weight(tau, 5.0) * (J.T @ err).reshape(8, 2)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_zero_weights_give_exactly_the_unguided_velocity_and_sample():
    pol = _policy()
    ctx = pol.encode(jnp.ones(3))
    x = jax.random.normal(jax.random.key(3), (8, 2))
    g = rtc.Guidance(target=jnp.full((8, 2), 7.0), weights=jnp.zeros(8), beta=5.0)
    vf = lambda x_: pol.velocity(ctx, x_, 0.2)
    np.testing.assert_array_equal(rtc.guided_velocity(vf, x, 0.2, g), vf(x))
    np.testing.assert_array_equal(flow.denoise(pol, ctx, x, g), flow.denoise(pol, ctx, x))


def test_guided_denoise_equals_python_euler_loop():
    pol = _policy()
    ctx = pol.encode(jnp.ones(3))
    w = jax.random.normal(jax.random.key(4), (8, 2))
    g = rtc.Guidance(target=jnp.ones((8, 2)), weights=rtc.prefix_weights(8, 1, 4), beta=5.0)
    x, K = w, pol.config.num_steps
    for k in range(K):
        tau = k / K
        x = x + rtc.guided_velocity(lambda x_: pol.velocity(ctx, x_, tau), x, tau, g) / K
    np.testing.assert_allclose(jax.jit(flow.denoise)(pol, ctx, w, g), x, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("d", [1, 2, 4])
def test_guidance_pulls_prefix_toward_target(d):
    pol = _policy(seed=5)
    obs = jnp.ones(3)
    ws = jax.random.normal(jax.random.key(6), (64, 8, 2))  # batch of noises
    y = 2.0 * jnp.sin(jnp.arange(16.0)).reshape(8, 2)  # a committed chunk far from the samples
    g = rtc.Guidance(target=y, weights=rtc.prefix_weights(8, d, 4, "exp"), beta=5.0)
    batched = jax.jit(jax.vmap(flow.sample, in_axes=(None, None, 0, None)))
    plain = batched(pol, obs, ws, None)
    guided = batched(pol, obs, ws, g)
    err = lambda a: float(jnp.mean((a[:, :d] - y[:d]) ** 2))
    assert err(guided) < 0.5 * err(plain), (err(guided), err(plain))
    # the unguided tail is where the chunk is free: guidance must not blow it up
    assert bool(jnp.all(jnp.isfinite(guided)))
