"""Residual RL baseline: executed action = base + a_res, critic scores the executed action."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from arli import presets, train
from arli.agents import residual, sac
from arli.agents.dsrl import NoiseConfig
from arli.config import Timing
from arli.rollout import simulate as sim
from conftest import TraceEnv, identity_policy


def test_residual_cycle_executes_base_plus_residual():
    env = TraceEnv(max_steps=30, action_dim=2)
    spec = sim.RolloutSpec(timing=Timing(8, 4, 4, 1), noise=NoiseConfig("full"), residual=True, gamma=0.99)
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


def test_residual_method_trains(tmp_path):
    cfg = dataclasses.replace(
        presets.get_preset("debug_toy"), method="residual",
        residual_sac=dataclasses.replace(residual.PAPER_KINETIX_RESIDUAL_SAC, hidden=16, depth=1, num_critics=2, utd=1, batch_size=32),
    )
    out = train.finetune(cfg, tmp_path / "res", progress=False)
    assert out["method"] == "residual" and 0.0 <= out["final_success"][0] <= 1.0
