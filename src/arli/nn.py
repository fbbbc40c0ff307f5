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
