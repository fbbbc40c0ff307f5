"""Observation-delayed environment view (s_{t-k}, a_{t-k:t}) and demonstrations through it."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from arli.envs.delayed import DelayedObs
from arli.envs.toy import ToyEnv
from arli.pretrain import demos, ppo
from conftest import TraceEnv


@pytest.mark.parametrize("k", [0, 1, 3])
def test_delayed_view_is_stale_state_plus_actions_in_flight(k):
    env = DelayedObs(TraceEnv(max_steps=20, action_dim=2), k)
    assert env.obs_dim == 1 + 2 * k
    s, obs = env.reset(jax.random.PRNGKey(0))
    hold = [-5.0, -5.0]
    np.testing.assert_array_equal(obs, [0.0] + hold * k)
    actions = [[float(t), -float(t)] for t in range(1, 9)]
    for t, a in enumerate(actions, start=1):
        s, obs, *_ = env.step(s, jnp.asarray(a), jax.random.PRNGKey(t))
        in_flight = ([hold] * k + actions[:t])[-k:] if k else []
        np.testing.assert_array_equal(obs, [max(t - k, 0)] + [x for a_ in in_flight for x in a_], err_msg=f"t={t}")
        np.testing.assert_array_equal(env.current_obs(s), [t])
    with pytest.raises(ValueError, match="k must be"):
        DelayedObs(TraceEnv(), -1)


def test_demonstrations_through_a_delayed_view_record_the_current_state():
    env = DelayedObs(ToyEnv(fall_steps=6), 2)
    expert = ppo.ActorCritic(env.obs_dim, env.action_dim, ppo.PPOConfig(hidden=8), rngs=nnx.Rngs(0))
    expert.actor.out.kernel[...] = jnp.ones_like(expert.actor.out.kernel[...])
    raw = demos.rollout_expert(env, expert, num_envs=4, num_steps=12, seed=0)
    assert raw["obs"].shape == (12, 4, ToyEnv().obs_dim)  # s_t, not the 6-dim delayed view
    # the first step of every episode sees s_0 with holds in flight: the label is the expert on that view
    view0 = jnp.concatenate([jnp.asarray(raw["obs"][0]), jnp.zeros((4, 2))], axis=1)
    np.testing.assert_allclose(raw["actions"][0], np.asarray(expert.mean_action(view0)), atol=1e-6)
