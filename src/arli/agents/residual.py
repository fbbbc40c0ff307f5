"""Residual RL baseline, pure pieces (docs/design.md section 6; paper section 4, ResFiT-style).

`pi_rl` is a `sac.SACAgent` acting every env step on `(s_t, a_t)` (current state, base action) and
outputting `a_res = b_w tanh(.)` with `b_w <= 0.1`; the env executes `a_t + a_res`, and the critic
scores (and any action history records) the executed action. The rollout lives in `rollout/`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from arli.agents.sac import SACConfig

MAX_RESIDUAL_B_W = 0.1
"""Paper appendix: b_w for residual edits searched within [0, 0.1] so RL finetunes, not relearns."""

# Appendix Table "Hyperparameters used for Residual RL" (tab:residual_hyperparameters): batch 256,
# actor lr 1e-6, critic lr 1e-4, tau 0.005, 4 gradient steps per update, b_w 0.1, 10 critics,
# clipped Q-learning False; the last actor layer starts at zero (docs/design.md section 6). Gamma 0.99 (per env
# step) belongs to the rollout. The actor is trained as ResFiT trains its residual policy: a
# deterministic TD3-style actor with fixed Gaussian exploration noise of std 0.05 (and the same
# target-smoothing noise), no entropy term. SAC's learned temperature cannot work here: its default
# target entropy -A/2 lies above the largest entropy A ln(2 b_w) of any distribution on
# [-0.1, 0.1]^A (-9.66 for A = 6), so log(alpha) would rise on every update without bound.
PAPER_KINETIX_RESIDUAL_SAC = SACConfig(
    hidden=256, depth=3, num_critics=10, critic_reduction="mean", entropy_backup=False,
    actor_lr=1e-6, critic_lr=1e-4, tau=0.005, b_w=0.1, actor_zero_last=True,
    batch_size=256, utd=4, critic_scores="executed", actor="deterministic", explore_std=0.05, noise_clip=0.1,
)
PAPER_ALOHA_RESIDUAL_SAC = dataclasses.replace(PAPER_KINETIX_RESIDUAL_SAC, hidden=128)


def check_residual_config(config: SACConfig, *, allow_large_b_w: bool = False) -> SACConfig:
    """Validate a residual SAC config (b_w <= 0.1, paper appendix); returns it unchanged."""
    if config.b_w > MAX_RESIDUAL_B_W and not allow_large_b_w:
        raise ValueError(
            f"residual RL needs b_w <= {MAX_RESIDUAL_B_W} (paper appendix: larger edits relearn "
            f"the task instead of finetuning the base policy), got b_w={config.b_w}; lower b_w or "
            "pass allow_large_b_w=True to override deliberately"
        )
    return config


def residual_obs(obs: jax.Array, base_action: jax.Array) -> jax.Array:
    """Residual actor/critic input: concat(s_t [..., o], a_t [..., A]) -> [..., o + A]."""
    return jnp.concatenate([obs, base_action], axis=-1)


def residual_action(base_action: jax.Array, a_res: jax.Array) -> jax.Array:
    """Executed action a_t + a_res (what the critic scores and the action history records)."""
    assert base_action.shape == a_res.shape, (base_action.shape, a_res.shape)
    return base_action + a_res
