"""Flow-matching action-chunk policy: encode / denoise / BC loss / save-load (docs/design.md section 4).

Time convention (RTC Kinetix): `tau in [0, 1]`, `tau = 0` noise, `tau = 1` data,
`x_tau = (1 - tau) w + tau A`; the network regresses `A - w`. Sampling is `K` Euler steps from
`x_0 = w` with `dt = 1/K` at `tau_k = k/K`, a deterministic function of `(obs, w)`.
The split `encode` (backbone, slow) / `denoise` (action expert, needs `w`) is what ARLI's timing
uses (docs/design.md section 2). Models that run time the other way (pi0/openpi) flip it in their adapter.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any, Callable

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx

from arli.checkpoint import atomic_write_bytes
from arli.nn import MLP, ConvEncoder
from arli.policies import rtc

FORMAT = "arli-flow-policy"
VERSION = 1
ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "gelu": jax.nn.gelu,
    "relu": jax.nn.relu,
    "silu": jax.nn.silu,
    "tanh": jnp.tanh,
}
_TIME_FREQS = 2.0 ** np.arange(4)  # time features: tau, sin/cos(pi f tau)
TIME_DIM = 1 + 2 * len(_TIME_FREQS)
PREDICTIONS = ("velocity", "action")
MIN_REMAINING = 0.05  # "action" prediction: 1 - tau is floored here when the chunk becomes a velocity


@dataclasses.dataclass(frozen=True)
class FlowPolicyConfig:
    """Architecture and sampler of a `FlowPolicy` (saved beside its parameters)."""

    obs_dim: int
    """Size of the flat observation vector."""
    action_dim: int
    """Size of one action `a_i` (the chunk is `[H, action_dim]`)."""
    H: int = 8
    """Chunk length (actions predicted per inference call)."""
    hidden: int = 256
    """Width of the hidden layers of the backbone and the action expert."""
    depth: int = 3
    """Number of hidden layers of the backbone and of the action expert."""
    context_dim: int = 128
    """Size of the backbone output `context` that the action expert conditions on."""
    num_steps: int = 5
    """Number of Euler steps `K` of the sampler (5 Kinetix, 10 Aloha/real)."""
    activation: str = "gelu"
    """Hidden activation, one of gelu, relu, silu, tanh."""
    image_shape: tuple[int, int, int] | None = None
    """(H, W, C) if the observation starts with an image: its first H*W*C entries are the image in
    [0, 1] (row-major, channels last), read by a CNN backbone (`arli.nn.ConvEncoder`) whose
    features join the rest of the observation (proprioception) before the backbone MLP."""
    cnn_filters: int = 32
    """Channels of each convolution of the image backbone."""
    cnn_layers: int = 4
    """3x3 convolutions of the image backbone."""
    cnn_features: int = 64
    """Size of the image backbone's feature vector."""
    cnn_strided: int = 1
    """Leading convolutions of the image backbone with stride 2 (the rest stride 1)."""
    action_loc: tuple[float, ...] | None = None
    """Per-dimension action offset: the flow runs on `(a - action_loc) / action_scale` (e.g. the
    demonstrations' mean and std, for joint targets of very different ranges); None: identity.
    Chunks, BC targets and RTC's committed actions are in the env's units outside the flow."""
    action_scale: tuple[float, ...] | None = None
    """Per-dimension action scale (> 0), with `action_loc`."""
    prediction: str = "velocity"
    """What the action expert outputs: "velocity" (`A - w`, RTC's Kinetix policies) or "action"
    (the clean chunk `A_hat`, turned into the velocity `(A_hat - x_tau) / (1 - tau)`). Both train
    on the same velocity loss and sample by the same Euler steps. "action" suits chunks larger
    than the expert's width: a velocity must carry the noise `w` in every direction of the chunk
    (H x A of them), which an expert narrower than that cannot pass through, while a clean chunk
    lies close to a low-dimensional set."""

    def __post_init__(self):
        if self.image_shape is not None:
            object.__setattr__(self, "image_shape", tuple(int(x) for x in self.image_shape))
            if len(self.image_shape) != 3 or int(np.prod(self.image_shape)) > self.obs_dim:
                raise ValueError(f"FlowPolicyConfig.image_shape={self.image_shape}: give (H, W, C) with H*W*C <= "
                                 f"obs_dim={self.obs_dim}.")
        for name in ("obs_dim", "action_dim", "H", "hidden", "depth", "context_dim", "num_steps", "cnn_filters", "cnn_layers",
                     "cnn_features", "cnn_strided"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"FlowPolicyConfig.{name}={v!r}: set it to a positive int.")
        if self.cnn_strided > self.cnn_layers:
            raise ValueError(f"FlowPolicyConfig.cnn_strided={self.cnn_strided} exceeds cnn_layers={self.cnn_layers}; "
                             "lower cnn_strided or add layers.")
        if (self.action_loc is None) != (self.action_scale is None):
            raise ValueError("FlowPolicyConfig: give action_loc and action_scale together (or neither).")
        if self.action_loc is not None:
            object.__setattr__(self, "action_loc", tuple(float(x) for x in self.action_loc))
            object.__setattr__(self, "action_scale", tuple(float(x) for x in self.action_scale))
            if len(self.action_loc) != self.action_dim or len(self.action_scale) != self.action_dim \
                    or min(self.action_scale) <= 0:
                raise ValueError(f"FlowPolicyConfig: action_loc and action_scale need {self.action_dim} values, "
                                 "the scales > 0.")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"FlowPolicyConfig.prediction={self.prediction!r}: choose one of {list(PREDICTIONS)}.")
        if self.activation not in ACTIVATIONS:
            raise ValueError(
                f"FlowPolicyConfig.activation={self.activation!r}: choose one of "
                f"{sorted(ACTIVATIONS)}."
            )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of all fields (msgpack-ready too: the image shape as a list)."""
        d = dataclasses.asdict(self)
        for k in ("image_shape", "action_loc", "action_scale"):
            if d[k] is not None:
                d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FlowPolicyConfig:
        """Inverse of `to_dict`; missing optional fields take defaults, unknown ones raise."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(
                f"FlowPolicyConfig.from_dict: unknown fields {unknown}; known: {sorted(names)}."
            )
        return cls(**d)


