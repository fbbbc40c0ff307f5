"""Kinetix adapter, PPO expert and demonstration chunking (tier 1; the Kinetix PPO/demo runs are slow)."""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from arli.envs.kinetix import KinetixConfig, _load, available_levels, make_kinetix, resolve_level
from arli.envs.toy import ToyEnv
from arli.pretrain import demos, ppo

# the project's reference material: `../shared/reference` beside the repository, or ARLI_REFERENCE_DIR
REFERENCE_DIR = Path(os.environ.get("ARLI_REFERENCE_DIR") or Path(__file__).resolve().parents[1].parent / "shared" / "reference")
RTC_LEVELS = REFERENCE_DIR / "kinetix_levels_rtc"


@pytest.mark.parametrize("level", ["l/mjc_swimmer", "l/mjc_walker", "l/car_launch", "rtc:car_launch.json"])
def test_levels_load_with_protocol_shapes(level):
    if level.startswith("rtc:"):
        level = str(RTC_LEVELS / level[4:])
        if not os.path.exists(level):  # under CI this skip fails the run (tests/conftest.py)
            pytest.skip(f"RTC level copies not found at {RTC_LEVELS} (set ARLI_REFERENCE_DIR to the reference folder)")
    env = make_kinetix(KinetixConfig(level=level))
    assert (env.obs_dim, env.action_dim, env.max_steps) == (679, 6, 256)
    state, obs = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert obs.shape == (679,) and obs.dtype == jnp.float32
    out = jax.eval_shape(env.step, state, jnp.zeros(6), jax.random.PRNGKey(0))
    _, obs2, reward, done, info = out
    assert obs2.shape == (679,) and reward.shape == () and reward.dtype == jnp.float32
    assert done.dtype == jnp.bool_ and set(info) == {"success", "truncated"}
    assert env.hold_action(state).shape == (6,)
    assert hash(env) == hash(make_kinetix(KinetixConfig(level=level)))


def test_unknown_level_lists_available():
    with pytest.raises(ValueError, match="Unknown Kinetix level") as err:
        make_kinetix(KinetixConfig(level="l/no_such_level"))
    assert "l/mjc_swimmer" in str(err.value) and "l/car_launch" in str(err.value)
    assert "l/mjc_walker" in available_levels()
    with pytest.raises(ValueError):
        resolve_level("/tmp/definitely/missing.json")


def test_step_compiles_once_and_dense_reward():
    """One jitted step of the sparse and the dense env (+ the package's own dense reward): traced
    once over many steps although the package's state changes `last_distance`'s weak type."""
    sparse = make_kinetix(KinetixConfig())
    dense = make_kinetix(KinetixConfig(dense_reward=True))
    dense10 = make_kinetix(KinetixConfig(dense_reward=True, dense_scale=1.0))
    kenv, params, *_ = _load(resolve_level("l/mjc_swimmer"), 256)
    package_params = params.replace(dense_reward_scale=0.1)  # the level's own scale
    traces = []

    @jax.jit
    def step(state, action, key):
        traces.append(1)
        s, obs, r_sparse, done, info = sparse.step(state, action, key)
        _, _, r_dense, _, _ = dense.step(state, action, key)
        _, _, r_dense10, _, _ = dense10.step(state, action, key)
        _, _, r_package, _, _ = kenv.step_env(key, state, action, package_params)
        return s, obs, r_sparse, (r_dense, r_dense10), r_package, done, info

    state, obs = sparse.reset(jax.random.PRNGKey(0))
    rewards = []
    for i in range(6):
        action = jnp.array([1.0, -1.0, 0.5, 0.0, 0.0, 0.0]) * math.sin(i / 2 + 0.3)
        state, obs, rs, rd, rp, done, info = step(state, action, jax.random.PRNGKey(i))
        rewards.append((float(rs), float(rd[0]), float(rp), float(rd[1])))
        assert not bool(done) and not bool(info["success"]) and not bool(info["truncated"])
    # a time-out: the step that reaches max_steps ends the episode as truncated (same compiled step)
    state = state.replace(timestep=jnp.int32(sparse.max_steps - 1))
    _, _, _, _, _, done, info = step(state, jnp.zeros(6), jax.random.PRNGKey(9))
    assert bool(done) and bool(info["truncated"]) and not bool(info["success"])
    assert len(traces) == 1 and step._cache_size() == 1
    assert obs.shape == (679,) and bool(jnp.all(jnp.isfinite(obs)))
    rs, rd, rp, rd10 = map(np.array, zip(*rewards))
    assert np.all(rs == 0.0)  # sparse: no goal / hazard contact yet
    assert rd[0] == 0.0 and np.any(rd[1:] != 0.0)  # dense: skipped on the first step, then non-zero
    np.testing.assert_allclose(rd, rp, atol=1e-7)  # equals kinetix-env's own dense reward
    np.testing.assert_allclose(rd10, 10 * rd, rtol=1e-5, atol=1e-8)  # dense_scale 1.0 overrides the level's 0.1


