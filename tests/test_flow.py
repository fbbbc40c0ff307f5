"""Flow-matching chunk policy: sampler, BC, save/load (docs/design.md section 4)."""

import os

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from arli.policies import flow, rtc

CFG = flow.FlowPolicyConfig(obs_dim=3, action_dim=2, H=4, hidden=32, depth=2, context_dim=16)


def _policy(cfg=CFG, seed=0):
    return flow.FlowPolicy(cfg, rngs=nnx.Rngs(seed))


def _params(policy):
    return jax.tree_util.tree_leaves(nnx.state(policy))


# --- config -------------------------------------------------------------------------------------


def test_config_roundtrip_and_validation():
    assert flow.FlowPolicyConfig.from_dict(CFG.to_dict()) == CFG
    assert flow.FlowPolicyConfig.from_dict({"obs_dim": 3, "action_dim": 2}).H == 8
    with pytest.raises(ValueError, match="unknown fields"):
        flow.FlowPolicyConfig.from_dict({**CFG.to_dict(), "horizon": 3})
    with pytest.raises(ValueError, match="FlowPolicyConfig.H=0"):
        flow.FlowPolicyConfig(obs_dim=3, action_dim=2, H=0)
    with pytest.raises(ValueError, match="activation"):
        flow.FlowPolicyConfig(obs_dim=3, action_dim=2, activation="swishy")


# --- shapes ------------------------------------------------------------------------------------


def test_eval_shape_encode_velocity_denoise():
    pol = _policy()
    obs = jax.ShapeDtypeStruct((3,), jnp.float32)
    ctx = jax.ShapeDtypeStruct((16,), jnp.float32)
    x = jax.ShapeDtypeStruct((4, 2), jnp.float32)
    assert jax.eval_shape(lambda p, o: p.encode(o), pol, obs).shape == (16,)
    assert jax.eval_shape(lambda p, c, x: p.velocity(c, x, 0.3), pol, ctx, x).shape == (4, 2)
    assert jax.eval_shape(flow.denoise, pol, ctx, x).shape == (4, 2)
    g = rtc.Guidance(target=jnp.zeros((4, 2)), weights=jnp.ones(4), beta=5.0)
    assert jax.eval_shape(flow.sample, pol, obs, x, g).shape == (4, 2)


