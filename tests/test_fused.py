"""The learner's update as one fused kernel (dan_jax.fused) [ours], run interpreted on the CPU."""

import warnings

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import DANConfig, OnlineParams, fused, network, online
from dan_jax.loop import LoopConfig

M = 5
P = OnlineParams(n_max=12, batch_size=4, epochs=2, n_thre=2, c_diff=0.0, learning_rate=0.05, noise_std=0.5)


def arm(seed: int, rows: int, params=P, config=DANConfig(hidden=(8, 24))):
    v = network.init(jax.random.key(seed), M, config, l_mean=jnp.full(M, 115.0), l_scale=jnp.full(M, 15.0))
    s = online.init(jax.random.key(seed + 1), v, params)
    k = jax.random.key(seed + 2)
    for i in range(rows):
        k, k1 = jax.random.split(k)
        y = jnp.float32(i % 3 == 0)
        s = online.push(100.0 + 30.0 * y + 5.0 * jax.random.normal(k1, (M,)), y, s, params)
    return s


@pytest.fixture(scope="module")
def batch():
    """Four arms: a full buffer, partial ones (wrapped batches, masked batches), an empty one."""
    states = [arm(0, 20), arm(10, 7), arm(20, 3), arm(30, 0)]
    return jax.tree.map(lambda *x: jnp.stack(x), *states), jax.random.split(jax.random.key(7), 4)


def _max_error(a, b):
    return max(float(jnp.max(jnp.abs(x - y))) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_equals_the_vmapped_update(batch):
    """Weights, momentum, BatchNorm statistics and loss are vmap(online.update)'s: the fused
    kernel's error against a float64 update is float32 rounding, like XLA's own."""
    states, keys = batch
    config = DANConfig(hidden=(8, 24))  # padded to 16 and 32 in the kernel
    ref = jax.jit(jax.vmap(lambda k, s: online.update(k, s, P, config)))(keys, states)
    out = jax.jit(lambda k, s: fused.update(k, s, P, config))(keys, states)
    chex.assert_trees_all_equal_structs(out, ref)
    with jax.enable_x64(True):
        wide = jax.tree.map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, states)
        exact = jax.jit(jax.vmap(lambda k, s: online.update(k, s, P, config)))(keys, wide)
        err_xla, err_fused = _max_error(ref[:2], exact[:2]), _max_error(out[:2], exact[:2])
    assert err_xla < 1e-4 and err_fused <= 3.0 * err_xla + 1e-6, (err_fused, err_xla)
    np.testing.assert_allclose(out[2][:3], ref[2][:3], rtol=1e-5)
    assert np.isnan(float(out[2][3])) and np.isnan(float(ref[2][3]))  # an empty buffer trains nothing
    chex.assert_trees_all_equal(jax.tree.map(lambda x: x[3], out[0]), jax.tree.map(lambda x: x[3], states.variables))


def test_bad_configs_are_refused():
    """Shapes the kernel does not implement, and configs it cannot serve, fail before tracing."""
    with pytest.raises(ValueError, match="length 2"):
        fused.check_config(DANConfig(hidden=(64, 64, 64)))
    with pytest.raises(ValueError, match="fused_update"):
        LoopConfig(fused_update=True)  # no update_slots
    with pytest.raises(ValueError, match="length 2"):
        LoopConfig(update_slots=1, fused_update=True, dan=DANConfig(hidden=(32,)))
    with pytest.raises(ValueError, match="precision"):
        LoopConfig(update_slots=1, fused_update=True, fused_precision="tf32")
    with pytest.raises(ValueError, match="num_warps"):
        LoopConfig(update_slots=1, fused_update=True, fused_warps=6)
    states = jax.tree.map(lambda x: x[None], arm(0, 3))
    with pytest.raises(ValueError, match="num_warps"):
        fused.update(jax.random.split(jax.random.key(0), 1), states, P, DANConfig(hidden=(8, 24)), num_warps=3)
    with pytest.raises(ValueError, match="precision"):
        fused.update(jax.random.split(jax.random.key(0), 1), states, P, DANConfig(hidden=(8, 24)), precision="tf32")
    with pytest.raises(ValueError, match="params_batched"):
        online.update_some(states, P, 1, DANConfig(hidden=(8, 24)), params_batched=True, fused=True)


@pytest.mark.parametrize("precision, warps", [("highest", 4), ("default", 8)])
def test_kernel_lowers_to_triton_for_a_gpu(batch, precision, warps):
    """The GPU path lowers (every op inside the kernel has a Triton lowering), from the CPU."""
    from jax import export

    states, keys = batch
    target = "__gpu$xla.gpu.triton"
    cfg = DANConfig(hidden=(8, 24))
    f = jax.jit(lambda k, s: fused.update(k, s, P, cfg, interpret=False, precision=precision, num_warps=warps))
    exp = export.export(f, platforms=["cuda"], disabled_checks=[export.DisabledSafetyCheck.custom_call(target)])(
        keys, states
    )
    assert exp.mlir_module().count(target) == 1  # one kernel launch for the whole batch of updates


def test_fused_loop_off_a_gpu_warns():
    """Building the fused loop where the kernel would run interpreted warns; the XLA loop does not."""
    from dan_jax import loop, testing

    if not fused.interpreted():
        pytest.skip("the kernel compiles through Triton on a GPU")
    plant, geo = testing.PLANT, testing.GEOMETRIC
    with pytest.warns(RuntimeWarning, match="interpreter"):
        loop.batched_rollout(plant, geo, LoopConfig(update_slots=1, fused_update=True))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loop.batched_rollout(plant, geo, LoopConfig(update_slots=1))
