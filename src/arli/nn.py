"""Small shared network pieces (Flax nnx)."""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp
from flax import nnx


class MLP(nnx.Module):
    """`depth` hidden Dense layers of width `hidden` with `activation`, then a Dense to `out_dim`.

    `layer_norm` inserts a LayerNorm after every hidden Dense (critics, DSRL reference).
    `zero_last` starts the output layer at zero (residual actor's last layer, flow heads).
    """

    def __init__(
        self,
        in_dim: int,
        hidden: int,
        depth: int,
        out_dim: int,
        *,
        rngs: nnx.Rngs,
        activation: Callable[[jax.Array], jax.Array] = jax.nn.relu,
        layer_norm: bool = False,
        zero_last: bool = False,
    ):
        dims = [in_dim] + [hidden] * depth
        self.hidden_layers = nnx.List(
            [nnx.Linear(a, b, rngs=rngs) for a, b in zip(dims[:-1], dims[1:])]
        )
        self.norms = nnx.List(
            [nnx.LayerNorm(hidden, rngs=rngs) for _ in range(depth)] if layer_norm else []
        )
        init = nnx.initializers.zeros_init() if zero_last else nnx.initializers.lecun_normal()
        self.out = nnx.Linear(dims[-1], out_dim, kernel_init=init, rngs=rngs)
        self.activation = activation

    def __call__(self, x: jax.Array) -> jax.Array:
        for i, layer in enumerate(self.hidden_layers):
            x = layer(x)
            if self.norms:
                x = self.norms[i](x)
            x = self.activation(x)
        return self.out(x)


def count_params(module: nnx.Module) -> int:
    """Number of trainable scalars in a module."""
    return sum(int(jnp.size(p)) for p in jax.tree_util.tree_leaves(nnx.state(module, nnx.Param)))


class ConvEncoder(nnx.Module):
    """Image encoder: `layers` 3x3 convolutions of `filters` channels (ReLU; the first `strided` with
    stride 2, the rest stride 1: DrQ's and the paper's pixel SAC have `strided=1`), flattened, then
    a Dense to `out_dim` with LayerNorm and tanh. Images are `[..., H, W, C]` floats in [0, 1].
    Each further strided layer divides the later layers' cost by about 4 (a CPU budget's choice)."""

    def __init__(self, image_shape: tuple[int, int, int], out_dim: int, *, rngs: nnx.Rngs, filters: int = 32,
                 layers: int = 4, strided: int = 1):
        h, w, c = image_shape
        if not 0 <= strided <= layers:
            raise ValueError(f"strided={strided}: give 0..{layers} (the leading convolutions with stride 2)")
        self.image_shape = tuple(image_shape)
        strides = [2 if i < strided else 1 for i in range(layers)]
        self.convs = nnx.List([nnx.Conv(c if i == 0 else filters, filters, (3, 3), strides=s, padding="VALID", rngs=rngs)
                               for i, s in enumerate(strides)])
        for s in strides:
            h, w = (h - 3) // s + 1, (w - 3) // s + 1
        if min(h, w) < 1:
            raise ValueError(f"images of shape {image_shape} are too small for {layers} 3x3 convolutions")
        self.flat_dim = h * w * filters
        self.out = nnx.Linear(self.flat_dim, out_dim, rngs=rngs)
        self.norm = nnx.LayerNorm(out_dim, rngs=rngs)

    def __call__(self, images: jax.Array) -> jax.Array:
        batch = images.shape[:-3]
        x = images.reshape((-1,) + self.image_shape) - 0.5
        for conv in self.convs:
            x = jax.nn.relu(conv(x))
        x = self.out(x.reshape(x.shape[0], -1))
        return jnp.tanh(self.norm(x)).reshape(batch + (-1,))


def split_pixels(x: jax.Array, image_shape: tuple[int, int, int], offsets: tuple[int, ...]) -> tuple[jax.Array, jax.Array]:
    """A flat vector `[..., R]` holding images at `offsets` (each `H*W*C` values, row-major, channels
    last) -> (the images stacked along channels `[..., H, W, C * len(offsets)]`, the other features
    `[..., R - len(offsets) * H*W*C]` in their order)."""
    n = math.prod(image_shape)
    images = [x[..., o:o + n].reshape(x.shape[:-1] + tuple(image_shape)) for o in offsets]
    edges = [0] + [e for o in sorted(offsets) for e in (o, o + n)] + [x.shape[-1]]
    rest = [x[..., a:b] for a, b in zip(edges[::2], edges[1::2]) if b > a]
    state = jnp.concatenate(rest, axis=-1) if rest else jnp.zeros(x.shape[:-1] + (0,), x.dtype)
    return jnp.concatenate(images, axis=-1), state


def random_shift(key: jax.Array, x: jax.Array, image_shape: tuple[int, int, int], offsets: tuple[int, ...],
                 pad: int) -> jax.Array:
    """DrQ's augmentation on flat vectors `[b, R]`: every sample's images are padded by `pad` pixels
    (edge values repeated) and cropped back at one random offset in `[0, 2 pad]^2`, the same for all
    images of a sample (its frames stay aligned); the other features are left as they are."""
    if pad == 0 or not offsets:
        return x
    h, w, c = image_shape
    n = h * w * c
    shifts = jax.random.randint(key, (x.shape[0], 2), 0, 2 * pad + 1)

    def crop(img, s):  # [H, W, C], [2]
        padded = jnp.pad(img, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
        return jax.lax.dynamic_slice(padded, (s[0], s[1], 0), (h, w, c))

    for o in offsets:
        imgs = x[:, o:o + n].reshape(-1, h, w, c)
        x = x.at[:, o:o + n].set(jax.vmap(crop)(imgs, shifts).reshape(-1, n))
    return x


class PixelTrunk(nnx.Module):
    """The pixel SAC's input stage: a flat state holding images at `offsets` -> concat(ConvEncoder of
    the images stacked along channels, the other features) (paper appendix: images of the current
    and intermediate state along channels, joint states and intermediate actions as a vector)."""

    def __init__(self, obs_dim: int, image_shape: tuple[int, int, int], offsets: tuple[int, ...], *, rngs: nnx.Rngs,
                 filters: int = 32, layers: int = 4, features: int = 50, strided: int = 1):
        h, w, c = image_shape
        n = h * w * c
        starts = sorted(offsets)
        if not starts or starts[0] < 0 or starts[-1] + n > obs_dim or any(b < a + n for a, b in zip(starts, starts[1:])):
            raise ValueError(f"image offsets {offsets} of {n}-value images do not fit a {obs_dim}-value state without overlap")
        self.image_shape, self.offsets = (h, w, c), tuple(offsets)
        self.encoder = ConvEncoder((h, w, c * len(offsets)), features, rngs=rngs, filters=filters, layers=layers,
                                   strided=strided)
        self.out_dim = features + obs_dim - n * len(offsets)

    def __call__(self, x: jax.Array) -> jax.Array:
        images, state = split_pixels(x, self.image_shape, self.offsets)
        return jnp.concatenate([self.encoder(images), state], axis=-1)