def time_features(tau: jax.Array) -> jax.Array:
    """Fourier features of flow time: `[..., TIME_DIM]`."""
    tau = jnp.asarray(tau, jnp.float32)[..., None]  # [..., 1]
    ang = jnp.pi * tau * jnp.asarray(_TIME_FREQS, jnp.float32)  # [..., F]
    return jnp.concatenate([tau, jnp.sin(ang), jnp.cos(ang)], axis=-1)


class FlowPolicy(nnx.Module):
    """MLP backbone `encode` and MLP action expert `velocity` (docs/design.md section 4)."""

    def __init__(self, config: FlowPolicyConfig, *, rngs: nnx.Rngs):
        c, act = config, ACTIVATIONS[config.activation]
        self.config = c
        self.cnn = None if c.image_shape is None else ConvEncoder(
            c.image_shape, c.cnn_features, rngs=rngs, filters=c.cnn_filters, layers=c.cnn_layers, strided=c.cnn_strided)
        in_dim = c.obs_dim if c.image_shape is None else c.cnn_features + c.obs_dim - int(np.prod(c.image_shape))
        self.backbone = MLP(in_dim, c.hidden, c.depth, c.context_dim, rngs=rngs, activation=act)
        self.expert = MLP(
            c.context_dim + c.H * c.action_dim + TIME_DIM, c.hidden, c.depth, c.H * c.action_dim,
            rngs=rngs, activation=act,
        )

    def encode(self, obs: jax.Array) -> jax.Array:
        """Backbone: obs `[..., obs_dim]` -> context `[..., context_dim]`."""
        if self.cnn is not None:
            n = int(np.prod(self.config.image_shape))
            image = obs[..., :n].reshape(obs.shape[:-1] + self.config.image_shape)
            obs = jnp.concatenate([self.cnn(image), obs[..., n:]], axis=-1)
        return self.backbone(obs)

    def velocity(self, context: jax.Array, x: jax.Array, tau: jax.Array | float) -> jax.Array:
        """Action expert: `(context [..., C], x [..., H, A], tau [...]) -> v [..., H, A]` (from the
        predicted clean chunk if `config.prediction == "action"`)."""
        c = self.config
        batch = x.shape[:-2]
        tf = jnp.broadcast_to(time_features(tau), batch + (TIME_DIM,))
        context = jnp.broadcast_to(context, batch + context.shape[-1:])
        h = jnp.concatenate([context, x.reshape(batch + (c.H * c.action_dim,)), tf], axis=-1)
        out = self.expert(h).reshape(batch + (c.H, c.action_dim))
        if c.prediction == "velocity":
            return out
        remaining = jnp.maximum(1.0 - jnp.broadcast_to(jnp.asarray(tau, x.dtype), batch), MIN_REMAINING)
        return (out - x) / remaining[..., None, None]


