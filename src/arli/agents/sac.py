"""SAC core over pytrees: squashed-Gaussian actor, critic ensemble, learned temperature.

`SACConfig.actor="deterministic"` turns the same agent into the TD3-style actor that ResFiT trains
its residual policy with (docs/design.md section 6): `a = b_w tanh(mean)`, exploration by fixed Gaussian
noise of std `explore_std` (clipped at `noise_clip`, the action kept inside `[-b_w, b_w]`), the same
smoothing noise on the critic target's next action, actor loss `-mean_E Q(s, a)`, and no entropy
term or temperature (a bounded residual has no reachable entropy target).

docs/design.md section 6 (the `dsrl_pi0` reference defaults) and section 9 (paper tables). The agent is
an immutable pytree (`SACAgent`); `update(agent, batch, key) -> (agent, metrics)` is one pure,
jitted gradient step (critic, then actor against the new critic, then temperature, then Polyak
target update). Actions are `b_w * tanh(u)`; for DSRL the "actions" are the noise `w`.

Critic ensemble: one `MLP` head created `num_critics` times under `nnx.split_rngs` + `nnx.vmap`
(parameters stacked along a leading `[E]` axis) and applied with `jax.vmap` over the split state —
one batched computation, no Python loop over heads.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Literal

import jax
import jax.numpy as jnp
import optax
from flax import nnx, struct

from arli.data import replay
from arli.nn import MLP, PixelTrunk, random_shift

Batch = dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Static SAC hyperparameters (hashable). Defaults: docs/design.md section 6 / paper Kinetix table."""

    hidden: int = 256
    """Width of every hidden layer (actor and critic)."""
    depth: int = 3
    """Number of hidden layers (actor and critic)."""
    num_critics: int = 10
    """Critic ensemble size E."""
    critic_reduction: Literal["mean", "min_subset"] = "mean"
    """Target reduction over heads: mean (reference default) or min over a random subset."""
    subset_size: int = 2
    """Heads in the random subset when critic_reduction == 'min_subset'."""
    entropy_backup: bool = False
    """Subtract alpha * log pi(a'|s') in the critic target (reference: False)."""
    actor_lr: float = 1e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critic ensemble."""
    temp_lr: float = 3e-4
    """Adam learning rate of log(alpha)."""
    tau: float = 0.005
    """Polyak rate of the target critic."""
    init_temperature: float = 1.0
    """Initial alpha (log_alpha starts at its log)."""
    target_entropy: float | None = None
    """Target entropy; None means -act_dim / 2 (paper: -d/2)."""
    b_w: float = 1.0
    """Action magnitude: actions = b_w * tanh(u)."""
    log_std_min: float = -20.0
    """Lower clip of the actor's log-std."""
    log_std_max: float = 2.0
    """Upper clip of the actor's log-std."""
    critic_layer_norm: bool = True
    """LayerNorm after every hidden layer of each critic head."""
    actor_zero_last: bool = False
    """Start the actor's output layer at zero (residual RL, docs/design.md section 6)."""
    batch_size: int = 256
    """Minibatch size of one gradient step."""
    utd: float = 20
    """Gradient steps per (chunk) transition; used by the training loop, not by `update`. A
    fraction below 1 spreads the steps out (0.08: 2 per cycle of 25 per-step transitions); the
    loop rounds its steps per cycle to the nearest int, at least 1."""
    critic_scores: Literal["action", "executed"] = "action"
    """What the critic scores: Q(obs, action), or for residual RL (docs/design.md section 6) the executed
    action: Q(s, a_base + a_res) where obs = (s, a_base) ends with the base action."""
    actor: Literal["gaussian", "deterministic"] = "gaussian"
    """`gaussian`: SAC's squashed Gaussian with a learned temperature. `deterministic`: the
    TD3-style actor of ResFiT's residual policy (fixed exploration noise, no entropy term)."""
    explore_std: float = 0.05
    """Deterministic actor: std of the Gaussian exploration and target-smoothing noise, in action
    units (ResFiT: 0.05)."""
    noise_clip: float = 0.1
    """Deterministic actor: each noise coordinate is clipped to [-noise_clip, noise_clip]."""
    image_shape: tuple[int, int, int] | None = None
    """Pixel SAC: the shape `(H, W, C)` of each image the flat state holds (row-major, channels last,
    values in [0, 1]); None: an MLP on the flat state. Set with `image_offsets` by the training code
    from the env's observation layout (`arli.loop.pixel_sac_config`)."""
    image_offsets: tuple[int, ...] = ()
    """Pixel SAC: where each image starts in the flat state (the current and the intermediate
    state's frames); they are stacked along channels for one CNN, the rest is a vector."""
    encoder_filters: int = 32
    """Pixel SAC: channels of each of the CNN's 3x3 convolutions (paper: 32)."""
    encoder_layers: int = 4
    """Pixel SAC: number of convolutions (paper: 4; strides 2, 1, 1, 1)."""
    encoder_features: int = 50
    """Pixel SAC: the CNN's output features (Dense, LayerNorm, tanh; DrQ's 50)."""
    encoder_strided: int = 1
    """Pixel SAC: leading convolutions with stride 2 (paper: 1)."""
    random_shift: int = 4
    """Pixel SAC: DrQ's random-shift augmentation of every sampled state, in pixels of padding (0: off)."""

    def __post_init__(self) -> None:
        def need(ok: bool, msg: str) -> None:
            if not ok:
                raise ValueError(f"SACConfig: {msg}")

        need(self.hidden >= 1, f"hidden must be >= 1, got {self.hidden}")
        need(self.depth >= 1, f"depth must be >= 1, got {self.depth}")
        need(self.num_critics >= 1, f"num_critics must be >= 1, got {self.num_critics}")
        need(
            self.critic_reduction in ("mean", "min_subset"),
            f"critic_reduction must be 'mean' or 'min_subset', got {self.critic_reduction!r}",
        )
        if self.critic_reduction == "min_subset":
            need(
                1 <= self.subset_size <= self.num_critics,
                f"subset_size={self.subset_size} must lie in [1, num_critics={self.num_critics}]",
            )
        for name in ("actor_lr", "critic_lr", "temp_lr", "init_temperature", "b_w"):
            need(getattr(self, name) > 0, f"{name} must be > 0, got {getattr(self, name)}")
        need(0.0 < self.tau <= 1.0, f"tau must lie in (0, 1], got {self.tau}")
        need(
            self.log_std_min < self.log_std_max,
            f"log_std_min={self.log_std_min} must be < log_std_max={self.log_std_max}",
        )
        need(self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}")
        need(self.utd > 0, f"utd must be > 0, got {self.utd}")
        need(self.critic_scores in ("action", "executed"), f"critic_scores must be 'action' or 'executed', got {self.critic_scores!r}")
        need(self.actor in ("gaussian", "deterministic"), f"actor must be 'gaussian' or 'deterministic', got {self.actor!r}")
        need(self.explore_std >= 0 and self.noise_clip >= 0,
             f"explore_std and noise_clip must be >= 0, got {self.explore_std}, {self.noise_clip}")
        if self.image_shape is not None:
            object.__setattr__(self, "image_shape", tuple(int(v) for v in self.image_shape))
            need(len(self.image_shape) == 3 and min(self.image_shape) >= 1, f"image_shape must be (H, W, C), got {self.image_shape}")
        object.__setattr__(self, "image_offsets", tuple(int(v) for v in self.image_offsets))
        need(not self.image_offsets or self.image_shape is not None, "image_offsets need an image_shape")
        need(self.encoder_filters >= 1 and self.encoder_layers >= 1 and self.encoder_features >= 1,
             "encoder_filters, encoder_layers and encoder_features must be >= 1")
        need(self.random_shift >= 0, f"random_shift must be >= 0, got {self.random_shift}")

    @property
    def pixels(self) -> bool:
        """Whether the networks read images through a CNN (pixel SAC)."""
        return bool(self.image_offsets)

    def resolved_target_entropy(self, act_dim: int) -> float:
        """Target entropy: the configured value, else -act_dim/2 (paper tables: -d/2)."""
        return float(self.target_entropy) if self.target_entropy is not None else -act_dim / 2.0

    def check_target_entropy(self, act_dim: int) -> None:
        """A Gaussian actor's target entropy must be reachable on `[-b_w, b_w]^act_dim`, whose
        largest entropy is `act_dim ln(2 b_w)`; above it the temperature grows without bound."""
        if self.actor != "gaussian":
            return
        target, bound = self.resolved_target_entropy(act_dim), act_dim * math.log(2.0 * self.b_w)
        if target >= bound:
            raise ValueError(
                f"SACConfig: target entropy {target:.2f} is out of reach for actions in [-{self.b_w}, {self.b_w}]^{act_dim} "
                f"(no distribution there has entropy above {act_dim} ln(2 b_w) = {bound:.2f}), so the temperature would "
                f"grow without bound; set target_entropy below {bound:.2f}, or actor='deterministic' (residual RL)"
            )


