"""One process of tests/test_multiprocess.py: run a population and a sweep of toy arms on a
mesh over every process's CPU devices, and write the shards this process holds.

    python tests/multiprocess_worker.py OUT --devices D [--processes P --process-id I --port PORT]

Without ``--processes`` it is one process of ``D`` devices (the reference). ``OUT/<case>_<I>.npz``
holds, for leaf number ``k`` of ``{"state": final state, "records": records}`` (PRNG keys as key
data), each shard this process's devices hold under ``k:<first row>:<end row>``, and the leaf
paths under ``paths``. JAX is imported in ``main``, after ``XLA_FLAGS`` is set.
"""

import argparse
import os
import sys
from pathlib import Path

N_ARMS, N_STEPS = 8, 100


def _write(path: Path, tree) -> None:
    import jax
    import numpy as np

    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    arrays = {"paths": np.array([jax.tree_util.keystr(p) for p, _ in leaves])}
    for i, (_, x) in enumerate(leaves):
        x = jax.random.key_data(x) if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) else x
        for s in x.addressable_shards:
            rows = s.index[0] if s.index else slice(None)
            start, stop, _ = rows.indices(x.shape[0] if x.ndim else 1)
            arrays[f"{i}:{start}:{stop}"] = np.asarray(s.data)  # a replicated leaf: the same key again
    np.savez(path, **arrays)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--devices", type=int, required=True, help="CPU devices of this process")
    ap.add_argument("--processes", type=int, default=1)
    ap.add_argument("--process-id", type=int, default=0)
    ap.add_argument("--port", type=int, default=0)
    args = ap.parse_args(argv)

    # XLA reads the device count once, when the CPU backend starts: set before JAX is even imported
    os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={args.devices}"
    os.environ["JAX_PLATFORMS"] = "cpu"
    import jax
    import jax.numpy as jnp
    from jax.sharding import PartitionSpec

    if args.processes > 1:
        # collectives across processes on CPU (gloo is this JAX's default; named so a changed default shows)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(
            coordinator_address=f"localhost:{args.port}",
            num_processes=args.processes,
            process_id=args.process_id,
            initialization_timeout=120,
        )
    # dan_jax.testing makes arrays when imported, which starts the backend: after initialize()
    from dan_jax import loop, shard, stack
    from dan_jax import testing as tp
    from dan_jax.loop import LoopConfig

    assert jax.device_count() == args.processes * args.devices, jax.devices()
    assert jax.local_device_count() == args.devices, jax.local_devices()
    mesh = shard.arm_mesh()
    me = jax.process_index()
    args.out.mkdir(parents=True, exist_ok=True)

    # every process builds every arm the same way, so the reference draws the same numbers; the
    # threshold is below the toy arms' tensions (up to ~50 N), so that the safety mechanism acts
    params = tp.TOY_PARAMS.replace(safety=tp.TOY_PARAMS.safety.replace(f_thre=30.0))

    @jax.jit  # one program: op by op, the network's init alone compiles for seconds
    def setup():
        models = tp.models(jax.random.key(1), N_ARMS)
        keys = jax.random.split(jax.random.key(2), N_ARMS)
        v = tp.untrained_dan()
        return models, jax.vmap(lambda k, m: loop.init(k, tp.PLANT, tp.GEOMETRIC, v, m, params))(keys, models)

    models, state = setup()

    # (a) a learning population, every device looping over its own arms (shard_map), in two
    # calls: the state the first returns must be accepted by the second without a compile
    # (placing the placed models again must change nothing either)
    fn = loop.batched_rollout(tp.PLANT, tp.GEOMETRIC, LoopConfig(update_slots=1), mesh=mesh)
    placed_models = shard.put(models, mesh)
    s, r1 = fn(shard.put(state, mesh), placed_models, params, N_STEPS // 2)
    s, r2 = fn(s, shard.put(placed_models, mesh), params, N_STEPS // 2)
    assert fn.n_compiled == 1, fn.n_compiled
    rec = jax.tree.map(lambda a, b: jnp.concatenate([a, b], axis=1), r1, r2)
    _write(args.out / f"population_{me}.npz", dict(state=s, records=rec))

    # (b) a sweep: 2 configs x the same 4 arms, the stacked params split with the arms; XLA partitions
    # the plain jit(vmap) program. Each process passes only the rows its devices hold. It evaluates
    # the fixed network: (a) covers learning, and the learner's compile would double this one's.
    grid = stack([params, params.replace(safety=params.safety.replace(f_thre=15.0))])
    grid = jax.tree.map(lambda x: jnp.repeat(x, N_ARMS // 2, axis=0), grid)
    rows = shard.process_rows(N_ARMS, mesh)
    mine = lambda t: jax.tree.map(lambda x: x[rows], t)  # noqa: E731
    arms = lambda t: jax.tree.map(lambda x: jnp.concatenate([x[: N_ARMS // 2]] * 2), t)  # noqa: E731
    placed = [shard.put(mine(t), mesh, process_local=True) for t in (arms(state), arms(models), grid)]
    sweep = loop.batched_rollout(tp.PLANT, tp.GEOMETRIC, LoopConfig(learn=False), params_axes=0)
    s, rec = sweep(*placed, N_STEPS)
    _write(args.out / f"sweep_{me}.npz", dict(state=s, records=rec))

    # zero-size leaves of every arm are replicated, as shard.put places them on one process
    z = shard.put(jnp.zeros((rows.stop - rows.start, 0)), mesh, process_local=True)
    assert z.shape == (N_ARMS, 0) and z.sharding.spec == PartitionSpec(), (z.shape, z.sharding)
    print(f"WORKER_OK {me}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