def denoise(
    policy: FlowPolicy, context: jax.Array, w: jax.Array, guidance: rtc.Guidance | None = None
) -> jax.Array:
    """K Euler steps from `x_0 = w` (docs/design.md section 4), RTC-guided if `guidance` (§4) -> `[H, A]`
    (in the env's units: the flow's `action_loc` / `action_scale` are undone at the end, and RTC's
    target is brought into the flow's units first)."""
    K = policy.config.num_steps
    dt = 1.0 / K
    loc, scale = action_affine(policy.config)
    if guidance is not None and loc is not None:
        guidance = guidance.replace(target=(guidance.target - loc) / scale)

    def step(k, x):  # x [..., H, A]
        tau = k * dt
        if guidance is None:
            v = policy.velocity(context, x, tau)
        else:
            v = rtc.guided_velocity(lambda x_: policy.velocity(context, x_, tau), x, tau, guidance)
        return x + dt * v

    x = jax.lax.fori_loop(0, K, step, jnp.asarray(w, jnp.float32))
    return x if loc is None else loc + scale * x


def action_affine(config: FlowPolicyConfig) -> tuple[jax.Array | None, jax.Array | None]:
    """(action_loc, action_scale) as arrays `[A]`, or (None, None) for the identity."""
    if config.action_loc is None:
        return None, None
    return jnp.asarray(config.action_loc, jnp.float32), jnp.asarray(config.action_scale, jnp.float32)


def sample(
    policy: FlowPolicy, obs: jax.Array, w: jax.Array, guidance: rtc.Guidance | None = None
) -> jax.Array:
    """`denoise(policy, encode(obs), w, guidance)`: a deterministic function of `(obs, w)`."""
    return denoise(policy, policy.encode(obs), w, guidance)


def bc_loss(
    policy: FlowPolicy, obs: jax.Array, chunk: jax.Array, key: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
    """Flow-matching loss `E|v(x_tau, tau) - (A - w)|^2`, obs `[B, O]`, chunk `[B, H, A]` (§3).

    `mask [B, H]` (False where a chunk runs past its episode's end, `arli.pretrain.demos`) drops
    those positions from the loss: the mean runs over the valid positions only, so padding never
    becomes a regression target.
    """
    loc, scale = action_affine(policy.config)
    if loc is not None:
        chunk = (chunk - loc) / scale
    key_w, key_tau = jax.random.split(key)
    w = jax.random.normal(key_w, chunk.shape, chunk.dtype)  # [B, H, A]
    tau = jax.random.uniform(key_tau, chunk.shape[:1], chunk.dtype)  # [B]
    x = (1.0 - tau[:, None, None]) * w + tau[:, None, None] * chunk
    v = policy.velocity(policy.encode(obs), x, tau)
    err = jnp.mean((v - (chunk - w)) ** 2, axis=-1)  # [B, H]
    if mask is None:
        return jnp.mean(err)
    m = jnp.asarray(mask, err.dtype)
    return jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1.0)


def _check_data(config: FlowPolicyConfig, obs: np.ndarray, chunks: np.ndarray, mask: np.ndarray) -> None:
    c = config
    if obs.ndim != 2 or obs.shape[1] != c.obs_dim:
        raise ValueError(
            f"obs has shape {obs.shape} but FlowPolicyConfig.obs_dim={c.obs_dim}; "
            f"pass obs as [N, {c.obs_dim}] or change obs_dim."
        )
    if chunks.ndim != 3 or chunks.shape[1:] != (c.H, c.action_dim):
        raise ValueError(
            f"chunks has shape {chunks.shape} but FlowPolicyConfig.H={c.H}, "
            f"action_dim={c.action_dim}; pass chunks as [N, {c.H}, {c.action_dim}] "
            "or change the config."
        )
    if obs.shape[0] != chunks.shape[0] or obs.shape[0] == 0:
        raise ValueError(
            f"obs has {obs.shape[0]} rows and chunks {chunks.shape[0]}; need the same N >= 1."
        )
    if mask.shape != chunks.shape[:2]:
        raise ValueError(f"mask has shape {mask.shape}; pass it as [N, H] = {chunks.shape[:2]} like the chunks.")


def _bc_batches(n: int, bs: int, shuffle_rng, epoch) -> jax.Array:
    """An epoch's minibatch rows `[n // bs, bs]` (the remainder is dropped per epoch; reshuffling
    covers it across epochs)."""
    nb = n // bs
    return jax.random.permutation(jax.random.fold_in(shuffle_rng, epoch), n)[: nb * bs].reshape(nb, bs)