def _trunk(obs_dim: int, config: SACConfig, rngs: nnx.Rngs) -> tuple[PixelTrunk | None, int]:
    """The pixel input stage of a network (None without images) and the width it hands on."""
    if not config.pixels:
        return None, obs_dim
    trunk = PixelTrunk(obs_dim, config.image_shape, config.image_offsets, rngs=rngs, filters=config.encoder_filters,
                       layers=config.encoder_layers, features=config.encoder_features, strided=config.encoder_strided)
    return trunk, trunk.out_dim


class Actor(nnx.Module):
    """MLP (depth x hidden, ReLU) -> (mean, raw log-std) of the pre-tanh Gaussian; with images, the MLP
    reads the actor's own CNN features beside the state vector."""

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig, *, rngs: nnx.Rngs):
        self.trunk, in_dim = _trunk(obs_dim, config, rngs)
        self.net = MLP(
            in_dim, config.hidden, config.depth, 2 * act_dim,
            rngs=rngs, zero_last=config.actor_zero_last,
        )

    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = obs if self.trunk is None else self.trunk(obs)
        mean, log_std = jnp.split(self.net(x), 2, axis=-1)  # [b, a] each
        return mean, log_std


def _apply_heads(heads: MLP, x: jax.Array) -> jax.Array:
    """Apply stacked heads (params `[E, ...]`) to a shared input: `jax.vmap` over the split state.

    Plain `jax.vmap` (not `nnx.vmap`) so the ensemble can be called inside any JAX transform,
    e.g. `jax.grad` of a closure over a critic built at an outer trace level (actor loss).
    """
    graphdef, state = nnx.split(heads)
    return jax.vmap(lambda s: nnx.merge(graphdef, s)(x))(state)  # [E, b, 1]


