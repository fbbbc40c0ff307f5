"""Residual RL baseline: executed action = base + a_res, critic scores the executed action."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arli import presets, train
from arli.agents import residual, sac
from arli.agents.dsrl import NoiseConfig
from arli.config import Timing
from arli.data import replay
from arli import mdp
from arli.drivers import simulate as sim
from conftest import TraceEnv, identity_policy


def test_residual_cycle_executes_base_plus_residual():
    env = TraceEnv(max_steps=30, action_dim=2)
    spec = mdp.RolloutSpec(timing=Timing(8, 4, 4, 1), noise=NoiseConfig("full"), residual=True, gamma=0.99)
    policy = identity_policy(1, 2, 8)
    cfg = dataclasses.replace(residual.PAPER_KINETIX_RESIDUAL_SAC, hidden=8, depth=1, num_critics=2)
    agent = sac.create(jax.random.PRNGKey(0), cfg, spec.rl_state_dim(1, 2), spec.w_dim(2))
    carry = sim.init_carry(env, spec, jax.random.PRNGKey(1))
    cyc = jax.jit(lambda p, a, c, k: sim.run_cycle(env, spec, p, a, "warmup", c, k))
    carry, trans, valid, _ = cyc(policy, agent, carry, jax.random.PRNGKey(2))
    carry, trans, valid, _ = cyc(policy, agent, carry, jax.random.PRNGKey(3))
    assert trans["obs"].shape == (4, 3) and valid.shape == (4,) and bool(valid.all())
    log = np.asarray(carry.env_state.log)
    # steps 7..10 of cycle 1: executed = base action (obs[1:]) + a_res
    executed = np.asarray(trans["obs"][:, 1:] + trans["actions"])
    np.testing.assert_allclose(log[7:11], executed, rtol=1e-6)
    assert np.abs(np.asarray(trans["actions"])).max() <= 0.1
    np.testing.assert_array_equal(np.asarray(trans["next_obs"][:-1]), np.asarray(trans["obs"][1:]))
    np.testing.assert_allclose(np.asarray(trans["discounts"]), 0.99)


def test_executed_critic_depends_only_on_the_sum():
    cfg = dataclasses.replace(residual.PAPER_KINETIX_RESIDUAL_SAC, hidden=8, depth=1, num_critics=2)
    agent = sac.create(jax.random.PRNGKey(0), cfg, 5, 2)
    s = jnp.ones((1, 3))
    q1 = agent.critic(jnp.concatenate([s, jnp.array([[0.3, -0.2]])], -1), jnp.array([[0.1, 0.1]]))
    q2 = agent.critic(jnp.concatenate([s, jnp.array([[0.2, -0.3]])], -1), jnp.array([[0.2, 0.2]]))
    np.testing.assert_allclose(np.asarray(q1), np.asarray(q2), rtol=1e-5)


def test_bounded_residual_refuses_an_unreachable_target_entropy():
    """SAC's default target entropy -A/2 = -3 lies above 6 ln(0.2) = -9.66, the most any
    distribution on [-0.1, 0.1]^6 can have: a learned temperature would grow without bound."""
    gaussian = dataclasses.replace(residual.PAPER_KINETIX_RESIDUAL_SAC, actor="gaussian", hidden=8, depth=1, num_critics=2)
    with pytest.raises(ValueError, match=r"target entropy -3.00 is out of reach.*-9.66"):
        sac.create(jax.random.PRNGKey(0), gaussian, 12, 6)
    sac.create(jax.random.PRNGKey(0), dataclasses.replace(gaussian, target_entropy=-12.0), 12, 6)  # reachable
    assert residual.PAPER_KINETIX_RESIDUAL_SAC.actor == "deterministic"


def _bandit_buffer(n=4096, obs_dim=3, act_dim=2, seed=0):
    """One-step residual bandit: obs = (s, a_base), r = -100 ||a_base + a_res - g(s)||^2, terminal.
    The best residual g(s) - a_base lies inside [-0.1, 0.1]."""
    k = jax.random.split(jax.random.key(seed), 3)
    s = jax.random.normal(k[0], (n, obs_dim))
    goal = lambda s: 0.3 * jnp.tanh(s[:, :act_dim])
    base = goal(s) + jax.random.uniform(k[1], (n, act_dim), minval=-0.08, maxval=0.08)
    a_res = jax.random.uniform(k[2], (n, act_dim), minval=-0.1, maxval=0.1)
    obs = jnp.concatenate([s, base], -1)
    data = {"obs": obs, "actions": a_res, "rewards": -100.0 * jnp.sum(jnp.square(base + a_res - goal(s)), -1),
            "masks": jnp.zeros((n,)), "discounts": jnp.full((n,), 0.99), "next_obs": obs}
    buf = replay.add(replay.create(jax.tree_util.tree_map(lambda x: x[0], data), n), data)
    return buf, obs, goal(s) - base


def test_deterministic_residual_actor_learns_the_correction():
    """ResFiT's actor (TD3-style, fixed exploration noise, no temperature) moves from its zero start
    to the residual that the critic of the executed action prefers, inside the +-b_w support."""
    buf, obs, best = _bandit_buffer()
    cfg = dataclasses.replace(residual.PAPER_KINETIX_RESIDUAL_SAC, hidden=64, depth=2, num_critics=2,
                              actor_lr=1e-3, critic_lr=1e-3, batch_size=128)
    agent = sac.create(jax.random.key(1), cfg, obs.shape[1], 2)
    mean = lambda ag: sac.sample_actions(ag, obs[:512], jax.random.key(0), deterministic=True)
    err = lambda ag: float(jnp.mean(jnp.sum(jnp.square(mean(ag) - best[:512]), -1)))
    assert float(jnp.abs(mean(agent)).max()) == 0.0  # the last layer starts at zero
    before = err(agent)
    agent, metrics = sac.update_from_buffer(agent, buf, jax.random.key(2), num_steps=1500)
    after = err(agent)
    assert after < 0.3 * before, (before, after)
    assert float(metrics["actor/temperature"]) == 1.0  # no temperature is learned
    explored = sac.sample_actions(agent, obs[:512], jax.random.key(3))
    assert float(jnp.abs(explored).max()) <= 0.1 + 1e-6
    noise = explored - mean(agent)
    assert 0.02 < float(noise.std()) < 0.06  # the fixed exploration std 0.05, clipped at +-b_w


@pytest.mark.slow
def test_residual_method_trains(tmp_path):
    """Residual RL over many cycles of the toy task: per-step transitions fill the buffer, the
    actor leaves its zero start, the temperature stays put, and every executed edit is bounded."""
    cfg = dataclasses.replace(
        presets.get_preset("debug_toy"), method="residual",
        residual_sac=dataclasses.replace(residual.PAPER_KINETIX_RESIDUAL_SAC, hidden=16, depth=1, num_critics=2, utd=0.5,
                                         batch_size=32, actor_lr=1e-3),
    )
    out = train.finetune(cfg, tmp_path / "res", progress=False)
    assert out["method"] == "residual"
    rows = [__import__("json").loads(line) for line in (tmp_path / "res" / "metrics.jsonl").read_text().splitlines()]
    # debug_toy: 2 envs x e = 4 per-step transitions a cycle, half a gradient step each
    assert out["updates"] == rows[-1]["iteration"] * 4 > 0
    trained = [r for r in rows if "actor/loss" in r]
    assert trained and all(v == 1.0 for r in trained for v in r["actor/temperature"])  # one value per seed
    assert all(v == 0.0 for r in trained for v in r["actor/entropy"])
    assert any(v > 0 for r in trained for v in r["actor/grad_norm"])

    # one transition per executed step after an episode's first decision (its prologue's held steps
    # have no edit): counted from the schedule and the toy's fixed episode length, per environment
    from arli import loop, schedule
    from arli.envs.toy import ToyEnv

    T, n_envs, b_w = cfg.timing, cfg.num_envs, cfg.residual_sac.b_w
    prologue, L, episode = schedule.decision_step(T, 0), T.cycle_length, ToyEnv().fall_steps
    cycles = math.ceil(cfg.warmup_transitions / (n_envs * L)) + rows[-1]["iteration"]  # warm-up, then one per iteration
    steps = transitions = t = 0
    for _ in range(cycles):
        if t == 0:
            t, steps = prologue, steps + prologue
        k = min(L, episode - t)
        t, steps, transitions = t + k, steps + k, transitions + k
        t = 0 if t == episode else t
    assert rows[-1]["env_steps"] == [n_envs * steps] and rows[-1]["train/transitions"] == [n_envs * transitions]
    env, spec, _ = train.setup(cfg)
    template = jax.vmap(lambda s: loop.init_state(cfg, env, spec, s))(np.asarray(cfg.seeds))
    ts, _ = train.load_run_state(tmp_path / "res", cfg, template)
    n = int(ts.buffer.size[0])
    assert n == n_envs * transitions < cfg.buffer_capacity
    # every edit the buffer holds (the warm-up's and pi_rl's, exploration noise included) is within +-b_w
    edits = np.asarray(ts.buffer.data["actions"][0, :n])
    assert edits.shape == (n, env.action_dim) and np.abs(edits).max() <= b_w + 1e-6
    assert np.abs(edits).max() > 0.5 * b_w and (np.abs(edits[-n_envs * L:]) > 0).any()