def _bc_optimizer(lr: float, decay_steps: int) -> optax.GradientTransformation:
    """Adam at `lr`, cosine-decayed to 1% of it over `decay_steps` Adam steps (0: constant)."""
    return optax.adam(optax.cosine_decay_schedule(lr, decay_steps, alpha=0.01) if decay_steps else lr)


def _bc_update(graphdef, opt, obs, chunks, mask, loss_rng, epoch, nb, carry, inp):
    """One Adam step of BC on the rows `idx`; step `step` of the epoch draws its flow noise and
    times from `fold_in(loss_rng, epoch * nb + step)`."""
    params, opt_state = carry
    idx, step = inp  # [bs], []
    key = jax.random.fold_in(loss_rng, epoch * nb + step)
    loss_fn = lambda p: bc_loss(nnx.merge(graphdef, p), obs[idx], chunks[idx], key, mask[idx])
    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = _bc_optimizer(*opt).update(grads, opt_state, params)
    return (optax.apply_updates(params, updates), opt_state), loss


@functools.partial(jax.jit, static_argnames=("graphdef", "opt", "bs"))
def _bc_epoch(graphdef, params, opt_state, obs, chunks, mask, shuffle_rng, loss_rng, epoch, *, opt, bs):
    """One shuffled epoch of Adam steps in a scan; module-level so equal setups share a compile."""
    batches = _bc_batches(obs.shape[0], bs, shuffle_rng, epoch)
    nb = batches.shape[0]
    update = functools.partial(_bc_update, graphdef, opt, obs, chunks, mask, loss_rng, epoch, nb)
    (params, opt_state), losses = jax.lax.scan(update, (params, opt_state), (batches, jnp.arange(nb)))
    return params, opt_state, losses.mean()


@functools.partial(jax.jit, static_argnames=("graphdef", "opt", "nb"), donate_argnums=1)
def _bc_step(graphdef, carry, obs, chunks, mask, loss_rng, epoch, idx, step, *, opt, nb):
    """`_bc_epoch`'s step `step` as its own program (image policies; see `train_bc`)."""
    return _bc_update(graphdef, opt, obs, chunks, mask, loss_rng, epoch, nb, carry, (idx, step))


def _bc_epoch_stepwise(graphdef, params, opt_state, obs, chunks, mask, shuffle_rng, loss_rng, epoch, *, opt, bs):
    """`_bc_epoch` with one program call per step: XLA on CPU runs convolutions inside a loop about
    9x slower than at a program's top level, so an image backbone trains step by step."""
    batches = _bc_batches(obs.shape[0], bs, shuffle_rng, epoch)
    nb = batches.shape[0]
    carry, losses = (params, opt_state), []
    for step in range(nb):
        carry, loss = _bc_step(graphdef, carry, obs, chunks, mask, loss_rng, epoch, batches[step], step, opt=opt, nb=nb)
        losses.append(loss)
    return carry[0], carry[1], jnp.mean(jnp.stack(losses))


