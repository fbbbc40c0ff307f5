"""The noise-steering oracle: an explicit decision noise, and a search that beats the base policy."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from arli import mdp, schedule
from arli.agents.dsrl import NoiseConfig
from arli.config import Timing
from arli.drivers import simulate as sim
from arli.envs import registry
from arli.envs.toy import ToyEnv
from arli.experiments import ceiling
from arli.policies import flow

TIMING = Timing(H=8, e=4, d=4, d_rl=1)


def test_a_given_noise_is_the_decision_the_act_mode_would_draw():
    env = ToyEnv()
    spec = mdp.RolloutSpec(timing=TIMING, rl_state="naive", noise=NoiseConfig("repeated"))
    policy, _ = flow.load_policy(registry.base_policy_path("toy"))
    carry = sim.init_carry(env, spec, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(7)
    n_pro = len(schedule.cycle_plan(TIMING, first=True).prologue)
    _, k_w, _, _ = mdp.cycle_keys(key, n_pro, TIMING.cycle_length)
    w = mdp.choose_w(spec, None, "warmup", None, env.action_dim, k_w)
    drawn = sim.run_cycle(env, spec, policy, None, "warmup", carry, key, auto_reset=False, starting=True)
    given = sim.run_cycle(env, spec, policy, None, "warmup", carry, key, auto_reset=False, starting=True, w=w)
    jax.tree_util.tree_map(np.testing.assert_array_equal, drawn, given)
    other = sim.run_cycle(env, spec, policy, None, "warmup", carry, key, auto_reset=False, starting=True, w=-w)
    assert not np.allclose(other[1]["actions"], drawn[1]["actions"])
    assert float(drawn[3]["reward"]) == 0.0  # the summed env reward: no catch in a first cycle


def test_search_over_noises_lifts_the_base_policy_and_one_candidate_is_the_base():
    env = ToyEnv()
    spec = mdp.RolloutSpec(timing=TIMING, rl_state="naive", noise=NoiseConfig("repeated"))
    policy, _ = flow.load_policy(registry.base_policy_path("toy"))
    n = 64

    def success(k: int) -> float:
        cfg = ceiling.OracleConfig(candidates=k, horizon=schedule.episode_cycles(TIMING, env.max_steps))
        fn = jax.jit(lambda p, key: ceiling.evaluate(env, spec, p, cfg, key, n))
        return float(np.mean(fn(policy, jax.random.PRNGKey(3))))

    base = float(jax.jit(lambda p, key: sim.evaluate(env, spec, p, None, "warmup", key, n))(policy, jax.random.PRNGKey(3)))
    one, many = success(1), success(16)
    assert abs(one - base) < 0.2, (one, base)  # the same distribution of noise, other draws
    assert many > one + 0.15, (many, one)


def test_oracle_config_rejects_an_empty_search():
    with pytest.raises(ValueError, match="candidates >= 1"):
        ceiling.OracleConfig(candidates=0)
