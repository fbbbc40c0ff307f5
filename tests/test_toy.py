"""The toy catching task and its base-policy pipeline."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from arli.envs.toy import ToyEnv, ToyState, _reflect
from arli.pretrain.demos import build_dataset


def test_landing_ends_episode_with_success_inside_radius():
    env = ToyEnv(gust_prob=0.0)
    s = ToyState(jnp.float32(0.3), jnp.float32(0.35), jnp.float32(0.0), jnp.int32(env.fall_steps - 1))
    _, obs, r, done, info = env.step(s, jnp.zeros(1), jax.random.PRNGKey(0))
    assert bool(done) and bool(info["success"]) and float(r) == 1.0 and not bool(info["truncated"])
    s = s.replace(ball_x=jnp.float32(0.6))
    _, _, r, done, info = env.step(s, jnp.zeros(1), jax.random.PRNGKey(0))
    assert bool(done) and not bool(info["success"]) and float(r) == 0.0


def test_paddle_moves_at_speed_and_ball_bounces():
    env = ToyEnv(gust_prob=0.0)
    s = ToyState(jnp.float32(0.0), jnp.float32(0.99), jnp.float32(env.gust), jnp.int32(0))
    s2, obs, _, done, _ = env.step(s, jnp.ones(1) * 2.0, jax.random.PRNGKey(0))  # action clipped to 1
    np.testing.assert_allclose(float(s2.paddle), env.paddle_speed, rtol=1e-6)
    np.testing.assert_allclose(float(s2.ball_vx), -env.gust, rtol=1e-6)
    assert float(s2.ball_x) == 1.0 and not bool(done)
    np.testing.assert_allclose(np.asarray(obs), [env.paddle_speed, 1.0, 1 - 1 / env.fall_steps, -1.0], rtol=1e-6)


def test_reflect_folds_into_range():
    np.testing.assert_allclose(np.asarray(_reflect(jnp.array([0.5, 1.5, -1.5, 3.5]))), [0.5, 0.5, -0.5, -0.5], atol=1e-6)


def test_expert_catches_without_latency():
    env = ToyEnv()
    from arli.pretrain.toy import toy_demonstrations

    _, _, dones, success = toy_demonstrations(env, seed=0, num_envs=64, episodes=2)
    assert dones.sum() == 128 and success > 0.85


def test_toy_demonstrations_are_cut_by_the_shared_chunker():
    T, N, H = 6, 1, 3
    actions = np.arange(T, dtype=np.float32).reshape(T, N, 1)
    dones = np.zeros((T, N), bool)
    dones[3] = True  # episode 1: steps 0..3, episode 2: steps 4..5 (unfinished)
    traj = {"obs": actions.copy(), "actions": actions, "done": dones, "success": dones}
    data = build_dataset(traj, H, np.array([-1.0], np.float32), pad=True, successful_only=False)
    chunks = {float(x[0]): (y[:, 0].tolist(), m.tolist()) for x, y, m in zip(data["obs"], data["actions"], data["mask"])}
    assert chunks[0.0] == ([0, 1, 2], [True] * 3) and chunks[2.0] == ([2, 3, -1], [True, True, False])
    assert chunks[3.0] == ([3, -1, -1], [True, False, False])
    assert 4.0 not in chunks  # the rollout ends before episode 2 does: its windows are unknown
    data = build_dataset(traj, H, np.array([-1.0], np.float32), pad=False, successful_only=False)
    assert sorted(float(x[0]) for x in data["obs"]) == [0.0, 1.0]