def train_bc(
    config: FlowPolicyConfig,
    obs,
    chunks,
    *,
    mask=None,
    seed: int,
    epochs: int,
    batch_size: int = 256,
    lr: float = 3e-4,
    lr_decay: bool = False,
    progress: bool = True,
    on_epoch: Callable[[int, FlowPolicy], None] | None = None,
) -> tuple[FlowPolicy, list[float]]:
    """BC by flow matching with Adam (docs/design.md section 4); returns (policy, per-epoch mean losses).

    `mask [N, H]` marks the chunk positions that hold real actions (None: all); the others are left
    out of the loss (`bc_loss`). `lr_decay` decays the learning rate by a cosine to 1% of `lr` over
    the run's Adam steps (the last epochs refine what the first found). `on_epoch(epoch, policy)` sees the policy after each epoch
    (1-based), e.g. to keep snapshots of an early-stopped checkpoint.
    """
    obs, chunks = np.asarray(obs, np.float32), np.asarray(chunks, np.float32)
    mask = np.ones(chunks.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    _check_data(config, obs, chunks, mask)
    if epochs < 0 or batch_size < 1:
        raise ValueError(
            f"train_bc: need epochs >= 0 and batch_size >= 1, got {epochs}, {batch_size}."
        )
    n = obs.shape[0]
    bs = min(batch_size, n)
    root = jax.random.key(seed)
    init_key, shuffle_rng, loss_rng = (jax.random.fold_in(root, i) for i in range(3))
    policy = FlowPolicy(config, rngs=nnx.Rngs(params=init_key))
    graphdef, params = nnx.split(policy)
    opt = (float(lr), epochs * (n // bs) if lr_decay else 0)
    opt_state = _bc_optimizer(*opt).init(params)
    obs_d, chunks_d, mask_d = jnp.asarray(obs), jnp.asarray(chunks), jnp.asarray(mask)

    history: list[float] = []
    from arli.progress import track

    with track("train/bc", epochs, enabled=progress) as bar:
        for epoch in range(epochs):
            params, opt_state, loss = (_bc_epoch if config.image_shape is None else _bc_epoch_stepwise)(
                graphdef, params, opt_state, obs_d, chunks_d, mask_d, shuffle_rng, loss_rng, epoch,
                opt=opt, bs=bs,
            )
            history.append(float(loss))
            bar.update(advance=1, info=f"loss={history[-1]:.4f}")
            if on_epoch is not None:
                on_epoch(epoch + 1, nnx.merge(graphdef, params))
    return nnx.merge(graphdef, params), history


def _flatten(tree: dict, prefix: tuple = ()) -> dict[tuple, Any]:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten(v, prefix + (str(k),)))
        else:
            out[prefix + (str(k),)] = v
    return out


def _params_dict(policy: FlowPolicy) -> dict:
    """Nested dict (string keys) of numpy arrays from `nnx.state(policy)`."""
    pure = nnx.to_pure_dict(nnx.state(policy))

    def conv(t):
        return {str(k): conv(v) for k, v in t.items()} if isinstance(t, dict) else np.asarray(t)

    return conv(pure)


def save_policy(path: str | os.PathLike, policy: FlowPolicy, meta: dict | None = None) -> None:
    """Write config, `meta` and params to ONE flax-msgpack file, atomically (tmp + os.replace)."""
    path = os.fspath(path)
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "config": policy.config.to_dict(),
        "meta": {} if meta is None else dict(meta),
        "params": _params_dict(policy),
    }
    atomic_write_bytes(path, flax.serialization.msgpack_serialize(payload))


def load_policy(path: str | os.PathLike) -> tuple[FlowPolicy, dict]:
    """Inverse of `save_policy`: (policy, meta); clear errors for missing or mismatched files."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"No flow policy file at {path!r}. Create one with `arli train-base ...` "
            "(or arli.policies.flow.save_policy)."
        )
    with open(path, "rb") as f:
        raw = f.read()
    try:
        payload = flax.serialization.msgpack_restore(raw)
    except Exception as err:
        raise ValueError(
            f"{path!r} is not a flax-msgpack {FORMAT} file ({type(err).__name__}: {err})."
        ) from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(
            f"{path!r} has format {got!r}, expected {FORMAT!r}; was it written by save_policy?"
        )
    if payload.get("version") != VERSION:
        raise ValueError(
            f"{path!r} has {FORMAT} version {payload.get('version')!r}; "
            f"this arli reads version {VERSION}."
        )
    try:
        config = FlowPolicyConfig.from_dict(dict(payload["config"]))
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path!r}: bad FlowPolicyConfig in file: {err}") from err
    policy = nnx.eval_shape(lambda: FlowPolicy(config, rngs=nnx.Rngs(0)))  # abstract, no init cost
    state = nnx.state(policy)
    pure_abstract = nnx.to_pure_dict(state)  # nested dict of ShapeDtypeStruct (keys may be ints)
    key_paths = [kp for kp, _ in jax.tree_util.tree_flatten_with_path(pure_abstract)[0]]
    want = {
        tuple(str(k.key) for k in kp): leaf
        for kp, leaf in jax.tree_util.tree_flatten_with_path(pure_abstract)[0]
    }
    got = _flatten(payload.get("params") or {})
    if set(want) != set(got):
        missing = sorted("/".join(k) for k in set(want) - set(got))[:5]
        extra = sorted("/".join(k) for k in set(got) - set(want))[:5]
        raise ValueError(
            f"{path!r}: parameters do not match its config: missing {missing}, unexpected {extra}."
        )
    bad = [
        f"{'/'.join(k)}: file {np.shape(got[k])} {np.asarray(got[k]).dtype} vs config "
        f"{want[k].shape} {want[k].dtype}"
        for k in sorted(want)
        if np.shape(got[k]) != want[k].shape or np.asarray(got[k]).dtype != want[k].dtype
    ]
    if bad:
        raise ValueError(f"{path!r}: parameter shapes/dtypes do not match its config: {bad[:5]}.")
    leaves = [jnp.asarray(got[tuple(str(k.key) for k in kp)]) for kp in key_paths]
    pure = jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(pure_abstract), leaves)
    nnx.replace_by_pure_dict(state, pure)
    nnx.update(policy, state)
    return policy, dict(payload.get("meta") or {})
