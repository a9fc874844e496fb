"""A pytree as one flat buffer per dtype: exact round trips, keys kept, wrong trees refused."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import packing


def tree():
    return {
        "w": jnp.arange(6.0, dtype=jnp.float32).reshape(2, 3),
        "b": jnp.array([True, False]),
        "n": jnp.int32(-7),
        "key": jax.random.split(jax.random.key(3), 2),
        "empty": (),
        "v": jnp.array([1e-30, -0.0, jnp.nan], jnp.float32),
    }


def test_round_trip_is_exact_and_one_buffer_per_dtype():
    """pack then unpack returns every leaf bit for bit, keys with their implementation."""
    t = tree()
    layout = packing.Layout.of(t)
    bufs = jax.jit(layout.pack)(t)
    assert [str(b.dtype) for b in bufs] == ["bool", "float32", "int32", "uint32"]
    assert [b.shape for b in bufs] == [(2,), (9,), (1,), (4,)]
    back = jax.jit(layout.unpack)(bufs)
    assert jax.tree.structure(back) == jax.tree.structure(t)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(t)):
        if jnp.issubdtype(b.dtype, jax.dtypes.prng_key):
            assert jax.random.key_impl(a) == jax.random.key_impl(b)
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(
            np.atleast_1d(a).view(np.uint8), np.atleast_1d(b).view(np.uint8)
        )  # -0.0, NaN bits


def test_host_unpacks_to_numpy():
    """host() gives NumPy leaves from the buffers (a key leaf as its key data)."""
    t = {"a": jnp.ones(3), "i": jnp.int32(2)}
    layout = packing.Layout.of(t)
    out = layout.host(layout.pack(t))
    assert isinstance(out["a"], np.ndarray) and int(out["i"]) == 2


def test_a_tree_of_another_layout_is_refused():
    """Packing a tree whose leaves differ from the layout's raises a clear error."""
    layout = packing.Layout.of({"a": jnp.ones(3)})
    with pytest.raises(ValueError, match="shape"):
        layout.pack({"a": jnp.ones(4)})
    with pytest.raises(ValueError, match="leaves"):
        layout.pack({"a": jnp.ones(3), "b": jnp.ones(1)})
