"""Helpers shared by the reliability tests (faults, properties, checkpoints, determinism)."""

import jax
import jax.numpy as jnp
import numpy as np

import toy_plant as tp
from dan_jax import network


def host_leaves(tree) -> list[np.ndarray]:
    """Every leaf as NumPy, PRNG keys as their raw key data (so they can be compared)."""
    is_key = lambda x: hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)  # noqa: E731
    return [np.asarray(jax.random.key_data(x) if is_key(x) else x) for x in jax.tree.leaves(tree)]


def assert_trees_equal(a, b, msg: str = "") -> None:
    """Bit-identical pytrees (same structure, same bytes; NaN equals NaN)."""
    la, lb = host_leaves(a), host_leaves(b)
    assert len(la) == len(lb), msg
    for i, (x, y) in enumerate(zip(la, lb)):
        np.testing.assert_array_equal(x, y, err_msg=f"{msg} leaf {i}")


def untrained_dan(geo=tp.GEOMETRIC, seed: int = 0):
    """A DAN with input normalisation from the geometric model's range, not trained
    (p_pred near 0.5 everywhere, so the online learner keeps data often)."""
    m = geo.n_muscles
    ls = jax.vmap(lambda th: geo.muscle_length(th, jnp.full(m, 25.0)))(jnp.stack([geo.joint_lower, geo.joint_upper]))
    return network.init(jax.random.key(seed), m, l_mean=ls.mean(0), l_scale=jnp.abs(ls[1] - ls[0]) + 1.0)
