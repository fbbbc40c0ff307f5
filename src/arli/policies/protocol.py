"""The base-policy protocol of the runtime: `encode(obs) -> context`, `denoise(context, w, guidance)
-> chunk`, plus metadata (docs/design.md section 8).

The split is what ARLI's timing needs (docs/design.md section 2): the backbone (`encode`, slow) runs on
`s_{t-d}` as soon as a chunk is due, the action expert (`denoise`, fast) runs once `pi_rl` has chosen
the noise `w`. Everything crossing the protocol is numpy (or an opaque context), so a backend can be
arli's flow policy in this process (`FlowBackend`), a VLA in its own process behind the policy server
(`arli.policies.remote.RemoteBackend`), or either with an emulated latency (`SlowBackend`).

Conventions every backend shares (recorded in `PolicyMetadata`):
- the noise handed to `denoise` is the flow sampler's initial state `x_0 = w`, shape `[H, A]`
  (DSRL's repeated `[A]` noise is expanded by the caller with `arli.agents.dsrl.to_chunk_noise`);
- flow time runs `tau = 0` noise -> `tau = 1` data (RTC Kinetix; pi0/openpi adapters flip it);
- RTC guidance is an `arli.policies.rtc.Guidance`: the target `[H, A]` by absolute time, the prefix
  weights `[H]` (zero where nothing is committed) and the static `beta`.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from arli.policies import flow, rtc

TIME_CONVENTION = "tau=0 noise, tau=1 data"


@dataclasses.dataclass(frozen=True)
class PolicyMetadata:
    """What a client must know about a base policy before calling it (sent first by the server)."""

    H: int
    """Chunk length: actions per `denoise` call."""
    action_dim: int
    """Size of one action; a chunk is `[H, action_dim]`."""
    obs_shape: tuple[int, ...]
    """Shape of the observation `encode` takes (flat vectors for arli's flow policies); with
    `obs_features`, the shape of its state vector."""
    obs_dtype: str = "float32"
    """Dtype of the observation."""
    obs_features: dict[str, dict] = dataclasses.field(default_factory=dict)
    """Empty: the observation is one array of `obs_shape`. Else it is a map `{key: value}` with these
    keys, each `{"shape": [...], "dtype": ...}` (a VLA: state, camera frames as uint8 `[h, w, 3]`,
    and `"task"` of dtype `"str"`, which may be left out for the server's default task)."""
    noise_shape: tuple[int, ...] = ()
    """Shape of the noise `w` (`x_0`) `denoise` takes; `(H, action_dim)` when left empty."""
    time_convention: str = TIME_CONVENTION
    """Flow-time convention of `denoise`; arli's is tau=0 noise."""
    num_steps: int = 5
    """Euler steps of the sampler."""
    step_time_s: float | None = None
    """Control period the chunks were trained for, in seconds (None: simulator steps, any rate)."""
    name: str = ""
    """What is served (a file name or model id), for logs."""

    def __post_init__(self):
        if self.H < 1 or self.action_dim < 1:
            raise ValueError(f"PolicyMetadata needs H >= 1 and action_dim >= 1, got H={self.H}, action_dim={self.action_dim}")
        if not self.noise_shape:
            object.__setattr__(self, "noise_shape", (self.H, self.action_dim))
        object.__setattr__(self, "obs_shape", tuple(int(x) for x in self.obs_shape))
        object.__setattr__(self, "noise_shape", tuple(int(x) for x in self.noise_shape))
        object.__setattr__(self, "obs_features", {str(k): {"shape": [int(x) for x in f["shape"]], "dtype": str(f["dtype"])}
                                                  for k, f in self.obs_features.items()})

    @property
    def chunk_shape(self) -> tuple[int, int]:
        """Shape of one chunk, `(H, action_dim)`."""
        return (self.H, self.action_dim)

    def to_dict(self) -> dict[str, Any]:
        """A msgpack/JSON-ready dict (lists for shapes)."""
        d = dataclasses.asdict(self)
        d["obs_shape"], d["noise_shape"] = list(self.obs_shape), list(self.noise_shape)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PolicyMetadata:
        """Inverse of `to_dict`; unknown keys (a newer server) are ignored, missing required ones raise."""
        names = {f.name for f in dataclasses.fields(cls)}
        missing = {"H", "action_dim", "obs_shape"} - set(d)
        if missing:
            raise ValueError(f"policy metadata lacks {sorted(missing)}; is the server an arli policy server?")
        return cls(**{k: (tuple(v) if k.endswith("_shape") else v) for k, v in d.items() if k in names})


@runtime_checkable
class BasePolicy(Protocol):
    """A chunking flow policy split into backbone and action expert (module docstring)."""

    metadata: PolicyMetadata

    def encode(self, obs: np.ndarray | dict[str, Any]) -> Any:
        """Backbone on one observation (an array, or a map for `obs_features`) -> an opaque context
        (blocks until it is computed)."""
        ...

    def denoise(self, context: Any, w: np.ndarray, guidance: rtc.Guidance | None = None) -> np.ndarray:
        """Action expert from noise `w [H, A]`, RTC-guided if `guidance` -> chunk `[H, A]` float32."""
        ...

    def warmup(self, beta: float | None = None) -> None:
        """Run every program once (plain and, with `beta`, guided) so later calls exclude compilation."""
        ...


class BackendError(RuntimeError):
    """A backend could not answer one call (a policy server's error reply): that call is lost, the
    backend still serves the next."""


def check_finite(name: str, a: np.ndarray) -> None:
    """A ValueError if a float array holds NaN or inf (nothing non-finite reaches a policy or a robot)."""
    if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
        bad = int(a.size - np.isfinite(a).sum())
        raise ValueError(f"{name} holds {bad} non-finite value{'s' if bad != 1 else ''} (NaN or inf); send finite numbers")


def check_obs(meta: PolicyMetadata, obs: Any) -> np.ndarray | dict[str, Any]:
    """`obs` as an array of the metadata's shape and dtype (or, with `obs_features`, a map of such
    arrays and the task string), or a ValueError saying what was expected."""
    if meta.obs_features:
        return _check_obs_map(meta.obs_features, obs)
    a = np.asarray(obs)
    if a.shape != meta.obs_shape:
        raise ValueError(f"obs has shape {a.shape}, the policy takes {meta.obs_shape}")
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise ValueError(f"obs has dtype {a.dtype}, the policy takes real numbers ({meta.obs_dtype})")
    check_finite("obs", a)
    return a.astype(meta.obs_dtype, copy=False)


def _check_obs_map(features: dict[str, dict], obs: Any) -> dict[str, Any]:
    if not isinstance(obs, dict):
        raise ValueError(f"obs must be a map with keys {sorted(features)}, got {type(obs).__name__}")
    extra = sorted(set(map(str, obs)) - set(features))
    if extra:
        raise ValueError(f"obs has keys {extra} the policy does not take; it takes {sorted(features)}")
    out: dict[str, Any] = {}
    for key, f in features.items():
        if f["dtype"] == "str":
            if key in obs and not isinstance(obs[key], str):
                raise ValueError(f"obs[{key!r}] must be a string, got {type(obs[key]).__name__}")
            if key in obs:
                out[key] = obs[key]
            continue
        if key not in obs:
            raise ValueError(f"obs lacks {key!r} of shape {tuple(f['shape'])} ({f['dtype']})")
        a = np.asarray(obs[key])
        if a.shape != tuple(f["shape"]) or not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
            raise ValueError(f"obs[{key!r}] has shape {a.shape} and dtype {a.dtype}, the policy takes "
                             f"{tuple(f['shape'])} ({f['dtype']})")
        check_finite(f"obs[{key!r}]", a)
        out[key] = a.astype(f["dtype"], copy=False)
    return out


def example_obs(meta: PolicyMetadata) -> np.ndarray | dict[str, Any]:
    """An observation of the policy's shapes, all zeros (a map without the task for `obs_features`)."""
    if meta.obs_features:
        return {k: np.zeros(f["shape"], f["dtype"]) for k, f in meta.obs_features.items() if f["dtype"] != "str"}
    return np.zeros(meta.obs_shape, meta.obs_dtype)


def as_wire_obs(obs: Any) -> np.ndarray | dict[str, Any]:
    """An observation as it crosses the wire: an array, or a map of arrays and strings."""
    if isinstance(obs, dict):
        return {str(k): (v if isinstance(v, str) else np.asarray(v)) for k, v in obs.items()}
    return np.asarray(obs)


def check_noise(meta: PolicyMetadata, w: Any) -> np.ndarray:
    """`w` as a float32 array of the metadata's noise shape, or a ValueError."""
    a = np.asarray(w)
    if a.shape != meta.noise_shape or not np.issubdtype(a.dtype, np.floating):
        raise ValueError(f"noise w has shape {a.shape} and dtype {a.dtype}, the policy takes float {meta.noise_shape}")
    check_finite("noise w", a)
    return a.astype(np.float32, copy=False)


def check_guidance(meta: PolicyMetadata, target: Any, weights: Any, beta: Any) -> rtc.Guidance:
    """An RTC guidance from wire values, or a ValueError naming the wrong part."""
    y, wt = np.asarray(target), np.asarray(weights)
    if y.shape != meta.chunk_shape or not np.issubdtype(y.dtype, np.floating):
        raise ValueError(f"rtc_target has shape {y.shape} and dtype {y.dtype}, expected float {meta.chunk_shape}")
    if wt.shape != (meta.H,) or not np.issubdtype(wt.dtype, np.floating):
        raise ValueError(f"rtc_weights has shape {wt.shape} and dtype {wt.dtype}, expected float ({meta.H},)")
    if isinstance(beta, bool) or not isinstance(beta, (int, float, np.floating, np.integer)) or not 0 < beta < math.inf:
        raise ValueError(f"rtc_beta must be a positive finite number, got {beta!r}")
    check_finite("rtc_target", y)
    check_finite("rtc_weights", wt)
    return rtc.Guidance(target=y.astype(np.float32), weights=wt.astype(np.float32), beta=float(beta))


class FlowBackend:
    """An arli `FlowPolicy` in this process: jit-compiled `encode` and `denoise` (plain and guided).

    The policy's parameters are an explicit argument of the compiled programs (never baked into
    them); the graph definition is static.
    """

    def __init__(self, policy: flow.FlowPolicy, name: str = "", step_time_s: float | None = None):
        c = policy.config
        self.metadata = PolicyMetadata(
            H=c.H, action_dim=c.action_dim, obs_shape=(c.obs_dim,), num_steps=c.num_steps,
            step_time_s=step_time_s, name=name,
        )
        self._graphdef, self._params = nnx.split(policy)
        g = self._graphdef
        self._encode = jax.jit(lambda p, obs: nnx.merge(g, p).encode(obs))
        self._denoise = jax.jit(lambda p, ctx, w: flow.denoise(nnx.merge(g, p), ctx, w))
        # beta is an argument of the program, not a constant of it: any beta runs the one compiled program
        self._denoise_rtc = jax.jit(lambda p, ctx, w, y, wt, beta: flow.denoise(nnx.merge(g, p), ctx, w, rtc.Guidance(y, wt, beta)))

    def encode(self, obs: np.ndarray) -> jax.Array:
        """Backbone context `[context_dim]` of one observation (blocks until computed)."""
        obs = check_obs(self.metadata, obs)
        return jax.block_until_ready(self._encode(self._params, jnp.asarray(obs)))

    def denoise(self, context: jax.Array, w: np.ndarray, guidance: rtc.Guidance | None = None) -> np.ndarray:
        """Chunk `[H, A]` from noise `w [H, A]`, RTC-guided if `guidance` (docs/design.md section 4)."""
        w = jnp.asarray(check_noise(self.metadata, w))
        if guidance is None:
            out = self._denoise(self._params, context, w)
        else:
            out = self._denoise_rtc(self._params, context, w, jnp.asarray(guidance.target, jnp.float32),
                                    jnp.asarray(guidance.weights, jnp.float32), jnp.float32(guidance.beta))
        return np.asarray(out, np.float32)

    def warmup(self, beta: float | None = None) -> None:
        """Compile encode and denoise (guided too when `beta` is given) on zero inputs."""
        m = self.metadata
        ctx = self.encode(np.zeros(m.obs_shape, m.obs_dtype))
        self.denoise(ctx, np.zeros(m.noise_shape, np.float32))
        if beta is not None:
            self.denoise(ctx, np.zeros(m.noise_shape, np.float32),
                         rtc.Guidance(np.zeros(m.chunk_shape, np.float32), np.zeros(m.H, np.float32), float(beta)))


def with_latency(backend: BasePolicy, encode_ms: float = 0.0) -> BasePolicy:
    """`backend` with `encode_ms` added to every encode (`SlowBackend`), or as it is for 0."""
    return SlowBackend(backend, encode_ms=encode_ms) if encode_ms else backend


class WrappedBackend:
    """Another backend with one thing changed (the subclasses below); every call they leave alone,
    and any other attribute (a remote backend's `reconnect`, `close`), is the inner backend's."""

    def __init__(self, inner: BasePolicy):
        self.inner, self.metadata = inner, inner.metadata

    def encode(self, obs: Any) -> Any:
        """The inner encode."""
        return self.inner.encode(obs)

    def denoise(self, context: Any, w: np.ndarray, guidance: rtc.Guidance | None = None) -> np.ndarray:
        """The inner denoise."""
        return self.inner.denoise(context, w, guidance)

    def warmup(self, beta: float | None = None) -> None:
        """Warm up the inner backend."""
        self.inner.warmup(beta)

    def __getattr__(self, name: str):
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)


class SlowBackend(WrappedBackend):
    """Another backend with added latency per call: emulates a VLA backbone (e.g. 80 ms at 50 Hz is
    d = 4) or a slow action expert, for timing tests and benchmarks; its warm-up runs without it."""

    def __init__(self, inner: BasePolicy, encode_ms: float = 0.0, denoise_ms: float = 0.0):
        if encode_ms < 0 or denoise_ms < 0:
            raise ValueError(f"added latencies must be >= 0 ms, got encode_ms={encode_ms}, denoise_ms={denoise_ms}")
        super().__init__(inner)
        self.encode_ms, self.denoise_ms = float(encode_ms), float(denoise_ms)

    def encode(self, obs: np.ndarray) -> Any:
        """The inner encode, then `encode_ms` more."""
        ctx = self.inner.encode(obs)
        time.sleep(self.encode_ms / 1000.0)
        return ctx

    def denoise(self, context: Any, w: np.ndarray, guidance: rtc.Guidance | None = None) -> np.ndarray:
        """The inner denoise, then `denoise_ms` more."""
        out = self.inner.denoise(context, w, guidance)
        time.sleep(self.denoise_ms / 1000.0)
        return out


class ViewBackend(WrappedBackend):
    """A backend that takes a map of features (a VLA: one camera as uint8 `[h, w, 3]`, the state, the
    task) driven with an image env's flat view vectors (`arli.envs.base`: the `image_shape` image in
    [0, 1], row-major, channels last, first; then the state): each vector is split, the image
    rounded to uint8 and the map built with `task` (None: the server's default task). Its metadata
    is the inner one's with the flat `obs_shape` and no `obs_features`, so the engine, the checks
    and pi_rl see the vector a flow policy would."""

    def __init__(self, inner: BasePolicy, image_shape: tuple[int, int, int] | None, task: str | None = None):
        from arli.config import ConfigError

        m = inner.metadata
        cams = [k for k, f in m.obs_features.items() if f["dtype"] == "uint8"]
        states = [k for k, f in m.obs_features.items() if f["dtype"] not in ("uint8", "str")]
        if image_shape is None:
            raise ConfigError(f"{m.name or 'the policy'} takes camera frames {cams} but the robot gives no image; "
                              f"run it on an image env (e.g. --env aloha/transfer_cube)")
        if len(cams) != 1 or len(states) != 1 or tuple(m.obs_features[cams[0]]["shape"]) != tuple(image_shape):
            raise ConfigError(f"{m.name or 'the policy'} takes {m.obs_features}; an image env's view gives one "
                              f"{tuple(image_shape)} camera frame and one state vector")
        super().__init__(inner)
        self.task, self.image_shape = task, tuple(image_shape)
        self.camera, self.state = cams[0], states[0]
        self._pixels = int(np.prod(image_shape))
        state_dim = int(np.prod(m.obs_features[self.state]["shape"]))
        self.metadata = dataclasses.replace(m, obs_shape=(self._pixels + state_dim,), obs_features={})

    def features(self, obs: np.ndarray) -> dict[str, Any]:
        """A flat view vector as the inner backend's feature map."""
        a = check_obs(self.metadata, obs)
        image = np.clip(np.rint(a[: self._pixels] * 255.0), 0, 255).astype(np.uint8).reshape(self.image_shape)
        out: dict[str, Any] = {self.camera: image, self.state: a[self._pixels:]}
        return out if self.task is None else out | {"task": self.task}

    def encode(self, obs: np.ndarray) -> Any:
        """The inner encode of the vector's feature map."""
        return self.inner.encode(self.features(obs))


def as_view(backend: BasePolicy, image_shape: tuple[int, int, int] | None) -> BasePolicy:
    """A backend that takes a feature map (a VLA) as one that takes an image env's view vectors
    (`ViewBackend`); any other backend as it is."""
    return ViewBackend(backend, image_shape) if backend.metadata.obs_features else backend
