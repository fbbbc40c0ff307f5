"""`toy`: a cheap pure-JAX catching task in which inference latency matters as on a robot.

A ball falls from the top of a 1-D world in `fall_steps` steps; a paddle (velocity control,
`action_dim = 1`, speed `paddle_speed` per step at |a| = 1) must be under it when it lands.
Wind gusts re-draw the ball's horizontal velocity at random steps, so events that happen while a
chunk is being computed change which chunk is right; the paddle moves while inference runs, so the
committed (intermediate) actions decide where the paddle is when the new chunk starts. Success:
|paddle - ball| < `catch_radius` at landing; a miss is a terminal failure. Observation `[paddle_x, ball_x, ball_y, ball_vx/gust]`.

`expert_action` is a scripted demonstrator (aims at the landing point predicted from the current
wind, with Gaussian demonstration noise); a BC flow policy trained on its chunks succeeds only
partly, and less the larger the delay.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ToyState:
    paddle: jax.Array  # []
    ball_x: jax.Array  # []
    ball_vx: jax.Array  # []
    t: jax.Array  # [] int32


@dataclasses.dataclass(frozen=True)
class ToyEnv:
    """The `toy` catching task (see module docstring)."""

    fall_steps: int = 40
    """Steps until the ball lands (the episode length)."""
    paddle_speed: float = 0.08
    """Paddle displacement per step at |action| = 1."""
    gust: float = 0.03
    """Magnitude of the ball's horizontal velocity after a gust (it is -gust, 0 or +gust)."""
    gust_prob: float = 0.15
    """Probability per step that a gust re-draws the horizontal velocity."""
    catch_radius: float = 0.1
    """Success when |paddle - ball| is below this at landing."""
    obs_dim: int = 4
    action_dim: int = 1

    @property
    def max_steps(self) -> int:
        return self.fall_steps

    def _obs(self, s: ToyState) -> jax.Array:
        ball_y = 1.0 - s.t / self.fall_steps
        return jnp.stack([s.paddle, s.ball_x, ball_y, s.ball_vx / self.gust]).astype(jnp.float32)

    def reset(self, key: jax.Array) -> tuple[ToyState, jax.Array]:
        """Random paddle and ball positions and wind."""
        kp, kb, kv = jax.random.split(key, 3)
        s = ToyState(
            paddle=jax.random.uniform(kp, (), minval=-0.5, maxval=0.5),
            ball_x=jax.random.uniform(kb, (), minval=-0.8, maxval=0.8),
            ball_vx=self.gust * jax.random.randint(kv, (), -1, 2).astype(jnp.float32),
            t=jnp.zeros((), jnp.int32),
        )
        return s, self._obs(s)

    def step(self, s: ToyState, action: jax.Array, key: jax.Array):
        """Move the paddle, blow the ball, land at `fall_steps`."""
        kg, kv = jax.random.split(key)
        a = jnp.clip(action[0], -1.0, 1.0)
        paddle = jnp.clip(s.paddle + self.paddle_speed * a, -1.0, 1.0)
        new_vx = self.gust * jax.random.randint(kv, (), -1, 2).astype(jnp.float32)
        vx = jnp.where(jax.random.uniform(kg) < self.gust_prob, new_vx, s.ball_vx)
        x = s.ball_x + vx
        vx = jnp.where(jnp.abs(x) > 1.0, -vx, vx)  # bounce off the walls
        x = jnp.clip(x, -1.0, 1.0)
        t = s.t + 1
        s = ToyState(paddle=paddle, ball_x=x, ball_vx=vx, t=t)
        landed = t >= self.fall_steps
        success = landed & (jnp.abs(paddle - x) < self.catch_radius)
        reward = success.astype(jnp.float32)
        info = {"success": success, "truncated": jnp.zeros((), bool)}  # landing ends the task
        return s, self._obs(s), reward, landed, info

    def hold_action(self, s: ToyState) -> jax.Array:
        """Velocity control: holding is zero velocity."""
        return jnp.zeros((self.action_dim,), jnp.float32)

    def expert_action(self, obs: jax.Array, key: jax.Array, noise: float = 0.3) -> jax.Array:
        """Scripted demonstrator: head for the landing point predicted from the current wind."""
        paddle, ball_x, ball_y, vx = obs[0], obs[1], obs[2], obs[3] * self.gust
        remaining = ball_y * self.fall_steps
        target = _reflect(ball_x + vx * remaining)
        a = (target - paddle) / (self.paddle_speed * 3.0)
        a = a + noise * jax.random.normal(key, ())
        return jnp.clip(a, -1.0, 1.0)[None]


def _reflect(x: jax.Array) -> jax.Array:
    """Fold a free-flight position back into [-1, 1] (walls bounce)."""
    y = jnp.mod(x + 1.0, 4.0)
    return jnp.where(y < 2.0, y, 4.0 - y) - 1.0
