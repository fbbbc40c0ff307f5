"""The latent MDP both drivers share (docs/design.md section 3).

One latent-MDP step is one decision cycle: pi_rl sees `s_rl` (the backbone's stale observation,
the actions committed to play during inference, and a fresher mid-inference observation, or an
ablation of them), chooses the noise `w` the base policy denoises, and the cycle's transition
`(s_rl, w, r, mask, discount, s_rl')` goes to the replay buffer. This module holds every piece of
that step that does not depend on how time passes: the static `RolloutSpec`, `s_rl`, pi_rl's
choice of `w` (or of residual RL's per-step edit), the latent reward, the transition layout, the
committed window at an episode start and the per-cycle key protocol. The jitted simulator
(`arli.drivers.simulate`) and the host engine (`arli.drivers.host`, under a step clock or the
wall clock) both build their transitions from these, and ask `arli.schedule` every timing question.

Key protocol: one key per decision cycle, split by `cycle_keys` into the prologue's step keys (before
an episode's first decision), pi_rl's key `k_w`, one key per step after the decision and the key that
resets an episode ending in the cycle.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal

import jax
import jax.numpy as jnp

from arli import schedule
from arli.agents import dsrl, residual, sac
from arli.config import ConfigError, Timing
from arli.methods import get_method
from arli.policies.rtc import RTCConfig

RLState = Literal["naive", "actions", "state", "full"]
ActMode = Literal["policy", "mean", "warmup", "base"]
ACT_MODES: tuple[ActMode, ...] = ("policy", "mean", "warmup", "base")


def mode_index(act_mode: ActMode) -> jax.Array:
    """An act mode as the traced index `choose_w` and `residual_edit` also take: one compiled
    program then serves every mode (evaluation of the base, of pi_rl's mean, of its samples)."""
    if act_mode not in ACT_MODES:
        raise ConfigError(f"act_mode must be one of {'|'.join(ACT_MODES)}, got {act_mode!r}")
    return jnp.int32(ACT_MODES.index(act_mode))


def _by_mode(act_mode: ActMode | jax.Array, branches: dict[str, Callable[[], jax.Array]]) -> jax.Array:
    """The branch of an act mode: chosen at trace time for a name, by `lax.switch` for an index."""
    if isinstance(act_mode, str):
        if act_mode not in branches:
            raise ConfigError(f"act_mode must be one of {'|'.join(ACT_MODES)}, got {act_mode!r}")
        return branches[act_mode]()
    return jax.lax.switch(act_mode, [branches[m] for m in ACT_MODES])


@dataclasses.dataclass(frozen=True)
class RolloutSpec:
    """Everything static about how a method acts in the environment."""

    timing: Timing = Timing()
    """Chunking and latency (mode sync/async)."""
    rl_state: RLState = "full"
    """What pi_rl and the critic see: naive s_{t-d}; actions (+a_{t-d:t}); state (+s_{t-d_rl}); full."""
    rtc: RTCConfig | None = None
    """RTC guidance towards the committed actions, or None for plain denoising."""
    noise: dsrl.NoiseConfig = dsrl.NoiseConfig()
    """Noise parametrisation of w (repeated or full) and warm-up noise."""
    reward: Literal["dsrl", "sum"] = "dsrl"
    """`dsrl`: -1 per chunk, 0 with mask 0 on success; `sum`: summed env reward."""
    gamma: float = 0.999
    """Per-step discount; a chunk transition is discounted by gamma ** cycle_length."""
    b_w: float = 1.0
    """Noise magnitude bound of pi_rl (warm-up noise is kept inside it)."""
    residual: bool = False
    """Residual RL (docs/design.md section 6): the base policy samples N(0, I) noise and pi_rl adds
    a_res = b_w tanh(.) to every executed action, acting on (s_t, a_t) each step."""
    rl_features: tuple[int, ...] | None = None
    """Observation indices pi_rl and the critic see (None: all). The base policy always gets the
    whole observation; `arli.pretrain.demos.varying_features` finds the non-constant ones."""
    noise_dim: int | None = None
    """Size of one step of the base policy's noise where it differs from the action's (a VLA's
    zero-padded `max_action_dim`, e.g. 32 for 14 joints); None: the action's."""

    def __post_init__(self):
        if self.rtc is not None and self.timing.mode != "async":
            raise ConfigError("RTC guidance needs timing.mode='async' (nothing is committed past a sync hold)")
        if self.rl_state not in ("naive", "actions", "state", "full"):
            raise ConfigError(f"rl_state must be naive|actions|state|full, got {self.rl_state!r}")

    def rl_obs(self, obs: jax.Array) -> jax.Array:
        """The part of an observation pi_rl and the critic see."""
        return obs if self.rl_features is None else obs[..., jnp.asarray(self.rl_features)]

    def rl_state_dim(self, obs_dim: int, action_dim: int) -> int:
        """Size of the flat s_rl vector (residual RL: (s_t, a_t))."""
        if self.rl_features is not None:
            if not self.rl_features or max(self.rl_features) >= obs_dim or min(self.rl_features) < 0:
                raise ConfigError(f"rl_features must be non-empty indices into the {obs_dim} observation features")
            obs_dim = len(self.rl_features)
        if self.residual:
            return obs_dim + action_dim
        n = obs_dim
        if self.rl_state in ("actions", "full"):
            n += self.timing.d * action_dim
        if self.rl_state in ("state", "full"):
            n += obs_dim
        return n

    def obs_offsets(self, obs_dim: int, action_dim: int) -> tuple[int, ...]:
        """Where each observation s_rl holds starts in it: s_{t-d} at 0, and s_{t-d_rl} after the
        intermediate actions for the `state` and `full` variants (pixel SAC finds its images there)."""
        if self.rl_features is not None:
            obs_dim = len(self.rl_features)
        if self.residual or self.rl_state in ("naive", "actions"):
            return (0,)
        return (0, obs_dim + (self.timing.d * action_dim if self.rl_state == "full" else 0))

    def w_dim(self, action_dim: int, noise_dim: int | None = None) -> int:
        """Size of pi_rl's output (w, or a_res for residual RL); `noise_dim` is the size of one step of
        the base policy's noise where it differs from the action's (a VLA's padded `max_action_dim`)."""
        return action_dim if self.residual else dsrl.w_dim(self.noise, self.timing.H, noise_dim or self.noise_dim or action_dim)

    @property
    def transitions_per_cycle(self) -> int:
        """Latent transitions a cycle emits: one chunk decision, or one per step for residual RL."""
        return self.timing.cycle_length if self.residual else 1


def method_spec(method: str, timing: Timing, *, rtc: RTCConfig | None, noise: dsrl.NoiseConfig, reward: str,
                gamma: float, b_w: float, rl_features: tuple[int, ...] | None = None,
                residual_gamma: float | None = None) -> RolloutSpec:
    """The rollout spec of a named method (`arli.methods`): its execution mode, pi_rl's state, RTC
    (the given `rtc` for the *_rtc methods only) and residual RL, with the run's noise, reward,
    discount (`residual_gamma` for residual RL when given) and noise bound. Every driver and the
    online runtime build their spec here, so a new method is added in `arli.methods` alone."""
    m = get_method(method)
    return RolloutSpec(
        timing=dataclasses.replace(timing, mode=m.mode), rl_state=m.rl_state, rtc=rtc if m.rtc else None, noise=noise,
        reward=reward, gamma=residual_gamma if m.residual and residual_gamma is not None else gamma, b_w=b_w,
        residual=m.residual, rl_features=rl_features,
    )


def rl_features(rl_obs: str, policy_meta: dict | None, policy_name: str) -> tuple[int, ...] | None:
    """Observation indices pi_rl sees: None (`rl_obs="all"`) or the base policy's recorded varying
    features (`"varying"`; `policy_meta` is its file's metadata, `policy_name` names it in errors)."""
    if rl_obs == "all":
        return None
    if rl_obs != "varying":
        raise ConfigError(f"rl_obs must be 'all' or 'varying', got {rl_obs!r}")
    features = (policy_meta or {}).get("obs_varying_features")
    if not features:
        raise ConfigError(
            f"rl_obs='varying' needs the base policy's 'obs_varying_features' metadata, which "
            f"{policy_name!r} lacks; rebuild it with `arli pretrain` or pass --rl-obs all"
        )
    return tuple(int(i) for i in features)


Transition = dict  # one latent-MDP transition, as the replay buffer stores it:
# obs [R] s_rl, actions [W] w, rewards [], masks [] (0 at a true terminal), discounts [], next_obs [R]


def make_transition(obs, actions, rewards, masks, discounts, next_obs) -> Transition:
    """A transition dict in the layout `arli.agents.sac.update` reads."""
    return dict(obs=obs, actions=actions, rewards=rewards, masks=masks, discounts=discounts, next_obs=next_obs)


def rl_state(spec: RolloutSpec, obs_b: jax.Array, intermediate: jax.Array, obs_rl: jax.Array) -> jax.Array:
    """s_rl for the chosen variant: concat of s_{t-d}, flattened a_{t-d:t}, s_{t-d_rl}."""
    parts = [spec.rl_obs(obs_b)]
    if spec.rl_state in ("actions", "full"):
        parts.append(intermediate.reshape(-1))
    if spec.rl_state in ("state", "full"):
        parts.append(spec.rl_obs(obs_rl))
    return jnp.concatenate(parts).astype(jnp.float32)


def initial_committed(timing: Timing, hold: jax.Array, action_dim: int) -> tuple[jax.Array, jax.Array]:
    """What is committed when an episode starts, by step from 0: `[H, A]` actions and `[H]` validity.
    The hold action fills `schedule.intermediate_steps(timing, 0)` (what plays while the first chunk
    is computed from s_0; nothing before a zero-latency first chunk)."""
    steps = schedule.intermediate_steps(timing, 0)
    t = jnp.arange(timing.H)
    valid = (t >= steps.start) & (t < steps.stop)
    committed = jnp.zeros((timing.H, action_dim), jnp.float32).at[steps.start:steps.stop].set(hold)
    return committed, valid


def choose_w(spec: RolloutSpec, agent, act_mode: ActMode | jax.Array, s_rl, action_dim: int, key) -> jax.Array:
    """The noise w of one decision: pi_rl sampled (`policy`) or its mean (`mean`), the warm-up
    distribution (`warmup`) or the base policy's N(0, I) (`base`); `act_mode` a name or its
    `mode_index`. `action_dim` is the size of one step of the noise (the policy's action size, or
    a VLA's padded noise size)."""
    H = spec.timing.H
    return _by_mode(act_mode, {
        "policy": lambda: sac.sample_actions(agent, s_rl, key),
        "mean": lambda: sac.sample_actions(agent, s_rl, key, deterministic=True),
        "warmup": lambda: dsrl.sample_warmup_noise(key, spec.noise, H, action_dim, spec.b_w),
        "base": lambda: dsrl.sample_base_noise(key, spec.noise, H, action_dim),
    })


def residual_state(spec: RolloutSpec, obs: jax.Array, base_action: jax.Array) -> jax.Array:
    """Residual RL's x = (s_t, a_t): pi_rl's features of the observation and the base action."""
    return residual.residual_obs(spec.rl_obs(obs), base_action)


def residual_edit(agent, act_mode: ActMode | jax.Array, x: jax.Array, key: jax.Array, action_dim: int, b_w: float) -> jax.Array:
    """Residual RL's a_res `[A]` on x = (s_t, a_t) for an act mode: pi_rl's sample or mean, the
    warm-up's uniform edit inside [-b_w, b_w], or (the base policy alone) zero; `act_mode` a name or
    its `mode_index`."""
    return _by_mode(act_mode, {
        "policy": lambda: sac.sample_actions(agent, x, key),
        "mean": lambda: sac.sample_actions(agent, x, key, deterministic=True),
        "warmup": lambda: jax.random.uniform(key, (action_dim,), minval=-b_w, maxval=b_w) * dsrl.SUPPORT_MARGIN,
        "base": lambda: jnp.zeros((action_dim,), jnp.float32),
    })


def residual_reward(spec: RolloutSpec, success, terminal):
    """Residual RL's per-step reward: -1, 0 at success, -1/(1-gamma) at a failure terminal."""
    return jnp.where(success, 0.0, jnp.where(terminal, -1.0 / (1.0 - spec.gamma), -1.0))


def latent_reward(spec: RolloutSpec, discount, success, ended, truncated, reward_sum, xp: Any = jnp):
    """(reward, mask) of one chunk transition: `dsrl` gives -1 per chunk, 0 on success and
    -1/(1-discount) at a failure terminal (it absorbs at -1 forever), `sum` the summed env reward;
    the mask is 0 at a true terminal (not a time-out). `xp` is `jnp` (traced values) or `np` (one
    host cycle's scalars, without dispatching JAX ops)."""
    failed = xp.logical_and(ended, xp.logical_not(xp.logical_or(success, truncated)))
    if spec.reward == "dsrl":
        reward = xp.where(success, 0.0, xp.where(failed, -1.0 / (1.0 - discount), -1.0))
    else:
        reward = reward_sum
    mask = xp.where(xp.logical_and(ended, xp.logical_not(truncated)), 0.0, 1.0)
    return reward, mask


def cycle_keys(key: jax.Array, n_prologue: int, L: int) -> tuple[jax.Array | None, jax.Array, jax.Array, jax.Array]:
    """(prologue step keys `[n_prologue]` or None, pi_rl's key k_w, step keys `[L]`, k_reset) of one
    decision cycle's key (module docstring)."""
    k_pro, k_w, k_steps, k_reset = jax.random.split(key, 4)
    pro = jax.random.split(k_pro, n_prologue) if n_prologue else None
    return pro, k_w, jax.random.split(k_steps, L), k_reset

