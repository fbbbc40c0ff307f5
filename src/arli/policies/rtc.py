"""Real-time chunking (RTC): inference-time inpainting guidance for flow policies (docs/design.md section 4).

Conventions (the RTC Kinetix ones, shared with `policies/flow.py`): flow time `tau in [0, 1]`,
`tau = 0` is noise and `tau = 1` is data; `H` is the chunk length, `d` the inference delay in
steps and `e` the *execute horizon* (actions used per chunk). LeRobot's RTC module runs time the
other way and means something else by "execution horizon"; do not mix the two.

Prefix weights `W` over chunk positions `i` (RTC paper, "soft masking"; RTC Kinetix
`get_prefix_weights`), with `end = H - e` by default:

    W_i = 1                                  for i < d        (the frozen prefix)
    c_i = (end - i) / (end - d + 1)          for d <= i < end
    W_i = c_i                                 (linear)
    W_i = c_i * (exp(c_i) - 1) / (E - 1)      (exp; E = exp(1) is Euler's number, not e)
    W_i = 0                                  for i >= end     (and everywhere past the prefix
                                                               for `hard`)

For `H = 8`: exp d=1,e=4 -> [1, .488, .189, .041, 0, 0, 0, 0]; exp d=2,e=4 ->
[1, 1, .368, .077, 0, 0, 0, 0]; linear d=1,e=4 -> [1, .75, .5, .25, 0, 0, 0, 0].
With `d = e = 4, H = 8` the decay region `[d, end)` is empty and *every* schedule gives
`[1, 1, 1, 1, 0, 0, 0, 0]`: this is correct, not a bug (the paper's Kinetix setting makes soft and
hard masking coincide).

Guided Euler step: `x <- x + dt (v + lambda(tau) g)` with
`g = J_xhat(x)^T (W * (Y - xhat(x)))`, `xhat(x) = x + (1 - tau) v(x)`, one `jax.vjp` through the
velocity network, and `lambda = min(beta, (tau^2 + (1-tau)^2) / (tau (1-tau)))`. Prefix entries are
guided, never overwritten.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

SCHEDULES = ("exp", "linear", "hard")


@dataclasses.dataclass(frozen=True)
class RTCConfig:
    """Real-time chunking guidance during denoising (docs/design.md section 4)."""

    schedule: Literal["exp", "linear", "hard"] = "exp"
    """Prefix-weight schedule (`exp` is the paper's soft masking)."""
    beta: float = 5.0
    """Maximum guidance weight (5 Kinetix, 10 Aloha/real)."""
    end: int | None = None
    """Where the prefix weights reach 0 (default H - e)."""


def _is_concrete_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def prefix_weights(
    H: int, d: int | jax.Array, e: int | jax.Array, schedule: str = "exp", end=None
) -> jax.Array:
    """RTC prefix weights `W [H]` (docs/design.md section 4; RTC paper soft masking); `end = H - e` by default.

    `H` and `schedule` are static; `d`, `e`, `end` may be traced (e.g. a vmapped delay ablation),
    in which case only the static checks run.
    """
    if not _is_concrete_int(H) or H < 1:
        raise ValueError(f"prefix_weights: H={H!r} must be a positive int (the chunk length).")
    if schedule not in SCHEDULES:
        raise ValueError(f"prefix_weights: schedule={schedule!r}; choose one of {SCHEDULES}.")
    if _is_concrete_int(d) and not 0 <= d <= H:
        raise ValueError(f"prefix_weights: need 0 <= d <= H, got d={d}, H={H}.")
    if _is_concrete_int(e) and not 0 <= e <= H:
        raise ValueError(f"prefix_weights: need 0 <= e <= H, got e={e}, H={H}.")
    if end is None:
        end = H - e
    if _is_concrete_int(end):
        if not 0 <= end <= H:
            raise ValueError(f"prefix_weights: need 0 <= end <= H, got end={end}, H={H}.")
        if _is_concrete_int(d) and d > end:
            raise ValueError(
                f"prefix_weights: need d <= end, got d={d}, end={end} (H={H}, e={e}). With the "
                "default end = H - e this is the asynchronous constraint d + e <= H; lower d or "
                "e, or pass end explicitly."
            )
    i = jnp.arange(H, dtype=jnp.float32)  # [H]
    d = jnp.asarray(d, jnp.float32)
    end = jnp.asarray(end, jnp.float32)
    if schedule == "hard":
        w = (i < d).astype(jnp.float32)
    else:
        c = jnp.clip((end - i) / (end - d + 1.0), 0.0, 1.0)  # (0, 1) on the decay region
        if schedule == "exp":
            c = c * jnp.expm1(c) / (jnp.e - 1.0)
        w = jnp.where(i < d, 1.0, c)  # exactly 1 on the prefix
    return jnp.where(i >= end, 0.0, w)  # [H]


def guidance_weight(tau: float | jax.Array, beta: float) -> jax.Array:
    """RTC weight `min(beta, (tau^2 + (1-tau)^2) / (tau (1-tau)))`; `beta` at tau = 0, 1 (§4)."""
    tau = jnp.asarray(tau, jnp.float32)
    denom = tau * (1.0 - tau)
    safe = jnp.where(denom > 0, denom, 1.0)
    ratio = (tau**2 + (1.0 - tau) ** 2) / safe
    return jnp.where(denom > 0, jnp.minimum(beta, ratio), jnp.asarray(beta, jnp.float32))


@struct.dataclass
class Guidance:
    """RTC inpainting target for one chunk (docs/design.md section 4).

    `target` and `weights` are pytree leaves (vmappable per example); `beta` is a static,
    hashable field, so a different `beta` compiles a new program and a jitted sampler never sees
    it as a tracer.
    """

    target: jax.Array  # [H, A] Y: committed actions by absolute time (any value where W = 0)
    weights: jax.Array  # [H] W: prefix_weights(...) times "a committed action exists there"
    beta: float = struct.field(pytree_node=False, default=5.0)  # max guidance weight


def guided_velocity(
    velocity_fn: Callable[[jax.Array], jax.Array],
    x: jax.Array,
    tau: float | jax.Array,
    guidance: Guidance,
) -> jax.Array:
    """RTC guided velocity `v + lambda(tau) J_xhat^T (W * (Y - xhat))`, one vjp (docs/design.md section 4)."""

    def denoised(x_):  # xhat = x + (1 - tau) v(x): one-step estimate of the clean chunk
        v_ = velocity_fn(x_)
        return x_ + (1.0 - tau) * v_, v_

    xhat, vjp_fn, v = jax.vjp(denoised, x, has_aux=True)  # [..., H, A] each
    error = guidance.weights[..., None] * (guidance.target - xhat)  # [..., H, A]
    (g,) = vjp_fn(error.astype(xhat.dtype))
    return v + guidance_weight(tau, guidance.beta) * g
