"""DSRL: noise-space SAC on top of `sac.py` (docs/design.md section 6; paper section 3, appendix tables).

`pi_rl` is a plain `sac.SACAgent` whose "actions" are the noise `w` handed to the frozen flow
policy (`policies/flow.py` denoises it; the base policy is never part of the agent). This module
owns the noise parametrisations (`repeated` | `full`), the warm-up noise distribution, the base
noise (for evaluating the base policy under the same parametrisation) and the paper presets.

Shapes: `H` chunk length, `A` action_dim, `w` is `[w_dim]` with `w_dim = A` (repeated) or `H * A`
(full); `to_chunk_noise` maps it to the `[H, A]` initial state `x_0` of the flow sampler.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp

from arli.agents.sac import SACConfig

SUPPORT_MARGIN = 0.999
"""Warm-up noise is clipped to +-SUPPORT_MARGIN * b_w: strictly inside the actor's open support."""


@dataclasses.dataclass(frozen=True)
class NoiseConfig:
    """Noise parametrisation and warm-up distribution of DSRL (docs/design.md section 6, paper offline table)."""

    kind: Literal["repeated", "full"] = "repeated"
    """repeated: one [A] vector repeated along the H-long chunk (paper); full: the whole [H, A]."""
    warmup_sigma: float = 1.0
    """Std of the warm-up noise w ~ N(0, sigma^2 I) used before pi_rl acts."""
    warmup_clip: float | None = None
    """If set, clip each warm-up noise coordinate to +-warmup_clip (paper real-world: 0.5)."""
    base_sigma: float = 1.0
    """Std of the noise the base policy draws when it acts on its own (`base` mode: residual RL's
    base actions, plain evaluations): N(0, base_sigma^2 I). 1 is the flow's prior; a base that
    runs best at a lower temperature (the Aloha policy, whose warm-up draws N(0, 0.3^2)) sets it;
    0 gives w = 0, the noise-free chunk (a control: `benchmarks/base_control.py`)."""

    def __post_init__(self) -> None:
        if self.kind not in ("repeated", "full"):
            raise ValueError(f"NoiseConfig: kind must be 'repeated' or 'full', got {self.kind!r}")
        if not self.warmup_sigma > 0:
            raise ValueError(f"NoiseConfig: warmup_sigma must be > 0, got {self.warmup_sigma}")
        if not self.base_sigma >= 0:
            raise ValueError(f"NoiseConfig: base_sigma must be >= 0 (0: w = 0, the noise-free chunk), got {self.base_sigma}")
        if self.warmup_clip is not None and not self.warmup_clip > 0:
            raise ValueError(
                f"NoiseConfig: warmup_clip must be > 0 or None (no clip), got {self.warmup_clip}"
            )


def w_dim(noise: NoiseConfig, H: int, action_dim: int) -> int:
    """Dimension of pi_rl's output w: action_dim (repeated) or H * action_dim (full)."""
    return action_dim if noise.kind == "repeated" else H * action_dim


def to_chunk_noise(w: jax.Array, noise: NoiseConfig, H: int, action_dim: int) -> jax.Array:
    """Map w `[..., w_dim]` to the flow sampler's initial chunk noise `[..., H, A]`."""
    assert w.shape[-1] == w_dim(noise, H, action_dim), (w.shape, noise.kind, H, action_dim)
    lead = w.shape[:-1]
    if noise.kind == "repeated":
        return jnp.broadcast_to(w[..., None, :], lead + (H, action_dim))
    return w.reshape(lead + (H, action_dim))


def sample_warmup_noise(
    key: jax.Array, noise: NoiseConfig, H: int, action_dim: int, b_w: float
) -> jax.Array:
    """Warm-up w `[w_dim]`: N(0, sigma^2 I), clipped to +-warmup_clip, then into +-0.999 b_w.

    Store exactly this `w` in the buffer (it is what gets denoised). The final clip fixes a known
    defect of the reference code (docs/design.md section 6): its warm-up noise could fall outside +-b_w, which the
    actor b_w tanh(u) can never produce, so the critic was trained on actions off the policy's
    support and the warm-up data described a different action space than the one being learned.
    """
    w = noise.warmup_sigma * jax.random.normal(key, (w_dim(noise, H, action_dim),))
    if noise.warmup_clip is not None:
        w = jnp.clip(w, -noise.warmup_clip, noise.warmup_clip)
    bound = SUPPORT_MARGIN * b_w
    return jnp.clip(w, -bound, bound)  # [w_dim]


def sample_base_noise(key: jax.Array, noise: NoiseConfig, H: int, action_dim: int) -> jax.Array:
    """Base-policy noise w ~ N(0, base_sigma^2 I) `[w_dim]` in the chosen parametrisation (docs/design.md section 6, eval)."""
    return noise.base_sigma * jax.random.normal(key, (w_dim(noise, H, action_dim),))


def base_noise_name(noise: NoiseConfig) -> str:
    """`sample_base_noise`'s distribution in words: N(0, I), or N(0, s^2 I) with a base_sigma s."""
    return "N(0, I)" if noise.base_sigma == 1.0 else f"N(0, {noise.base_sigma:g}^2 I)"


# Paper presets: appendix Table "Hyperparameters used for DSRL" (tab:dsrl_hyperparameters) for
# batch, lrs, tau, target entropy -d/2 (target_entropy=None), UTD ("gradient steps per update"),
# b_w ("action magnitude"), 10 critics, clipped Q-learning False (critic_reduction="mean",
# no entropy backup); MLP sizes from the observation/architecture table (3 x 256 Kinetix,
# 3 x 128 Aloha and real, the image encoders live elsewhere). Discount 0.999 (per env step,
# gamma^e per chunk) belongs to the rollout, not to SACConfig. docs/design.md section 9.
PAPER_KINETIX_SAC = SACConfig(
    hidden=256, depth=3, num_critics=10, critic_reduction="mean", entropy_backup=False,
    actor_lr=1e-4, critic_lr=3e-4, temp_lr=3e-4, tau=0.005, init_temperature=1.0,
    target_entropy=None, b_w=1.0, batch_size=256, utd=20,
)
PAPER_ALOHA_SAC = dataclasses.replace(PAPER_KINETIX_SAC, hidden=128, utd=25, b_w=2.0)
PAPER_REAL_SAC = dataclasses.replace(PAPER_KINETIX_SAC, hidden=128, utd=20, b_w=0.5)

# Warm-up noise: appendix Table "Hyperparameters used for initial offline data collection"
# (tab:offline_hyperparameters). The table's N(0, 0.3) for Aloha is read as sigma = 0.3 (docs/design.md section 9).
# Warm-up transition counts (500 / 1000 / 1200) and offline steps (0 / 0 / 24k) belong to the
# training loop's config.
PAPER_KINETIX_NOISE = NoiseConfig(kind="repeated", warmup_sigma=1.0, warmup_clip=None)
# The paper's Aloha base is pi0, sampled from N(0, I); arli's own image flow policy succeeds about
# 0.01 with N(0, I) and about 0.2 with N(0, 0.3^2) at d = 20 (results/aloha/base*), so where the
# base acts on its own (residual RL's base actions) it draws the warm-up's N(0, 0.3^2).
PAPER_ALOHA_NOISE = NoiseConfig(kind="repeated", warmup_sigma=0.3, warmup_clip=None, base_sigma=0.3)
PAPER_REAL_NOISE = NoiseConfig(kind="repeated", warmup_sigma=1.0, warmup_clip=0.5)