def test_vmap_and_leading_batch_dims_agree():
    pol = _policy()
    obs = jax.random.normal(jax.random.key(0), (5, 3))
    w = jax.random.normal(jax.random.key(1), (5, 4, 2))
    vm = jax.jit(jax.vmap(flow.sample, in_axes=(None, 0, 0)))(pol, obs, w)
    batched = flow.sample(pol, obs, w)
    single = flow.sample(pol, obs[2], w[2])
    assert vm.shape == batched.shape == (5, 4, 2)
    np.testing.assert_allclose(vm, batched, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(vm[2], single, rtol=1e-5, atol=1e-5)


# --- Euler sampler against closed-form fields ---------------------------------------------------

Y = jnp.arange(8.0).reshape(4, 2) - 3.0  # [H, A]


class ToTarget(flow.FlowPolicy):
    """v = (Y - x) / (1 - tau): Euler with tau_k = k/K lands exactly on Y after K steps."""

    def velocity(self, context, x, tau):
        return (Y - x) / (1.0 - tau)


class Linear(flow.FlowPolicy):
    """v = a x: K Euler steps give w (1 + a/K)^K."""

    def velocity(self, context, x, tau):
        return 0.7 * x


class TimeOnly(flow.FlowPolicy):
    """v = tau: K Euler steps at tau_k = k/K add sum_k k/K^2 = (K-1)/(2K)."""

    def velocity(self, context, x, tau):
        return jnp.full_like(x, 1.0) * tau


@pytest.mark.parametrize("K", [1, 5, 10])
def test_euler_sampler_closed_form_fields(K):
    cfg = flow.FlowPolicyConfig(**{**CFG.to_dict(), "num_steps": K})
    w = jax.random.normal(jax.random.key(2), (4, 2))
    ctx = jnp.zeros(16)
    got = jax.jit(flow.denoise)(ToTarget(cfg, rngs=nnx.Rngs(0)), ctx, w)
    np.testing.assert_allclose(got, Y, rtol=1e-5, atol=1e-5)
    got = flow.denoise(Linear(cfg, rngs=nnx.Rngs(0)), ctx, w)
    np.testing.assert_allclose(got, w * (1 + 0.7 / K) ** K, rtol=1e-5)
    got = flow.denoise(TimeOnly(cfg, rngs=nnx.Rngs(0)), ctx, w)
    np.testing.assert_allclose(got, w + (K - 1) / (2 * K), rtol=1e-5, atol=1e-6)


def test_zero_output_layer_returns_the_noise():
    pol = _policy()
    pol.expert.out.kernel[...] = jnp.zeros_like(pol.expert.out.kernel[...])
    pol.expert.out.bias[...] = jnp.zeros_like(pol.expert.out.bias[...])
    w = jax.random.normal(jax.random.key(3), (4, 2))
    np.testing.assert_array_equal(flow.sample(pol, jnp.ones(3), w), w)
    # and the BC loss is then E|A - w|^2 = mean(A^2) + 1 for w ~ N(0, I)
    chunk = jnp.full((1024, 4, 2), 0.5)
    loss = flow.bc_loss(pol, jnp.zeros((1024, 3)), chunk, jax.random.key(4))
    assert abs(float(loss) - 1.25) < 0.08


def _hand_euler(pol, obs, w):
    """K explicit Euler steps of the velocity net from x_0 = w at tau_k = k / K, accumulated in
    float64 in a Python loop (in the flow's units, then mapped back to the env's)."""
    c = pol.config
    ctx = pol.encode(jnp.asarray(obs))
    x = np.asarray(w, np.float64)  # the noise is in the flow's (standardised) units
    for k in range(c.num_steps):
        v = np.asarray(pol.velocity(ctx, jnp.asarray(x, jnp.float32), k / c.num_steps), np.float64)
        x = x + v / c.num_steps
    if c.action_loc is not None:
        x = np.asarray(c.action_loc) + np.asarray(c.action_scale) * x
    return x


@pytest.mark.parametrize("cfg", [
    CFG,
    flow.FlowPolicyConfig(obs_dim=3, action_dim=2, H=4, hidden=32, depth=2, context_dim=16, num_steps=7,
                          prediction="action", action_loc=(0.5, -2.0), action_scale=(2.0, 0.25)),
], ids=["velocity", "action_affine"])
def test_sample_is_deterministic_in_obs_and_w(cfg):
    """sample(obs, w) is K Euler steps of the velocity net from w (checked against a hand-rolled loop,
    eager and jitted), the same for the same (obs, w) and different when either changes."""
    pol = _policy(cfg, seed=4)
    obs = jax.random.normal(jax.random.key(5), (3,))
    w = jax.random.normal(jax.random.key(6), (4, 2))
    a = np.asarray(flow.sample(pol, obs, w))
    want = _hand_euler(pol, obs, w)
    np.testing.assert_allclose(a, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(jax.jit(flow.sample)(pol, obs, w), want, rtol=1e-5, atol=1e-5)
    # the velocity net moves the chunk far from the noise: a sampler that skipped or repeated a step would not match
    unmoved = np.asarray(w) if cfg.action_loc is None else np.asarray(cfg.action_loc) + np.asarray(cfg.action_scale) * np.asarray(w)
    assert np.abs(want - unmoved).max() > 0.05
    np.testing.assert_array_equal(flow.sample(pol, obs, w), a)  # deterministic: no hidden randomness
    other_obs, other_w = np.asarray(flow.sample(pol, obs + 1.0, w)), np.asarray(flow.sample(pol, obs, -w))
    assert np.abs(other_obs - a).max() > 1e-3 and np.abs(other_w - a).max() > 1e-3
    np.testing.assert_allclose(other_obs, _hand_euler(pol, obs + 1.0, w), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(other_w, _hand_euler(pol, obs, -w), rtol=1e-5, atol=1e-5)


# --- BC training --------------------------------------------------------------------------------


def _linear_data(n, seed=0):
    rng = np.random.default_rng(seed)
    M = 0.5 * np.random.default_rng(99).standard_normal((3, 8)).astype(np.float32)
    obs = rng.standard_normal((n, 3)).astype(np.float32)
    return obs, (obs @ M).reshape(n, 4, 2)


def test_bc_learns_linear_mapping():
    cfg = flow.FlowPolicyConfig(obs_dim=3, action_dim=2, H=4, hidden=64, depth=2, context_dim=32)
    obs, chunks = _linear_data(2048)
    pol, hist = flow.train_bc(cfg, obs, chunks, seed=0, epochs=40, lr=3e-3, progress=False)
    assert len(hist) == 40 and hist[-1] < 0.2 * hist[0], hist
    ot, ct = _linear_data(256, seed=1)
    ws = jax.random.normal(jax.random.key(1), (256, 4, 2))
    s = jax.jit(jax.vmap(flow.sample, in_axes=(None, 0, 0)))(pol, ot, ws)
    assert float(jnp.mean((s - ct) ** 2)) < 0.05 * float(ct.var())


def test_bc_keeps_both_modes_of_a_bimodal_dataset():
    cfg = flow.FlowPolicyConfig(obs_dim=1, action_dim=2, H=4, hidden=64, depth=2, context_dim=16)
    rng = np.random.default_rng(0)
    sign = rng.choice([-1.0, 1.0], 2048).astype(np.float32)
    chunks = np.broadcast_to(sign[:, None, None], (2048, 4, 2))
    obs = np.zeros((2048, 1))
    pol, hist = flow.train_bc(cfg, obs, chunks, seed=0, epochs=40, lr=3e-3, progress=False)
    assert hist[-1] < 0.35 * hist[0], hist  # the floor is the irreducible bimodal variance
    ws = jax.random.normal(jax.random.key(2), (512, 4, 2))
    sampler = jax.jit(jax.vmap(flow.sample, in_axes=(None, 0, 0)))
    s = np.asarray(sampler(pol, np.zeros((512, 1)), ws))
    to_mode = np.minimum(((s - 1) ** 2).mean((1, 2)), ((s + 1) ** 2).mean((1, 2)))  # per sample
    assert np.median(to_mode) < 0.05
    frac_pos = (s.mean((1, 2)) > 0).mean()
    assert 0.3 < frac_pos < 0.7, frac_pos  # no mode collapse, no averaging to 0


def test_action_prediction_lands_on_chunks_wider_than_the_expert():
    """A 16-wide expert, 64-value chunks that lie on a 3-dim set: predicting the velocity leaves
    most of the sampler's noise in the chunk, predicting the clean chunk does not."""
    M = 0.5 * np.random.default_rng(99).standard_normal((3, 64)).astype(np.float32)

    def data(n, seed):
        o = np.random.default_rng(seed).standard_normal((n, 3)).astype(np.float32)
        return o, (o @ M).reshape(n, 16, 4)

    (obs, chunks), (ot, ct) = data(2048, 0), data(256, 1)
    ws = jax.random.normal(jax.random.key(1), (256, 16, 4))
    err = {}
    for prediction in flow.PREDICTIONS:
        cfg = flow.FlowPolicyConfig(obs_dim=3, action_dim=4, H=16, hidden=16, depth=2, context_dim=8, prediction=prediction)
        pol, _ = flow.train_bc(cfg, obs, chunks, seed=0, epochs=30, lr=3e-3, progress=False)
        s = jax.jit(jax.vmap(flow.sample, in_axes=(None, 0, 0)))(pol, ot, ws)
        err[prediction] = float(jnp.mean((s - ct) ** 2)) / float(ct.var())
    assert err["action"] < 0.5 and err["velocity"] > 2 * err["action"], err
    with pytest.raises(ValueError, match="prediction"):
        flow.FlowPolicyConfig(obs_dim=3, action_dim=2, prediction="noise")


def test_action_prediction_velocity_is_the_chunk_minus_x_over_the_time_left():
    cfg = flow.FlowPolicyConfig(obs_dim=3, action_dim=2, H=4, hidden=32, depth=2, context_dim=16, prediction="action")
    pol = _policy(cfg)
    ctx, x = pol.encode(jnp.ones(3)), jax.random.normal(jax.random.key(0), (4, 2))
    clean = pol.expert(jnp.concatenate([ctx, x.reshape(-1), flow.time_features(0.3)])).reshape(4, 2)
    np.testing.assert_allclose(pol.velocity(ctx, x, 0.3), (clean - x) / 0.7, rtol=1e-5, atol=1e-6)
    # the last Euler step lands on the predicted chunk itself
    np.testing.assert_allclose(x + 0.1 * pol.velocity(ctx, x, 0.9),
                               pol.expert(jnp.concatenate([ctx, x.reshape(-1), flow.time_features(0.9)])).reshape(4, 2),
                               rtol=1e-4, atol=1e-5)


def test_train_bc_same_seed_same_params():
    obs, chunks = _linear_data(300)

    def run(seed):
        return flow.train_bc(CFG, obs, chunks, seed=seed, epochs=2, batch_size=64, progress=False)

    (a, ha), (b, hb), (c, _) = run(7), run(7), run(8)
    assert ha == hb
    for x, y in zip(_params(a), _params(b)):
        np.testing.assert_array_equal(x, y)
    assert any(not np.array_equal(x, y) for x, y in zip(_params(a), _params(c)))


def test_bc_lr_decay_shrinks_the_late_steps():
    """`lr_decay`: the same first step as the constant rate, then a cosine to 1%, so the last epoch
    moves the parameters much less than the constant rate's last epoch does."""
    obs, chunks = _linear_data(512)

    def last_epoch_move(decay):
        snaps = []
        flow.train_bc(CFG, obs, chunks, seed=0, epochs=4, batch_size=64, lr=1e-2, lr_decay=decay, progress=False,
                      on_epoch=lambda e, p: snaps.append(_params(p)))
        return sum(float(np.abs(x - y).sum()) for x, y in zip(snaps[-1], snaps[-2]))

    assert last_epoch_move(True) < 0.25 * last_epoch_move(False)


def test_bc_loss_leaves_padded_chunk_positions_out():
    """Positions marked invalid (past an episode's end) are no regression target: the loss is the
    mean squared error over the valid positions only, whatever the padding asks for there."""
    obs, chunks = _linear_data(8)
    mask = np.ones(chunks.shape[:2], bool)
    mask[::2, 2:] = False  # every other chunk runs past its episode's end after position 1
    pol, key = _policy(), jax.random.PRNGKey(3)
    key_w, key_tau = jax.random.split(key)
    w = jax.random.normal(key_w, chunks.shape)
    tau = jax.random.uniform(key_tau, chunks.shape[:1])
    x = (1 - tau[:, None, None]) * w + tau[:, None, None] * chunks
    err = np.mean((np.asarray(pol.velocity(pol.encode(jnp.asarray(obs)), x, tau)) - (chunks - np.asarray(w))) ** 2, -1)
    got = flow.bc_loss(pol, jnp.asarray(obs), jnp.asarray(chunks), key, jnp.asarray(mask))
    np.testing.assert_allclose(float(got), err[mask].mean(), rtol=1e-5)
    np.testing.assert_allclose(float(flow.bc_loss(pol, jnp.asarray(obs), jnp.asarray(chunks), key)), err.mean(), rtol=1e-5)
    _, losses = flow.train_bc(CFG, obs, chunks, mask=mask, seed=0, epochs=1, batch_size=8, progress=False)
    assert np.isfinite(losses[0])
    with pytest.raises(ValueError, match=r"mask has shape \(8, 3\)"):
        flow.train_bc(CFG, obs, chunks, mask=mask[:, :3], seed=0, epochs=1, progress=False)


def test_train_bc_shape_errors():
    obs, chunks = _linear_data(16)
    with pytest.raises(ValueError, match=r"chunks has shape \(16, 6, 2\) but FlowPolicyConfig.H=4"):
        flow.train_bc(CFG, obs, np.zeros((16, 6, 2)), seed=0, epochs=1, progress=False)
    with pytest.raises(ValueError, match="obs_dim=3"):
        flow.train_bc(CFG, obs[:, :2], chunks, seed=0, epochs=1, progress=False)
    with pytest.raises(ValueError, match="same N"):
        flow.train_bc(CFG, obs[:8], chunks, seed=0, epochs=1, progress=False)


# --- save / load ---------------------------------------------------------------------------------


def test_save_load_roundtrip_bitwise(tmp_path):
    pol = _policy(seed=3)
    path = tmp_path / "sub" / "base.msgpack"
    flow.save_policy(path, pol, {"epochs": 5, "level": "l/mjc_swimmer"})
    assert os.listdir(path.parent) == ["base.msgpack"]  # no temp file left behind
    loaded, meta = flow.load_policy(path)
    assert meta == {"epochs": 5, "level": "l/mjc_swimmer"}
    assert loaded.config == pol.config
    obs = jax.random.normal(jax.random.key(0), (8, 3))
    w = jax.random.normal(jax.random.key(1), (8, 4, 2))
    g = rtc.Guidance(target=jnp.ones((4, 2)), weights=rtc.prefix_weights(4, 1, 2), beta=5.0)
    f = jax.jit(jax.vmap(flow.sample, in_axes=(None, 0, 0, None)))
    np.testing.assert_array_equal(f(loaded, obs, w, g), f(pol, obs, w, g))
    for x, y in zip(_params(loaded), _params(pol)):
        np.testing.assert_array_equal(x, y)


def test_load_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.msgpack.*arli train-base"):
        flow.load_policy(tmp_path / "nope.msgpack")


def test_load_corrupted_or_foreign_or_mismatched(tmp_path):
    bad = tmp_path / "garbage.msgpack"
    bad.write_bytes(b"\x00\xffnot msgpack at all" * 3)
    with pytest.raises(ValueError, match="garbage.msgpack"):
        flow.load_policy(bad)
    foreign = tmp_path / "foreign.msgpack"
    foreign.write_bytes(flax.serialization.msgpack_serialize({"format": "orbax?", "params": {}}))
    with pytest.raises(ValueError, match="expected 'arli-flow-policy'"):
        flow.load_policy(foreign)
    path = tmp_path / "p.msgpack"
    flow.save_policy(path, _policy())
    payload = flax.serialization.msgpack_restore(path.read_bytes())
    payload["config"]["hidden"] = 48  # config no longer matches the stored parameters
    path.write_bytes(flax.serialization.msgpack_serialize(payload))
    with pytest.raises(ValueError, match="shapes"):
        flow.load_policy(path)
    payload["config"]["hidden"] = 32
    payload["config"]["depth"] = 3
    path.write_bytes(flax.serialization.msgpack_serialize(payload))
    with pytest.raises(ValueError, match="missing"):
        flow.load_policy(path)
    payload["config"]["depth"] = 2
    payload["version"] = 99
    path.write_bytes(flax.serialization.msgpack_serialize(payload))
    with pytest.raises(ValueError, match="version"):
        flow.load_policy(path)


def _pixel_data(n, seed=0, side=12):
    """A bright 2x2 square at a random place in a side x side grayscale image, plus 2 proprio
    features; the chunk's actions are the square's (row, col) in [0, 1] plus the proprio ones."""
    rng = np.random.default_rng(seed)
    rc = rng.integers(0, side - 1, size=(n, 2))
    img = np.zeros((n, side, side, 1), np.float32)
    for k, (r, c) in enumerate(rc):
        img[k, r:r + 2, c:c + 2, 0] = 1.0
    prop = rng.uniform(-1, 1, size=(n, 2)).astype(np.float32)
    obs = np.concatenate([img.reshape(n, -1), prop], axis=1)
    target = np.concatenate([rc / (side - 2), prop], axis=1).astype(np.float32)[:, None, :2] * np.ones((1, 4, 1))
    return obs, target.astype(np.float32)


def test_image_backbone_reads_pixels_learns_and_round_trips(tmp_path):
    """The CNN backbone: where the square is comes only from the pixels, so predicting it beats the
    best constant by far; the file keeps the image config and the parameters bit for bit."""
    side = 12
    cfg = flow.FlowPolicyConfig(obs_dim=side * side + 2, action_dim=2, H=4, hidden=64, depth=2, context_dim=32,
                                image_shape=(side, side, 1), cnn_filters=8, cnn_layers=2, cnn_features=32)
    obs, chunks = _pixel_data(2048)
    pol, hist = flow.train_bc(cfg, obs, chunks, seed=0, epochs=25, lr=3e-3, progress=False)
    ot, ct = _pixel_data(256, seed=1)
    ws = jnp.zeros((256, 4, 2))
    f = jax.jit(jax.vmap(flow.sample, in_axes=(None, 0, 0)))
    err = float(jnp.mean((f(pol, ot, ws) - ct) ** 2))
    assert err < 0.2 * float(ct.var()), (err, float(ct.var()), hist[::5])
    path = tmp_path / "pixels.msgpack"
    flow.save_policy(path, pol)
    loaded, _ = flow.load_policy(path)
    assert loaded.config == cfg and loaded.config.image_shape == (side, side, 1)
    np.testing.assert_array_equal(f(loaded, ot, ws), f(pol, ot, ws))
    with pytest.raises(ValueError, match="image_shape"):
        flow.FlowPolicyConfig(obs_dim=10, action_dim=2, image_shape=(4, 4, 1))


def test_action_affine_runs_the_flow_in_standardised_units():
    """With action_loc/action_scale the sampler returns loc + scale * (the identity flow's output),
    RTC's target is standardised the same way, and the BC loss sees (A - loc) / scale."""
    import dataclasses

    from flax import nnx

    from arli.policies import rtc

    base = flow.FlowPolicyConfig(obs_dim=3, action_dim=2, H=4, hidden=16, depth=1, context_dim=4)
    affine = dataclasses.replace(base, action_loc=(1.0, -2.0), action_scale=(0.5, 3.0))
    p0, p1 = flow.FlowPolicy(base, rngs=nnx.Rngs(0)), flow.FlowPolicy(affine, rngs=nnx.Rngs(0))
    obs, w = jnp.ones((3,)), jax.random.normal(jax.random.key(1), (4, 2))
    loc, scale = jnp.array([1.0, -2.0]), jnp.array([0.5, 3.0])
    np.testing.assert_allclose(flow.sample(p1, obs, w), loc + scale * flow.sample(p0, obs, w), rtol=1e-5, atol=1e-5)
    target = jax.random.normal(jax.random.key(2), (4, 2))
    g = lambda t: rtc.Guidance(target=t, weights=jnp.array([1.0, 1.0, 0.0, 0.0]), beta=5.0)  # noqa: E731
    np.testing.assert_allclose(flow.sample(p1, obs, w, g(loc + scale * target)),
                               loc + scale * flow.sample(p0, obs, w, g(target)), rtol=1e-4, atol=1e-4)
    chunk = jax.random.normal(jax.random.key(3), (5, 4, 2))
    k = jax.random.key(4)
    np.testing.assert_allclose(flow.bc_loss(p1, jnp.ones((5, 3)), loc + scale * chunk, k),
                               flow.bc_loss(p0, jnp.ones((5, 3)), chunk, k), rtol=1e-5)
    again = flow.FlowPolicyConfig.from_dict(affine.to_dict())
    assert again == affine
    with pytest.raises(ValueError, match="together"):
        dataclasses.replace(base, action_loc=(0.0, 0.0))
    with pytest.raises(ValueError, match="cnn_strided=5 exceeds cnn_layers=4"):
        dataclasses.replace(base, cnn_strided=5)