# ---------------------------------------------------------------- PPO


def _tiny_ppo(**kw):
    base = dict(num_envs=8, num_steps=16, num_minibatches=2, update_epochs=1, total_timesteps=256)
    return ppo.PPOConfig(**(base | kw))


def test_ppo_toy_runs_and_saves(tmp_path):
    env = ToyEnv(fall_steps=8)
    cfg = _tiny_ppo(hidden=16)
    model, hist = ppo.train_ppo(env, cfg, seed=3, progress=False)
    assert hist["env_steps"] == [128, 256]
    for k in ("train/episode_return", "train/solve_rate", "train/steps_per_s", "train/value_loss"):
        assert len(hist[k]) == 2 and all(math.isfinite(v) for v in hist[k]), (k, hist[k])
    path = tmp_path / "expert.msgpack"
    ppo.save_expert(path, model, cfg, {"env": {"level": "toy"}})
    loaded, cfg2, meta = ppo.load_expert(path)
    obs = jnp.linspace(-1, 1, 12).reshape(3, 4)
    np.testing.assert_array_equal(loaded.mean_action(obs), model.mean_action(obs))
    np.testing.assert_array_equal(loaded.value(obs), model.value(obs))
    assert cfg2 == cfg and meta == {"env": {"level": "toy"}}


def test_ppo_interrupted_then_resumed_ends_as_uninterrupted(tmp_path):
    env, cfg = ToyEnv(fall_steps=8), _tiny_ppo(hidden=16, total_timesteps=640)
    ref, h_ref = ppo.train_ppo(env, cfg, seed=2, progress=False)
    rows = []

    def stop_after_three(row):
        rows.append(row)
        if len(rows) == 3:
            raise KeyboardInterrupt

    ckpt = tmp_path / "ppo.ckpt"
    with pytest.raises(KeyboardInterrupt):
        ppo.train_ppo(env, cfg, seed=2, progress=False, log_fn=stop_after_three, checkpoint_path=ckpt, checkpoint_every=2)
    rows.clear()
    model, h = ppo.train_ppo(env, cfg, seed=2, progress=False, log_fn=rows.append, checkpoint_path=ckpt, checkpoint_every=2)
    assert [r["iteration"] for r in rows] == list(range(5))  # saved rows replayed, then the rest
    assert h["train/policy_loss"] == h_ref["train/policy_loss"] and h["env_steps"] == h_ref["env_steps"]
    obs = jnp.linspace(-1, 1, 12).reshape(3, 4)
    np.testing.assert_array_equal(model.mean_action(obs), ref.mean_action(obs))
    with pytest.raises(ValueError, match="different config"):
        ppo.train_ppo(env, cfg, seed=3, progress=False, checkpoint_path=ckpt)


def test_ppo_starts_from_an_init_expert(tmp_path):
    env = ToyEnv(fall_steps=8)
    first, _ = ppo.train_ppo(env, _tiny_ppo(hidden=16), seed=0, progress=False)
    # with a zero learning rate the run keeps the init's parameters, not its own seed's
    still, _ = ppo.train_ppo(env, _tiny_ppo(hidden=16, lr=0.0), seed=1, progress=False, init=first)
    for a, b in zip(jax.tree_util.tree_leaves(nnx.state(first)), jax.tree_util.tree_leaves(nnx.state(still))):
        np.testing.assert_array_equal(a, b)
    fresh, _ = ppo.train_ppo(env, _tiny_ppo(hidden=16, lr=0.0), seed=1, progress=False)
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(nnx.state(first)),
                                                        jax.tree_util.tree_leaves(nnx.state(fresh))))
    with pytest.raises(ValueError, match="do not match"):
        ppo.train_ppo(env, _tiny_ppo(hidden=8), seed=0, progress=False, init=first)
    # a checkpoint made from one init is not resumed from another
    ckpt = tmp_path / "ppo.ckpt"
    ppo.train_ppo(env, _tiny_ppo(hidden=16, total_timesteps=384), seed=0, progress=False, init=first,
                  checkpoint_path=ckpt, checkpoint_every=1)
    with pytest.raises(ValueError, match="different config"):
        ppo.train_ppo(env, _tiny_ppo(hidden=16, total_timesteps=384), seed=0, progress=False, checkpoint_path=ckpt)


