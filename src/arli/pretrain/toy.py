"""Base policy for the `toy` task: scripted demonstrations -> BC flow policy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from arli.envs.toy import ToyEnv
from arli.policies import flow
from arli.pretrain.demos import build_dataset


def toy_demonstrations(env: ToyEnv, seed: int, num_envs: int, episodes: int, noise: float = 0.3):
    """Roll the scripted expert (acting on the current state) -> time-major obs, actions, dones."""
    T = env.fall_steps * episodes

    @jax.jit
    def run(key):
        k0, key = jax.random.split(key)
        states, obs = jax.vmap(env.reset)(jax.random.split(k0, num_envs))

        def body(c, k):
            states, obs = c
            ka, ks, kr = jax.random.split(k, 3)
            a = jax.vmap(lambda o, kk: env.expert_action(o, kk, noise))(obs, jax.random.split(ka, num_envs))
            s2, o2, _, done, info = jax.vmap(env.step)(states, a, jax.random.split(ks, num_envs))
            r_states, r_obs = jax.vmap(env.reset)(jax.random.split(kr, num_envs))
            sel = lambda x, y: jax.vmap(jnp.where)(done, x, y)
            states = jax.tree_util.tree_map(sel, r_states, s2)
            obs_next = sel(r_obs, o2)
            return (states, obs_next), (obs, a, done, info["success"])

        _, out = jax.lax.scan(body, (states, obs), jax.random.split(key, T))
        return out

    obs, actions, dones, success = (np.asarray(x) for x in run(jax.random.PRNGKey(seed)))
    return obs, actions, dones, float(success.sum() / max(dones.sum(), 1))


def train_toy_base(
    seed: int = 0, num_envs: int = 256, episodes: int = 8, epochs: int = 20, H: int = 8,
    hidden: int = 128, depth: int = 3, progress: bool = True,
) -> tuple[flow.FlowPolicy, dict]:
    """Demonstrations from the noisy scripted expert, then flow-matching BC (docs/design.md section 4)."""
    env = ToyEnv()
    obs, actions, dones, expert_success = toy_demonstrations(env, seed, num_envs, episodes)
    hold = np.zeros(env.action_dim, np.float32)
    data = build_dataset({"obs": obs, "actions": actions, "done": dones, "success": dones}, H, hold,
                         pad=True, successful_only=False)
    X, Y = data["obs"], data["actions"]
    cfg = flow.FlowPolicyConfig(
        obs_dim=env.obs_dim, action_dim=env.action_dim, H=H, hidden=hidden, depth=depth, context_dim=64, num_steps=5
    )
    policy, history = flow.train_bc(cfg, X, Y, mask=data["mask"], seed=seed, epochs=epochs, batch_size=256, lr=1e-3, progress=progress)
    meta = {
        "env": "toy", "seed": seed, "demo_samples": int(X.shape[0]), "demo_expert_success": expert_success,
        "epochs": epochs, "bc_loss": [float(x) for x in history],
    }
    return policy, meta
