"""Jittable, seeded ring buffer over pytrees of transitions (docs/design.md section 6, warm-up + UTD).

The buffer is an immutable pytree: `add` and `sample` are pure functions that return new values,
so they compose with `jax.jit`, `jax.lax.scan` and `jax.vmap` (several seeds, one buffer each).
Sampling always takes an explicit key (the DSRL reference sampled its buffer unseeded; docs/design.md section 6).
Capacity is static: it is the leading dimension of every array in `data`. `add` and `sample` are
jitted (cheap to call from host loops); they inline when used inside a larger jitted function.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

PyTree = Any


@struct.dataclass
class ReplayBuffer:
    """Ring buffer: `data` leaves are `[capacity, ...]`; rows `[0, size)` are filled."""

    data: PyTree
    """Pytree of arrays with a leading `[capacity]` axis (one row per transition)."""
    size: jax.Array
    """int32 scalar: number of filled rows (saturates at capacity)."""
    ptr: jax.Array
    """int32 scalar: row the next transition is written to."""

    @property
    def capacity(self) -> int:
        """Static capacity (leading dimension of the stored arrays)."""
        return int(jax.tree_util.tree_leaves(self.data)[0].shape[0])


def create(example: PyTree, capacity: int) -> ReplayBuffer:
    """Zero-filled buffer whose rows look like `example` (one transition, no batch dim)."""
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    leaves = jax.tree_util.tree_leaves(example)
    if not leaves:
        raise ValueError("example transition must contain at least one array")

    def zeros(x: Any) -> jax.Array:
        x = jnp.asarray(x)
        return jnp.zeros((capacity,) + x.shape, x.dtype)

    data = jax.tree_util.tree_map(zeros, example)
    return ReplayBuffer(data=data, size=jnp.int32(0), ptr=jnp.int32(0))


@jax.jit
def add(buffer: ReplayBuffer, batch: PyTree, valid: jax.Array | None = None) -> ReplayBuffer:
    """Insert the `valid` rows of `batch` (leading `[n]`, static n) in order, wrapping around.

    Write positions come from a cumulative sum of `valid`; invalid rows are scattered to an
    out-of-range index with `mode="drop"`, so they write nowhere. If more than `capacity` valid
    rows arrive at once only the last `capacity` of them are kept (as sequential inserts would).
    """
    capacity = buffer.capacity
    leaves = jax.tree_util.tree_leaves(batch)
    n = leaves[0].shape[0]
    for leaf in leaves:
        assert leaf.shape[0] == n, ("all batch leaves need the same leading dim", leaf.shape, n)
    jax.tree_util.tree_map(
        lambda b, d: _check_row_shape(b, d), batch, buffer.data
    )  # raises on structure or shape mismatch
    if valid is None:
        valid = jnp.ones((n,), bool)
    valid = jnp.asarray(valid, bool)
    assert valid.shape == (n,), (valid.shape, n)

    count = jnp.cumsum(valid.astype(jnp.int32))  # [n]: 1-based rank among valid rows
    n_valid = count[-1] if n > 0 else jnp.int32(0)
    keep = valid & (count > n_valid - capacity)  # only the last `capacity` valid rows survive
    pos = (buffer.ptr + count - 1) % capacity  # [n]
    idx = jnp.where(keep, pos, capacity)  # out-of-range -> dropped

    def write(dst: jax.Array, src: jax.Array) -> jax.Array:
        return dst.at[idx].set(src.astype(dst.dtype), mode="drop")

    data = jax.tree_util.tree_map(write, buffer.data, batch)
    size = jnp.minimum(buffer.size + n_valid, capacity).astype(jnp.int32)
    ptr = ((buffer.ptr + n_valid) % capacity).astype(jnp.int32)
    return ReplayBuffer(data=data, size=size, ptr=ptr)


def _check_row_shape(src: jax.Array, dst: jax.Array) -> None:
    if tuple(src.shape[1:]) != tuple(dst.shape[1:]):
        raise ValueError(f"batch row shape {src.shape[1:]} != buffer row shape {dst.shape[1:]}")


@functools.partial(jax.jit, static_argnames="batch_size")
def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> PyTree:
    """Uniform sample with replacement over the filled rows: pytree of `[batch_size, ...]`.

    Sampling an empty buffer returns copies of row 0 (zeros); callers should warm up first.
    """
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))  # [batch_size]
    return jax.tree_util.tree_map(lambda x: x[idx], buffer.data)
