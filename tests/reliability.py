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


# --- one small learning loop on the toy plant, compiled once per test session ---------------------------

import functools  # noqa: E402

from dan_jax import CommandParams, OnlineParams, loop  # noqa: E402
from dan_jax.loop import LoopConfig, LoopParams  # noqa: E402

TOY_PARAMS = LoopParams(online=OnlineParams(c_diff=2.0, n_thre=5, n_max=20, batch_size=5, epochs=1),
                        commands=CommandParams(period=0.3))
TOY_ARMS, TOY_CHUNK = 4, 40


@functools.lru_cache(maxsize=None)
def toy_loop():
    """``(fn, models)``: the compiled batched learning rollout and 4 randomized toy arms."""
    return loop.batched(loop.make_rollout(tp.PLANT, tp.GEOMETRIC, LoopConfig())), tp.models(jax.random.key(1), TOY_ARMS)


@functools.lru_cache(maxsize=None)
def _init_fn():
    v = untrained_dan()
    return jax.jit(jax.vmap(lambda k, m: loop.init(k, tp.PLANT, tp.GEOMETRIC, v, m, TOY_PARAMS)))


def toy_states(seed: int, keys=None):
    """Initial loop states of the toy arms; every randomness of the run derives from
    ``seed`` (or from the per-arm ``keys`` if given)."""
    _, models = toy_loop()
    keys = jax.random.split(jax.random.key(seed), TOY_ARMS) if keys is None else keys
    return _init_fn()(keys, models)