def test_gae_matches_loop():
    rng = np.random.default_rng(0)
    T, N = 7, 3
    r, v, nv = (rng.normal(size=(T, N)).astype(np.float32) for _ in range(3))
    done = rng.random((T, N)) < 0.3
    term = done & (rng.random((T, N)) < 0.5)
    adv, ret = ppo.gae(jnp.array(r), jnp.array(v), jnp.array(nv), jnp.array(term), jnp.array(done), 0.9, 0.8)
    want = np.zeros((T, N), np.float32)
    a = np.zeros(N, np.float32)
    for t in reversed(range(T)):
        delta = r[t] + 0.9 * nv[t] * (1 - term[t]) - v[t]
        a = delta + 0.9 * 0.8 * (1 - done[t]) * a
        want[t] = a
    np.testing.assert_allclose(adv, want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ret, want + v, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_ppo_same_seed_same_numbers():
    env, cfg = ToyEnv(fall_steps=8), _tiny_ppo(hidden=16)
    _, h1 = ppo.train_ppo(env, cfg, seed=5, progress=False)
    _, h2 = ppo.train_ppo(env, cfg, seed=5, progress=False)
    assert h1["train/policy_loss"] == h2["train/policy_loss"] and h1["train/value_loss"] == h2["train/value_loss"]


def _mlp_layers(net) -> list[tuple[jax.Array, jax.Array]]:
    return [(jnp.array(l.kernel[...]), jnp.array(l.bias[...])) for l in [*net.hidden_layers, net.out]]


def _mlp(layers, x):
    for W, b in layers[:-1]:
        x = jnp.tanh(x @ W + b)
    W, b = layers[-1]
    return x @ W + b


@pytest.mark.slow
def test_ppo_kinetix_tiny_run():
    """One PPO iteration on Kinetix (8 envs x 16 steps, two 8-step episodes each, ending on time-outs)
    against a hand computation: the rollout with the documented keys, the truncated episodes
    bootstrapped with V of the real last observation, GAE by a loop, the clipped PPO loss on the one
    minibatch, and Adam's first step from a fresh state, which is `-lr g / (|g| + eps)` of the
    gradient `g` after clipping its global norm to `max_grad_norm`. The clip is set so low that most
    of `g` lies below Adam's eps (1e-5): the step is then about linear in the gradient and shows the
    size of every loss term (the entropy bonus, the value coefficient, the clip), not only the sign
    of each gradient entry, which is all Adam's first step shows of gradients far above eps."""
    env = make_kinetix(KinetixConfig(dense_reward=True, max_steps=8))  # episodes end within the rollout
    # one iteration, one epoch, one minibatch; the gradient clipped to a global norm of 1e-3
    cfg = _tiny_ppo(num_minibatches=1, total_timesteps=128, max_grad_norm=1e-3)
    N, T, A = cfg.num_envs, cfg.num_steps, env.action_dim
    init = ppo.ActorCritic(env.obs_dim, A, cfg, rngs=nnx.Rngs(7))
    # a non-zero actor head (the default starts at zero), so that the policy gradient reaches every actor layer
    init.actor.out.kernel[...] = 0.05 * jax.random.normal(jax.random.key(1), init.actor.out.kernel[...].shape)
    init.log_std[...] = jnp.full((A,), -0.5)
    p0 = {"actor": _mlp_layers(init.actor), "critic": _mlp_layers(init.critic), "log_std": jnp.array(init.log_std[...])}
    model, hist = ppo.train_ppo(env, cfg, seed=0, progress=False, init=init)
    assert hist["env_steps"] == [128]
    for k, vals in hist.items():
        assert all(math.isfinite(v) for v in vals), (k, vals)

    # the rollout by hand: train_ppo's keys are PRNGKey(seed) folded with 1 (resets) and 2 (the
    # iteration's key, split into (next, action noise, env step, reset) every step)
    assert (env.action_low, env.action_high) == (-1.0, 1.0)
    step, reset = jax.jit(jax.vmap(env.step)), jax.jit(jax.vmap(env.reset))
    actor, critic = jax.jit(_mlp), jax.jit(lambda layers, x: _mlp(layers, x)[..., 0])
    root = jax.random.PRNGKey(0)
    state, obs = reset(jax.random.split(jax.random.fold_in(root, 1), N))
    rng = jax.random.fold_in(root, 2)
    std = np.exp(np.asarray(p0["log_std"]))
    rows, ep_ret, finished = [], np.zeros(N), []
    for t in range(T):
        rng, k_act, k_step, k_reset = jax.random.split(rng, 4)
        mean = np.asarray(actor(p0["actor"], obs))
        raw = mean + std * np.asarray(jax.random.normal(k_act, (N, A)))
        state, next_obs, reward, done, info = step(state, jnp.asarray(np.clip(raw, -1.0, 1.0), jnp.float32),
                                                   jax.random.split(k_step, N))
        reward, done = np.asarray(reward, np.float64), np.asarray(done)
        assert bool(np.all(done == (t % 8 == 7))) and bool(np.all(np.asarray(info["truncated"]) == done)), t
        rows.append(dict(obs=np.asarray(obs), raw=raw, value=np.asarray(critic(p0["critic"], obs)), reward=reward,
                         next_value=np.asarray(critic(p0["critic"], next_obs)), done=done))
        ep_ret += reward
        finished += list(ep_ret[done])
        ep_ret[done] = 0.0
        reset_state, reset_obs = reset(jax.random.split(k_reset, N))
        state = jax.tree_util.tree_map(lambda r, s: jnp.where(done.reshape((N,) + (1,) * (s.ndim - 1)), r, s),
                                       reset_state, state)
        obs = jnp.where(done[:, None], reset_obs, next_obs)
    # GAE; every episode ends on a time-out, which bootstraps (no terminal) but cuts the trace
    adv, a = np.zeros((T, N)), np.zeros(N)
    for t in reversed(range(T)):
        r = rows[t]
        a = r["reward"] + cfg.gamma * r["next_value"] - r["value"] + cfg.gamma * cfg.gae_lambda * (1 - r["done"]) * a
        adv[t] = a
    flat = lambda k: np.concatenate([r[k] for r in rows])
    ob, raw, v_old = flat("obs"), flat("raw"), flat("value")
    adv = adv.reshape(-1)
    ret = adv + v_old
    logp = lambda x, mu, ls: jnp.sum(-0.5 * ((x - mu) / jnp.exp(ls)) ** 2 - ls - 0.5 * np.log(2 * np.pi), -1)
    logp_old = logp(raw, actor(p0["actor"], ob), p0["log_std"])
    adv_n = (adv - adv.mean()) / (adv.std() + 1e-8)

    def loss(p):
        ratio = jnp.exp(logp(raw, _mlp(p["actor"], ob), p["log_std"]) - logp_old)
        pg = -jnp.mean(jnp.minimum(ratio * adv_n, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv_n))
        v = _mlp(p["critic"], ob)[:, 0]
        v_clip = v_old + jnp.clip(v - v_old, -cfg.clip, cfg.clip)
        v_loss = 0.5 * jnp.mean(jnp.maximum((v - ret) ** 2, (v_clip - ret) ** 2))
        entropy = jnp.sum(p["log_std"] + 0.5 * np.log(2 * np.pi * np.e))
        return pg + cfg.vf_coef * v_loss - cfg.ent_coef * entropy, (pg, v_loss, entropy)

    grads, (pg, v_loss, entropy) = jax.grad(loss, has_aux=True)(p0)
    gnorm = float(np.sqrt(sum(np.sum(np.square(g)) for g in jax.tree_util.tree_leaves(grads))))
    assert gnorm > cfg.max_grad_norm  # the clip is exercised
    scale = cfg.max_grad_norm / gnorm
    want = jax.tree_util.tree_map(lambda x, g: x - cfg.lr * (scale * g) / (np.abs(scale * g) + 1e-5), p0, grads)
    got = {"actor": _mlp_layers(model.actor), "critic": _mlp_layers(model.critic), "log_std": model.log_std[...]}
    leaves = lambda t: [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(t)]
    scaled = np.concatenate([np.abs(scale * np.asarray(g)).ravel() for g in jax.tree_util.tree_leaves(grads)])
    assert np.median(scaled) < 0.1 * 1e-5, np.median(scaled)  # most of the step is linear in the gradient
    # each parameter's step (up to lr), to within 0.1% of the largest step (float32 sums in another order)
    steps = [(g - x, w - x) for w, g, x in zip(leaves(want), leaves(got), leaves(p0))]
    tol = 1e-3 * max(np.abs(w).max() for _, w in steps)
    for path, (got_step, want_step) in zip(jax.tree_util.tree_leaves_with_path(want), steps):
        np.testing.assert_allclose(got_step, want_step, rtol=1e-2, atol=tol, err_msg=jax.tree_util.keystr(path[0]))
    for i, layer in enumerate(got["actor"]):  # the policy gradient reached every actor layer
        assert np.abs(np.asarray(layer[0]) - np.asarray(p0["actor"][i][0])).max() > 10 * tol, i
    # the iteration's statistics (taken before the update: ratio 1, so no clipping and no KL yet)
    assert hist["train/episodes"] == [2.0 * N] and len(finished) == 2 * N
    assert hist["train/episode_length"] == [8.0] and hist["train/solve_rate"] == [0.0]
    np.testing.assert_allclose(hist["train/episode_return"], [np.mean(finished)], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(hist["train/reward_per_step"], [flat("reward").mean()], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(hist["train/value_loss"], [float(v_loss)], rtol=1e-4)
    np.testing.assert_allclose(hist["train/entropy"], [float(entropy)], rtol=1e-5)
    np.testing.assert_allclose(hist["train/policy_loss"], [float(pg)], atol=1e-5)
    assert hist["train/approx_kl"] == [0.0] or abs(hist["train/approx_kl"][0]) < 1e-6
    assert hist["train/clip_frac"] == [0.0]
    np.testing.assert_allclose(hist["train/std"], [np.exp(np.asarray(got["log_std"])).mean()], rtol=1e-6)


def test_ppo_evaluate_matches_a_hand_rollout():
    """`ppo.evaluate`: one episode per env with the mean and with the sampled action, against the same
    episodes stepped by hand (toy: reward 1 on a catch, so the return is the solve rate). The toy
    episodes (8 steps) run inside a 12-step evaluation, whose steps after an episode's end must not
    count. Kept off Kinetix, where compiling its episode scan alone takes a minute."""

    @dataclasses.dataclass(frozen=True)
    class Longer:
        inner: ToyEnv = ToyEnv(fall_steps=8)
        max_steps: int = 12
        obs_dim: int = 4
        action_dim: int = 1

        def reset(self, key):
            return self.inner.reset(key)

        def step(self, state, action, key):  # past its landing the toy keeps stepping, and may "catch" again
            return self.inner.step(state, action, key)

    env, N = Longer(), 64
    expert = ppo.ActorCritic(env.obs_dim, env.action_dim, ppo.PPOConfig(hidden=8, init_log_std=-1.0), rngs=nnx.Rngs(2))
    expert.actor.out.kernel[...] = jax.random.normal(jax.random.key(3), expert.actor.out.kernel[...].shape)
    res = ppo.evaluate(env, expert, num_envs=N, seed=4)
    step, reset = jax.jit(jax.vmap(env.step)), jax.jit(jax.vmap(env.reset))
    want = {}
    for mode, key in zip(("", "_stochastic"), jax.random.split(jax.random.PRNGKey(4), 2)):  # evaluate's keys
        k0, key = jax.random.split(key)
        state, obs = reset(jax.random.split(k0, N))
        ret, solved, alive = np.zeros(N), np.zeros(N, bool), np.ones(N, bool)
        for k in jax.random.split(key, env.max_steps):
            ka, ks = jax.random.split(k)
            a = np.asarray(expert.actor(obs))
            if mode:
                a = a + np.exp(-1.0) * np.asarray(jax.random.normal(ka, a.shape))
            state, obs, r, done, info = step(state, jnp.asarray(np.clip(a, -1, 1), jnp.float32), jax.random.split(ks, N))
            ret += alive * np.asarray(r)
            solved |= alive & np.asarray(info["success"])
            alive &= ~np.asarray(done)
        assert not alive.any() and ret.max() <= 1.0  # every episode ended within the evaluation, once
        want |= {f"eval/return{mode}": ret.mean(), f"eval/solve_rate{mode}": solved.mean()}
    assert res["eval/episodes"] == N and set(res) == set(want) | {"eval/episodes"}
    for k, v in want.items():
        assert res[k] == pytest.approx(v, abs=1e-6), (k, res[k], v)
    assert 0 < want["eval/solve_rate"] < 1 and want["eval/solve_rate"] != want["eval/solve_rate_stochastic"], want


# ---------------------------------------------------------------- demonstrations


def _hand_example():
    """T=6, N=2. env 0: episodes [0..2] (success) and [3..5] (failure); env 1: [0..3] (success),
    then [4, 5] unfinished. The action at (t, n) is 10 n + t."""
    T, N = 6, 2
    done = np.zeros((T, N), bool)
    success = np.zeros((T, N), bool)
    done[2, 0] = success[2, 0] = True
    done[5, 0] = True
    done[3, 1] = success[3, 1] = True
    actions = (10 * np.arange(N)[None, :] + np.arange(T)[:, None]).astype(np.float32)[..., None]
    obs = np.stack([np.broadcast_to(np.arange(T)[:, None], (T, N)), np.broadcast_to(np.arange(N), (T, N))], -1)
    return {"obs": obs.astype(np.float32), "actions": actions, "done": done, "success": success}


@pytest.mark.parametrize(
    "pad, successful_only, want",
    [
        (True, False, {(0, 0): [0, 1, 2], (1, 0): [1, 2, -1], (2, 0): [2, -1, -1], (3, 0): [3, 4, 5],
                       (4, 0): [4, 5, -1], (5, 0): [5, -1, -1], (0, 1): [10, 11, 12], (1, 1): [11, 12, 13],
                       (2, 1): [12, 13, -1], (3, 1): [13, -1, -1]}),
        (False, False, {(0, 0): [0, 1, 2], (3, 0): [3, 4, 5], (0, 1): [10, 11, 12], (1, 1): [11, 12, 13]}),
        (True, True, {(0, 0): [0, 1, 2], (1, 0): [1, 2, -1], (2, 0): [2, -1, -1], (0, 1): [10, 11, 12],
                      (1, 1): [11, 12, 13], (2, 1): [12, 13, -1], (3, 1): [13, -1, -1]}),
        (False, True, {(0, 0): [0, 1, 2], (0, 1): [10, 11, 12], (1, 1): [11, 12, 13]}),
    ],
)
def test_chunks_hand_example(pad, successful_only, want):
    data = demos.build_dataset(_hand_example(), H=3, hold=np.array([-1.0]), pad=pad, successful_only=successful_only)
    got = {(int(o[0]), int(o[1])): a[:, 0].tolist() for o, a in zip(data["obs"], data["actions"])}
    assert got == want
    for o, a, m in zip(data["obs"], data["actions"], data["mask"]):
        np.testing.assert_array_equal(m, a[:, 0] != -1)
    # episodes are ids shared by the samples of one episode
    ep = {(int(o[0]), int(o[1])): e for o, e in zip(data["obs"], data["episode"])}
    if (0, 0) in ep and (2, 0) in ep:
        assert ep[(0, 0)] == ep[(2, 0)]
    if (0, 0) in ep and (3, 0) in ep:
        assert ep[(0, 0)] != ep[(3, 0)]


def test_collect_demos_labels_are_expert_actions(tmp_path):
    env = ToyEnv(fall_steps=6)
    from flax import nnx

    expert = ppo.ActorCritic(env.obs_dim, env.action_dim, ppo.PPOConfig(hidden=8), rngs=nnx.Rngs(0))
    expert.actor.out.kernel[...] = jnp.ones_like(expert.actor.out.kernel[...])  # a non-zero policy
    cfg = demos.DemoConfig(num_envs=8, num_steps=20, H=3, successful_only=False, pad=True)
    data, stats = demos.collect_demos(env, expert, cfg, seed=0)
    M = stats["dataset_size"]
    assert data["obs"].shape == (M, 4) and data["actions"].shape == (M, 3, 1) and data["mask"].shape == (M, 3)
    assert stats["episodes"] == 8 * 3  # toy episodes last 6 steps: 3 finish in each env's 20 steps
    assert M == 8 * 18  # every step of a finished episode starts a chunk; the unfinished tails do not
    kept, kept_stats = demos.collect_demos(env, expert, dataclasses.replace(cfg, successful_only=True), seed=0)
    assert kept_stats["dataset_size"] == 6 * stats["successes"]  # the successful episodes' steps only
    assert stats["expert_success_rate"] == stats["successes"] / stats["episodes"]
    labels = np.asarray(expert.mean_action(jnp.asarray(data["obs"])))
    np.testing.assert_allclose(data["actions"][:, 0], labels, atol=1e-6)
    path = tmp_path / "d" / "demos.npz"
    demos.save_demos(path, data, stats)
    data2, stats2 = demos.load_demos(path)
    assert stats2["dataset_size"] == M and set(data2) == set(data)
    np.testing.assert_array_equal(data2["actions"], data["actions"])
    assert [p.name for p in path.parent.iterdir()] == ["demos.npz"]  # no temp file left


@pytest.mark.slow
def test_collect_demos_kinetix_shapes():
    env = make_kinetix(KinetixConfig(max_steps=8, action_noise=0.1))
    from flax import nnx

    expert = ppo.ActorCritic(679, 6, ppo.PPOConfig(hidden=16), rngs=nnx.Rngs(0))
    cfg = demos.DemoConfig(num_envs=4, num_steps=16, H=4, successful_only=False)
    data, stats = demos.collect_demos(env, expert, cfg)
    assert data["obs"].shape == (stats["dataset_size"], 679) and data["actions"].shape[1:] == (4, 6)
    assert stats["episodes"] == 8 and stats["dataset_size"] == 4 * 16


def test_finetuning_env_takes_the_action_noise():
    from arli.config import ConfigError
    from arli.envs import registry

    env = registry.make_env("kinetix/l/mjc_swimmer", 0.1)
    assert env.config.action_noise == 0.1 and registry.make_env("kinetix/l/mjc_swimmer").config.action_noise == 0.0
    with pytest.raises(ConfigError, match="Kinetix levels"):
        registry.make_env("toy", 0.1)
    s, _ = env.reset(jax.random.PRNGKey(0))
    a = jnp.zeros(env.action_dim)
    o1 = env.step(s, a, jax.random.PRNGKey(1))[1]
    o2 = env.step(s, a, jax.random.PRNGKey(2))[1]
    o0 = registry.make_env("kinetix/l/mjc_swimmer").step(s, a, jax.random.PRNGKey(1))[1]
    assert not np.array_equal(np.asarray(o1), np.asarray(o2)) and not np.array_equal(np.asarray(o1), np.asarray(o0))


def test_finetuning_env_takes_the_dense_reward():
    """`env_dense_reward` reaches the level (its distance shaping on the reward, the same physics),
    and is refused where there is no shaping to add."""
    from arli import presets, train
    from arli.config import ConfigError
    from arli.envs import registry

    cfg = dataclasses.replace(presets.get_preset("cpu_kinetix"), env_dense_reward=True, reward="sum")
    env = train.setup(cfg)[0]
    plain = registry.make_env(cfg.env, cfg.env_action_noise)
    assert env.config.dense_reward and not plain.config.dense_reward
    s, _ = env.reset(jax.random.PRNGKey(0))
    a = jnp.full(env.action_dim, 0.5)
    s1, o1, r1 = env.step(s, a, jax.random.PRNGKey(1))[:3]
    _, o2, r2 = env.step(s1, a, jax.random.PRNGKey(1))[:3]
    _, p2, q2 = plain.step(s1, a, jax.random.PRNGKey(1))[:3]
    np.testing.assert_array_equal(np.asarray(o2), np.asarray(p2))
    assert float(q2) == 0.0 and float(r2) != 0.0
    with pytest.raises(ConfigError, match="Kinetix levels"):
        registry.make_env("toy", dense_reward=True)


@pytest.mark.parametrize("level", ["l/mjc_swimmer", "l/mjc_walker", "l/car_launch"])
def test_shipped_base_policies_match_their_levels(level):
    from arli import presets, train
    from arli.envs import registry

    env_name = f"kinetix/{level}"
    cfg = dataclasses.replace(presets.get_preset("cpu_kinetix"), env=env_name)
    policy, meta = train.load_base_policy(cfg, registry.make_env(env_name))
    assert meta["env"] == env_name and meta["bc_epochs"] == 5
    assert policy.config.num_steps == 5 and policy.config.H == 8
    assert 0 < len(meta["obs_varying_features"]) < policy.config.obs_dim  # for cpu_kinetix's rl_obs="varying"
    card = registry.base_policy_path(env_name).with_suffix(".md").read_text()
    assert card.startswith(f"# Base policy for {env_name}") and "| 4 |" in card
