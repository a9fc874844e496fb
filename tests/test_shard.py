"""Sharding the arm axis over devices gives the unsharded result (4 CPU host devices)."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

SCRIPT = textwrap.dedent(
    """
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    os.environ["JAX_PLATFORMS"] = "cpu"
    import jax, jax.numpy as jnp, numpy as np
    from dan_jax import testing as tp
    from dan_jax import PretrainParams, loop, network, pretrain, shard, stack
    from dan_jax.loop import LoopConfig, LoopParams
    assert jax.device_count() == 4, jax.devices()
    v = network.init(jax.random.key(0), tp.M)
    models = tp.models(jax.random.key(1), 8)
    params = LoopParams()
    keys = jax.random.split(jax.random.key(2), 8)
    state = jax.vmap(lambda k, m: loop.init(k, tp.PLANT, tp.GEOMETRIC, v, m, params))(keys, models)
    fn = loop.batched_rollout(tp.PLANT, tp.GEOMETRIC, LoopConfig())
    ref_state, ref = fn(state, models, params, 20)
    mesh = shard.arm_mesh()
    s_state, s_models = shard.put(state, mesh), shard.put(models, mesh)
    out_state, out = fn(s_state, s_models, params, 20)
    assert len(out.tension_max.sharding.device_set) == 4, out.tension_max.sharding
    np.testing.assert_allclose(np.asarray(out.tension_max), np.asarray(ref.tension_max), rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(out.label), np.asarray(ref.label))
    fn(out_state, s_models, params, 20)  # a state the program produced keeps its layout: no second compile
    assert fn.n_compiled == 2, fn.n_compiled  # the unsharded and the sharded signature
    # zero-size leaves (MJX data has several) are placed as XLA returns them, replicated
    z = shard.put(jnp.zeros((8, 0)), mesh)
    assert jax.jit(lambda x: x + 1)(z).sharding.is_equivalent_to(z.sharding, 2) and z.sharding.spec == jax.sharding.PartitionSpec()
    # every device loops over its own arms (shard_map): with as many update slots as it has arms,
    # its compacted updates equal every arm's masked one
    lp = params.replace(online=params.online.replace(c_diff=5.0, n_thre=2), commands=params.commands.replace(period=0.4))
    lm = dict(models, limit=jnp.tile(jnp.array([0.75, 1.3]), (8, 1)))  # the model's limits are wrong: data kept
    vp = jax.jit(lambda k: pretrain.pretrain(k, tp.GEOMETRIC, PretrainParams(n_samples=2000, epochs=20))[0])(jax.random.key(0))
    ls = jax.vmap(lambda k, m: loop.init(k, tp.PLANT, tp.GEOMETRIC, vp, m, lp))(keys, lm)
    _, ref_lr = fn(ls, lm, lp, 300)
    loc = loop.batched_rollout(tp.PLANT, tp.GEOMETRIC, LoopConfig(update_slots=2), mesh=mesh)
    l_state, l_rec = loc(shard.put(ls, mesh), shard.put(lm, mesh), lp, 300)
    assert int(ref_lr.updated.sum()) > 0, "no learner update in the window: the check would be empty"
    np.testing.assert_array_equal(np.asarray(l_rec.updated), np.asarray(ref_lr.updated))
    np.testing.assert_allclose(np.asarray(l_rec.loss), np.asarray(ref_lr.loss), rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(l_rec.label), np.asarray(ref_lr.label))
    assert len(l_rec.label.sharding.device_set) == 4
    loc(l_state, shard.put(lm, mesh), lp, 300)
    try:
        loc(ls, shard.put(lm, mesh), lp, 300)  # a state left on one device
        raise AssertionError("an unplaced state was accepted")
    except ValueError as e:
        assert "shard.put(state, mesh)" in str(e), e
    assert loc.n_compiled == 1, loc.n_compiled  # the returned state keeps its layout
    # a sweep: configs x arms with params split over devices too
    grid = jax.tree.map(lambda x: jnp.repeat(x, 4, axis=0), stack([params, params.replace(safety=params.safety.replace(f_thre=50.0))]))
    sweep = loop.batched_rollout(tp.PLANT, tp.GEOMETRIC, LoopConfig(), params_axes=0)
    _, r1 = sweep(state, models, grid, 20)
    _, r2 = sweep(s_state, s_models, shard.put(grid, mesh), 20)
    np.testing.assert_array_equal(np.asarray(r1.label), np.asarray(r2.label))
    print("SHARD_OK")
    """
)


def test_sharded_run_equals_unsharded():
    """A population split over 4 devices (and a sweep) reproduces the single-device run."""
    root = Path(__file__).parents[1]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    res = subprocess.run([sys.executable, "-c", SCRIPT], cwd=root, env=env, capture_output=True, text=True, timeout=600)
    assert "SHARD_OK" in res.stdout, res.stdout[-2000:] + res.stderr[-4000:]
