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
    import sys; sys.path.insert(0, "tests")
    import jax, jax.numpy as jnp, numpy as np
    import toy_plant as tp
    from dan_jax import loop, network, shard, stack
    from dan_jax.loop import LoopConfig, LoopParams
    assert jax.device_count() == 4, jax.devices()
    v = network.init(jax.random.key(0), tp.M)
    models = tp.models(jax.random.key(1), 8)
    params = LoopParams()
    keys = jax.random.split(jax.random.key(2), 8)
    state = jax.vmap(lambda k, m: loop.init(k, tp.PLANT, tp.GEOMETRIC, v, m, params))(keys, models)
    fn = loop.batched(loop.make_rollout(tp.PLANT, tp.GEOMETRIC, LoopConfig()))
    ref_state, ref = fn(state, models, params, 20)
    mesh = shard.arm_mesh()
    s_state, s_models = shard.put(state, mesh), shard.put(models, mesh)
    out_state, out = fn(s_state, s_models, params, 20)
    assert len(out.tension_max.sharding.device_set) == 4, out.tension_max.sharding
    np.testing.assert_allclose(np.asarray(out.tension_max), np.asarray(ref.tension_max), rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(out.label), np.asarray(ref.label))
    # a sweep: configs x arms with params split over devices too
    grid = jax.tree.map(lambda x: jnp.repeat(x, 4, axis=0), stack([params, params.replace(safety=params.safety.replace(f_thre=50.0))]))
    sweep = loop.batched(loop.make_rollout(tp.PLANT, tp.GEOMETRIC, LoopConfig()), params_axes=0)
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