class CriticEnsemble(nnx.Module):
    """E MLP heads with LayerNorm on concat(obs, act), params stacked on a leading [E] axis; with
    images, `obs` is first turned into the critic's CNN features and the state vector (one encoder
    shared by the heads, separate from the actor's)."""

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig, *, rngs: nnx.Rngs):
        self.executed = config.critic_scores == "executed"
        self.trunk, feat_dim = _trunk(obs_dim, config, rngs)  # with images: one CNN for all heads
        in_dim = feat_dim if self.executed else feat_dim + act_dim

        @nnx.split_rngs(splits=config.num_critics)
        @nnx.vmap(in_axes=(0,), out_axes=0)
        def make(rngs: nnx.Rngs) -> MLP:
            return MLP(
                in_dim, config.hidden, config.depth, 1,
                rngs=rngs, layer_norm=config.critic_layer_norm,
            )

        self.heads = make(rngs)

    def __call__(self, obs: jax.Array, actions: jax.Array) -> jax.Array:
        if self.executed:  # obs = (s, a_base): score (s, a_base + a_res)
            a = actions.shape[-1]
            x = jnp.concatenate([obs[..., :-a], obs[..., -a:] + actions], axis=-1)  # [b, o]
            x = x if self.trunk is None else self.trunk(x)
        else:
            x = jnp.concatenate([obs if self.trunk is None else self.trunk(obs), actions], axis=-1)  # [b, o + a]
        return _apply_heads(self.heads, x)[..., 0]  # [E, b]


@struct.dataclass
class SACAgent:
    """Immutable SAC state: networks, target critic, log-temperature, optimizer states."""

    actor: Actor
    critic: CriticEnsemble
    target_critic: CriticEnsemble
    log_alpha: jax.Array  # [] float32
    actor_opt_state: Any
    critic_opt_state: Any
    temp_opt_state: Any
    config: SACConfig = struct.field(pytree_node=False)
    obs_dim: int = struct.field(pytree_node=False)
    act_dim: int = struct.field(pytree_node=False)


