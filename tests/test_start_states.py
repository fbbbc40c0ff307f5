"""Resets from a pool of start states, and random shooting for open-loop solutions."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arli.envs.kinetix import KinetixConfig, make_kinetix
from arli.envs.start_states import StartStates
from arli.envs.toy import ToyEnv
from arli.pretrain import search

# Found by `search.shoot` on l/car_launch: 16 pieces of 16 steps for the wheel motor (binding 0)
# and the arm motor (binding 1); it reaches the goal on step 66.
CAR_LAUNCH_WHEELS = [-1, 1, 0, 0, 1, 1, -1, -1, 0, -1, -1, -1, -1, 1, 0, 1]
CAR_LAUNCH_ARM = [0, 0, -1, -1, 0, 1, -1, -1, -1, 0, 1, 1, 0, -1, 0, 1]


def _toy_pool(env, n=5):
    actions = jnp.ones((1, env.max_steps, 1))
    return search.trajectory_states(env, np.asarray(actions), np.array([n]))


def test_pool_resets_follow_prob():
    env = ToyEnv()
    states, obs = _toy_pool(env)
    np.testing.assert_array_equal(np.asarray(states.t), np.arange(5))
    keys = jax.random.split(jax.random.PRNGKey(0), 2000)
    always = jax.vmap(StartStates(env, states, obs, 1.0).reset)(keys)
    assert set(np.asarray(always[0].t).tolist()) == set(range(5))
    # obs and state come from the same pool entry
    np.testing.assert_array_equal(np.asarray(always[1]), np.asarray(obs)[np.asarray(always[0].t)])
    never = jax.vmap(StartStates(env, states, obs, 0.0).reset)(keys)
    plain = jax.vmap(env.reset)(jax.vmap(lambda k: jax.random.split(k, 3)[0])(keys))
    jax.tree_util.tree_map(np.testing.assert_array_equal, never, plain)
    half = jax.vmap(StartStates(env, states, obs, 0.5).reset)(keys)
    from_pool = np.mean(np.asarray(half[0].paddle) == np.asarray(states.paddle)[np.asarray(half[0].t)])
    assert 0.45 < from_pool < 0.62  # pool t=0 entries can also coincide with no plain reset


def test_pool_is_validated():
    env = ToyEnv()
    states, obs = _toy_pool(env)
    with pytest.raises(ValueError, match="prob"):
        StartStates(env, states, obs, 1.5)
    with pytest.raises(ValueError, match="observations have shape"):
        StartStates(env, states, obs[:, :2], 0.5)
    with pytest.raises(ValueError, match="leading axis"):
        StartStates(env, jax.tree_util.tree_map(lambda x: x[:3], states), obs, 0.5)


def test_shoot_finds_verified_solutions_on_toy():
    env = ToyEnv()
    actions, lengths, stats = search.shoot(env, seed=3, num_solutions=4, batch=64, segments=40, max_batches=4, log=lambda s: None)
    assert actions.shape == (4, env.max_steps, 1) and stats["solutions"] == 4
    assert stats["tried"] % 64 == 0 and 0 < stats["solve_fraction"] <= 1
    assert set(np.unique(actions).tolist()) <= {-1.0, 0.0, 1.0}  # segments = max_steps: one piece per step
    # each solution re-verified without the search's code: the env replayed step by step from the
    # level's start (noise-free keys, as the search rolls), the paddle followed by hand, and success
    # judged from the state itself: the paddle within the catch radius of the ball when it lands
    step = jax.jit(env.step)
    for i, (a, n) in enumerate(zip(actions, lengths)):
        state, _ = env.reset(jax.random.PRNGKey(0))
        paddle = float(state.paddle)
        for t in range(env.max_steps):
            state, _, r, done, info = step(state, jnp.asarray(a[t]), jax.random.PRNGKey(0))
            paddle = min(1.0, max(-1.0, paddle + env.paddle_speed * float(a[t, 0])))
            assert float(state.paddle) == pytest.approx(paddle, abs=1e-5), (i, t)
            if bool(done):
                break
        assert bool(done) and t + 1 == n == env.fall_steps, (i, t, n)  # toy episodes end when the ball lands
        assert abs(paddle - float(state.ball_x)) < env.catch_radius, (i, paddle, float(state.ball_x))
        assert bool(info["success"]) and float(r) == 1.0, i
    again = search.shoot(env, seed=3, num_solutions=4, batch=64, segments=40, max_batches=4, log=lambda s: None)
    np.testing.assert_array_equal(again[0], actions)


def test_car_launch_sequence_solves_and_replays():
    env = make_kinetix(KinetixConfig(level="l/car_launch"))
    a = np.zeros((env.max_steps, env.action_dim), np.float32)
    a[:, 0] = np.repeat(CAR_LAUNCH_WHEELS, 16)
    a[:, 1] = np.repeat(CAR_LAUNCH_ARM, 16)
    falls = a.copy()
    falls[:, :2] = [-1.0, 0.0]  # full speed ahead, arm still: the car drops into the gap
    solved, end, failed = jax.jit(jax.vmap(lambda x: search._outcomes(env, x)))(np.stack([a, falls, np.zeros_like(a)]))
    assert bool(solved[0]) and int(end[0]) == 66 and not bool(failed[0])
    assert bool(failed[1]) and not bool(solved[1])
    assert not bool(solved[2]) and not bool(failed[2])  # standing still: a time-out
    states, obs = search.trajectory_states(env, a[None], np.array([66]))
    np.testing.assert_array_equal(np.asarray(states.timestep), np.arange(66))
    np.testing.assert_array_equal(np.asarray(obs[0]), np.asarray(env.reset(jax.random.PRNGKey(0))[1]))
    # the pool's last state is one step before the goal
    last = jax.tree_util.tree_map(lambda x: x[-1], states)
    *_, done, info = env.step(last, jnp.asarray(a[65]), jax.random.PRNGKey(0))
    assert bool(done) and bool(info["success"])
