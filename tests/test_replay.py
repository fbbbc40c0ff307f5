"""Tier-1 tests of the jittable ring buffer (src/arli/data/replay.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arli.data import replay


def _example():
    return {"x": jnp.zeros((), jnp.float32), "v": jnp.zeros((2,), jnp.int32)}


def _rows(values):
    values = jnp.asarray(values, jnp.float32)
    return {"x": values, "v": jnp.stack([values, -values], -1).astype(jnp.int32)}


def test_create_zeros_shapes_dtypes():
    buf = replay.create(_example(), 7)
    assert buf.capacity == 7
    assert buf.data["x"].shape == (7,) and buf.data["x"].dtype == jnp.float32
    assert buf.data["v"].shape == (7, 2) and buf.data["v"].dtype == jnp.int32
    assert int(buf.size) == 0 and int(buf.ptr) == 0
    assert buf.size.dtype == jnp.int32 and buf.ptr.dtype == jnp.int32
    with pytest.raises(ValueError, match="capacity"):
        replay.create(_example(), 0)


def test_wrap_around():
    add = jax.jit(replay.add)
    buf = replay.create(_example(), 5)
    buf = add(buf, _rows([0, 1, 2]))
    assert int(buf.size) == 3 and int(buf.ptr) == 3
    buf = add(buf, _rows([3, 4, 5, 6]))
    np.testing.assert_array_equal(buf.data["x"], [5, 6, 2, 3, 4])
    np.testing.assert_array_equal(buf.data["v"][:, 1], [-5, -6, -2, -3, -4])
    assert int(buf.size) == 5 and int(buf.ptr) == 2


def test_masked_insertion_keeps_order_and_writes_nothing_else():
    buf = replay.create(_example(), 6)
    buf = replay.add(buf, _rows([1, 2]))
    valid = jnp.array([True, False, True, False, True])
    buf = jax.jit(replay.add)(buf, _rows([10, 11, 12, 13, 14]), valid)
    np.testing.assert_array_equal(buf.data["x"], [1, 2, 10, 12, 14, 0])
    assert int(buf.size) == 5 and int(buf.ptr) == 5
    buf = replay.add(buf, _rows([20, 21]), jnp.array([False, False]))
    np.testing.assert_array_equal(buf.data["x"], [1, 2, 10, 12, 14, 0])
    assert int(buf.size) == 5 and int(buf.ptr) == 5


def test_more_valid_rows_than_capacity_matches_sequential_adds():
    values = np.arange(1, 10)
    valid = np.array([1, 1, 0, 1, 1, 1, 0, 1, 1], bool)
    batched = replay.add(replay.create(_example(), 4), _rows(values), jnp.asarray(valid))
    seq = replay.create(_example(), 4)
    for v, ok in zip(values, valid):
        seq = replay.add(seq, _rows([v]), jnp.asarray([ok]))
    np.testing.assert_array_equal(batched.data["x"], seq.data["x"])
    assert int(batched.size) == int(seq.size) == 4
    assert int(batched.ptr) == int(seq.ptr)


def test_random_masks_against_python_reference():
    rng = np.random.default_rng(0)
    cap = 11
    buf = replay.create(_example(), cap)
    ref, ref_ptr, ref_size, counter = np.zeros(cap), 0, 0, 1
    add = jax.jit(replay.add)
    for _ in range(12):
        n = 5
        vals = np.arange(counter, counter + n)
        counter += n
        valid = rng.random(n) < 0.6
        buf = add(buf, _rows(vals), jnp.asarray(valid))
        for v in vals[valid]:
            ref[ref_ptr] = v
            ref_ptr = (ref_ptr + 1) % cap
            ref_size = min(ref_size + 1, cap)
        np.testing.assert_array_equal(buf.data["x"], ref)
        assert int(buf.ptr) == ref_ptr and int(buf.size) == ref_size


def test_sample_only_from_filled_part():
    buf = replay.create(_example(), 100)
    buf = replay.add(buf, _rows(np.arange(1, 8)))
    batch = jax.jit(replay.sample, static_argnums=2)(buf, jax.random.key(0), 2000)
    assert batch["x"].shape == (2000,) and batch["v"].shape == (2000, 2)
    assert set(np.unique(np.asarray(batch["x"]))) == set(range(1, 8))
    np.testing.assert_array_equal(batch["v"][:, 0], batch["x"])  # rows stay together


def test_sample_deterministic_from_key():
    buf = replay.add(replay.create(_example(), 50), _rows(np.arange(50)))
    a = replay.sample(buf, jax.random.key(3), 64)
    b = replay.sample(buf, jax.random.key(3), 64)
    c = replay.sample(buf, jax.random.key(4), 64)
    np.testing.assert_array_equal(a["x"], b["x"])
    assert not np.array_equal(a["x"], c["x"])


def test_row_shape_mismatch_raises():
    buf = replay.create(_example(), 4)
    bad = {"x": jnp.zeros((2,)), "v": jnp.zeros((2, 3), jnp.int32)}
    with pytest.raises(ValueError, match="row shape"):
        replay.add(buf, bad)


def test_vmap_over_buffers():
    bufs = jax.vmap(lambda _: replay.create(_example(), 4))(jnp.arange(3))
    rows = jax.vmap(lambda i: _rows(jnp.arange(2) + 10 * i))(jnp.arange(3))
    bufs = jax.vmap(replay.add)(bufs, rows)
    np.testing.assert_array_equal(bufs.data["x"][:, :2], [[0, 1], [10, 11], [20, 21]])
    np.testing.assert_array_equal(bufs.size, [2, 2, 2])