def _optimizers(config: SACConfig) -> tuple[optax.GradientTransformation, ...]:
    return optax.adam(config.actor_lr), optax.adam(config.critic_lr), optax.adam(config.temp_lr)


_ARCH_FIELDS = ("hidden", "depth", "num_critics", "critic_layer_norm", "actor_zero_last", "critic_scores",
                "image_shape", "image_offsets", "encoder_filters", "encoder_layers", "encoder_features",
                "encoder_strided")


@functools.partial(jax.jit, static_argnames=("arch", "obs_dim", "act_dim"))
def _init_networks(key: jax.Array, arch: SACConfig, obs_dim: int, act_dim: int) -> tuple[Any, ...]:
    # Keyed on the architecture fields only: configs that differ in lrs, b_w, ... share one compile.
    actor_key, critic_key = jax.random.split(key)
    actor = Actor(obs_dim, act_dim, arch, rngs=nnx.Rngs(actor_key))
    critic = CriticEnsemble(obs_dim, act_dim, arch, rngs=nnx.Rngs(critic_key))
    target_critic = nnx.merge(*nnx.split(critic))
    adam = optax.adam(1.0)  # Adam's state does not depend on the learning rate.
    return actor, critic, target_critic, adam.init(nnx.state(actor)), adam.init(nnx.state(critic))


def create(key: jax.Array, config: SACConfig, obs_dim: int, act_dim: int) -> SACAgent:
    """Build a fresh agent: actor, critic ensemble, target = copy, log_alpha = log(init_temp)."""
    config.check_target_entropy(act_dim)
    arch = SACConfig(**{f: getattr(config, f) for f in _ARCH_FIELDS})
    actor, critic, target_critic, actor_opt_state, critic_opt_state = _init_networks(
        key, arch, obs_dim, act_dim
    )
    log_alpha = jnp.asarray(math.log(config.init_temperature), jnp.float32)
    _, _, temp_tx = _optimizers(config)
    return SACAgent(
        actor=actor,
        critic=critic,
        target_critic=target_critic,
        log_alpha=log_alpha,
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        temp_opt_state=temp_tx.init(log_alpha),
        config=config,
        obs_dim=obs_dim,
        act_dim=act_dim,
    )


def squashed_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array, b_w: float) -> jax.Array:
    """log pi(a) for a = b_w tanh(u), u ~ N(mean, std^2): Gaussian minus tanh and scale log-Jacobians."""
    log_normal = -0.5 * jnp.square((u - mean) / jnp.exp(log_std)) - log_std - 0.5 * math.log(2 * math.pi)
    # log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), stable for large |u|.
    log_dtanh = 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.sum(log_normal - log_dtanh - math.log(b_w), axis=-1)  # [b]


