"""Small shared network pieces (Flax nnx)."""

from __future__ import annotations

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
    """Image encoder: `layers` 3x3 convolutions of `filters` channels (ReLU; the first with stride 2,
    the rest stride 1, as DrQ's and the paper's pixel SAC), flattened, then a Dense to `out_dim`
    with LayerNorm and tanh. Images are `[..., H, W, C]` floats in [0, 1]."""

    def __init__(self, image_shape: tuple[int, int, int], out_dim: int, *, rngs: nnx.Rngs, filters: int = 32,
                 layers: int = 4):
        h, w, c = image_shape
        self.image_shape = tuple(image_shape)
        self.convs = nnx.List([nnx.Conv(c if i == 0 else filters, filters, (3, 3), strides=2 if i == 0 else 1,
                                        padding="VALID", rngs=rngs) for i in range(layers)])
        h, w = (h - 3) // 2 + 1, (w - 3) // 2 + 1
        h, w = h - 2 * (layers - 1), w - 2 * (layers - 1)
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