def _dist(config: SACConfig, actor: Actor, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    mean, log_std = actor(obs)
    return mean, jnp.clip(log_std, config.log_std_min, config.log_std_max)


def sample_with_log_prob(
    config: SACConfig, actor: Actor, obs: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparametrised sample a = b_w tanh(mean + std eps) and its log-prob: ([b, a], [b]).

    Deterministic actor: a = clip(b_w tanh(mean) + clip(explore_std eps, +-noise_clip), +-b_w)
    and a log-prob of 0 (it has no density; nothing uses it)."""
    mean, log_std = _dist(config, actor, obs)
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    if config.actor == "deterministic":
        noise = jnp.clip(config.explore_std * eps, -config.noise_clip, config.noise_clip)
        a = jnp.clip(config.b_w * jnp.tanh(mean) + noise, -config.b_w, config.b_w)
        return a, jnp.zeros(mean.shape[:-1], mean.dtype)
    u = mean + jnp.exp(log_std) * eps
    return config.b_w * jnp.tanh(u), squashed_log_prob(u, mean, log_std, config.b_w)


@functools.partial(jax.jit, static_argnames="deterministic")
def sample_actions(
    agent: SACAgent, obs: jax.Array, key: jax.Array, deterministic: bool = False
) -> jax.Array:
    """Act: obs [o] or [b, o] -> actions [a] or [b, a]; deterministic gives b_w tanh(mean)."""
    squeeze = obs.ndim == 1
    obs = obs[None] if squeeze else obs
    if deterministic:
        mean, _ = _dist(agent.config, agent.actor, obs)
        actions = agent.config.b_w * jnp.tanh(mean)
    else:
        actions, _ = sample_with_log_prob(agent.config, agent.actor, obs, key)
    return actions[0] if squeeze else actions


def compute_target_q(
    config: SACConfig,
    next_qs: jax.Array,  # [E, b] target-critic values at (next_obs, a')
    rewards: jax.Array,  # [b]
    masks: jax.Array,  # [b]
    discounts: jax.Array,  # [b]
    next_log_prob: jax.Array,  # [b]
    alpha: jax.Array,  # []
    key: jax.Array,
) -> jax.Array:
    """Bellman target r + discount * mask * (reduce_E Q'(s', a') [- alpha log pi(a'|s')])."""
    if config.critic_reduction == "mean":
        next_q = next_qs.mean(axis=0)
    else:
        heads = jax.random.choice(key, next_qs.shape[0], (config.subset_size,), replace=False)
        next_q = next_qs[heads].min(axis=0)
    if config.entropy_backup:
        next_q = next_q - alpha * next_log_prob
    return rewards + discounts * masks * next_q  # [b]


def critic_loss(critic: CriticEnsemble, batch: Batch, target_q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean over heads and batch of (Q_i(s, a) - target)^2; returns (loss, qs [E, b])."""
    qs = critic(batch["obs"], batch["actions"])  # [E, b]
    return jnp.mean(jnp.square(qs - target_q[None])), qs


def actor_loss(
    config: SACConfig, actor: Actor, critic: CriticEnsemble, obs: jax.Array, alpha: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """E[alpha log pi(a|s) - mean_E Q_i(s, a)], a ~ pi; returns (loss, log_prob [b]).
    Deterministic actor: -mean_E Q_i(s, b_w tanh(mean(s)))."""
    if config.actor == "deterministic":
        mean, _ = _dist(config, actor, obs)
        q = critic(obs, config.b_w * jnp.tanh(mean)).mean(axis=0)
        return -jnp.mean(q), jnp.zeros_like(q)
    actions, log_prob = sample_with_log_prob(config, actor, obs, key)
    q = critic(obs, actions).mean(axis=0)  # [b]
    return jnp.mean(alpha * log_prob - q), log_prob


def temperature_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy: float) -> jax.Array:
    """-alpha * (log pi + target_entropy), averaged (log_prob is a constant here)."""
    return -jnp.exp(log_alpha) * jnp.mean(jax.lax.stop_gradient(log_prob) + target_entropy)


def noise_stats(prefix: str, w: jax.Array, b_w: float) -> dict[str, jax.Array]:
    """Mean |w| and its saturation, the fraction of coordinates with |w| > 0.99 b_w."""
    return {f"{prefix}_abs": jnp.abs(w).mean(), f"{prefix}_saturation": (jnp.abs(w) > 0.99 * b_w).mean()}


@jax.jit
def update(agent: SACAgent, batch: Batch, key: jax.Array) -> tuple[SACAgent, dict[str, jax.Array]]:
    """One SAC gradient step (critic, actor, temperature, Polyak target); returns a new agent."""
    config = agent.config
    actor_tx, critic_tx, temp_tx = _optimizers(config)
    next_key, subset_key, actor_key, shift_key = (jax.random.fold_in(key, i) for i in range(4))
    alpha = jnp.exp(agent.log_alpha)
    if config.pixels and config.random_shift:  # DrQ: s and s' shifted independently
        k_obs, k_next = jax.random.split(shift_key)
        shift = functools.partial(random_shift, image_shape=config.image_shape, offsets=config.image_offsets,
                                  pad=config.random_shift)
        batch = dict(batch, obs=shift(k_obs, batch["obs"]), next_obs=shift(k_next, batch["next_obs"]))

    # Critic.
    next_actions, next_log_prob = sample_with_log_prob(config, agent.actor, batch["next_obs"], next_key)
    next_qs = agent.target_critic(batch["next_obs"], next_actions)  # [E, b]
    target_q = jax.lax.stop_gradient(
        compute_target_q(
            config, next_qs, batch["rewards"], batch["masks"], batch["discounts"],
            next_log_prob, alpha, subset_key,
        )
    )
    critic_def, critic_params = nnx.split(agent.critic)
    (c_loss, qs), c_grads = jax.value_and_grad(
        lambda p: critic_loss(nnx.merge(critic_def, p), batch, target_q), has_aux=True
    )(critic_params)
    c_updates, critic_opt_state = critic_tx.update(c_grads, agent.critic_opt_state, critic_params)
    critic_params = optax.apply_updates(critic_params, c_updates)
    critic = nnx.merge(critic_def, critic_params)

    # Actor, against the freshly updated critic.
    actor_def, actor_params = nnx.split(agent.actor)
    (a_loss, log_prob), a_grads = jax.value_and_grad(
        lambda p: actor_loss(config, nnx.merge(actor_def, p), critic, batch["obs"], alpha, actor_key),
        has_aux=True,
    )(actor_params)
    a_updates, actor_opt_state = actor_tx.update(a_grads, agent.actor_opt_state, actor_params)
    actor = nnx.merge(actor_def, optax.apply_updates(actor_params, a_updates))

    # Temperature (the deterministic actor has none: alpha stays at its initial value, unused).
    if config.actor == "gaussian":
        target_entropy = config.resolved_target_entropy(agent.act_dim)
        t_loss, t_grad = jax.value_and_grad(temperature_loss)(agent.log_alpha, log_prob, target_entropy)
        t_updates, temp_opt_state = temp_tx.update(t_grad, agent.temp_opt_state, agent.log_alpha)
        log_alpha = optax.apply_updates(agent.log_alpha, t_updates)
    else:
        t_loss, temp_opt_state, log_alpha = jnp.float32(0.0), agent.temp_opt_state, agent.log_alpha

    # Polyak target.
    target_def, target_params = nnx.split(agent.target_critic)
    target_params = jax.tree_util.tree_map(
        lambda t, o: (1.0 - config.tau) * t + config.tau * o, target_params, critic_params
    )
    target_critic = nnx.merge(target_def, target_params)

    metrics = {
        "critic/loss": c_loss,
        "critic/q_mean": qs.mean(),
        "critic/q_ensemble_std": qs.std(axis=0).mean(),
        "critic/target_q_mean": target_q.mean(),
        "critic/grad_norm": optax.tree.norm(c_grads),
        "actor/loss": a_loss,
        "actor/entropy": -log_prob.mean(),
        "actor/temperature": jnp.exp(log_alpha),
        "actor/temperature_loss": t_loss,
        "actor/grad_norm": optax.tree.norm(a_grads),
        # pi_rl's noise: sampled (on s') and its deterministic mean (on s), and the share of
        # coordinates within 1% of the bound b_w (tanh saturation)
        **noise_stats("actor/w", next_actions, config.b_w),
        **noise_stats("actor/mean_w", config.b_w * jnp.tanh(_dist(config, actor, batch["obs"])[0]), config.b_w),
    }
    new_agent = agent.replace(
        actor=actor,
        critic=critic,
        target_critic=target_critic,
        log_alpha=log_alpha,
        actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state,
        temp_opt_state=temp_opt_state,
    )
    return new_agent, metrics


PIXEL_UNROLL = 64
"""The most updates of a pixel agent `update_from_buffer` unrolls (UTD 25 of the paper's Aloha preset fits)."""


@functools.partial(jax.jit, static_argnames="num_steps")
def update_from_buffer(
    agent: SACAgent, buffer: replay.ReplayBuffer, key: jax.Array, num_steps: int
) -> tuple[SACAgent, dict[str, jax.Array]]:
    """`num_steps` updates in one scan, each on a fresh `config.batch_size` sample; mean metrics.

    Step `i` uses `sample_key, update_key = split(split(key, num_steps)[i])`. A pixel agent's scan
    of at most `PIXEL_UNROLL` steps is unrolled: XLA on CPU runs convolutions inside a loop about
    9x slower than unrolled (a longer scan stays a loop: its unrolled program would be too large
    to compile).
    """

    def body(agent: SACAgent, step_key: jax.Array) -> tuple[SACAgent, dict[str, jax.Array]]:
        sample_key, update_key = jax.random.split(step_key)
        batch = replay.sample(buffer, sample_key, agent.config.batch_size)
        return update(agent, batch, update_key)

    unroll = num_steps if agent.config.image_shape is not None and num_steps <= PIXEL_UNROLL else 1
    agent, metrics = jax.lax.scan(body, agent, jax.random.split(key, num_steps), unroll=unroll)
    return agent, jax.tree_util.tree_map(lambda m: m.mean(axis=0), metrics)
