"""The learner's update, XLA's chain against the fused kernel, on this device (impure: timing, files).

    python benchmarks/tools/fused_update.py --slots 64 --out DIR

Builds ``--slots`` learners with the paper's DAN and ``OnlineParams`` (full and partial
buffers, noise on the inputs), then times one batched update each way,
``jax.vmap(online.update)`` at JAX's default and at ``highest`` matmul precision (on
GPUs the default may round float32 matmul inputs to TF32; the kernel's dots do not) and
:func:`dan_jax.fused.update` with each of ``--num-warps`` and ``--precision`` (median of ``--repeats``
blocked calls after a warm-up), and reports how far each is from the same update in
float64: the largest absolute error over weights, momentum and BatchNorm statistics,
and per leaf. On a CPU the kernel runs interpreted, so only the errors mean anything
there. Writes ``fused_update.json``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import OnlineParams, cli, fused, network, online
from sims import bench

M = 10  # muscles of the benchmark arm


def learner(seed: int, rows: int, params: OnlineParams):
    """A learner with ``rows`` buffered commands [mm], two classes 30 mm apart."""
    v = network.init(jax.random.key(seed), M, l_mean=jnp.full(M, 115.0), l_scale=jnp.full(M, 15.0))
    s = online.init(jax.random.key(seed + 1), v, params)
    ls = 100.0 + 5.0 * jax.random.normal(jax.random.key(seed + 2), (rows, M))
    ys = (jnp.arange(rows) % 3 == 0).astype(jnp.float32)
    for i in range(rows):
        s = online.push(ls[i] + 30.0 * ys[i], ys[i], s, params)
    return s


def max_error(a, b) -> float:
    """Largest absolute difference over the leaves of two trees."""
    return max(
        float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )


def leaf_errors(a, b) -> dict[str, float]:
    """Largest absolute difference per leaf, keyed by the leaf's path."""
    paths = jax.tree_util.tree_flatten_with_path(a)[0]
    return {jax.tree_util.keystr(p): max_error(x, y) for (p, x), y in zip(paths, jax.tree.leaves(b))}


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--slots", type=cli.count(), default=64, help="learners updated in one call")
    p.add_argument("--repeats", type=cli.count(), default=20)
    p.add_argument(
        "--num-warps", type=int, nargs="+", default=[4], choices=[1, 2, 4, 8, 16, 32], help="kernel variants timed"
    )
    p.add_argument(
        "--precision", nargs="+", default=["highest"], choices=["highest", "default"], help="the kernel's matmuls"
    )
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    return build_parser().parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    params = OnlineParams(noise_std=0.5)
    pair = [learner(0, params.n_max, params), learner(10, 45, params)]
    states = jax.tree.map(lambda *x: jnp.stack(x), *[pair[i % 2] for i in range(args.slots)])
    keys = jax.random.split(jax.random.key(7), args.slots)
    xla = jax.jit(jax.vmap(lambda k, s: online.update(k, s, params)))
    with jax.enable_x64(True):
        wide = jax.tree.map(lambda x: x.astype(jnp.float64) if x.dtype == jnp.float32 else x, states)
        exact = jax.tree.map(np.asarray, xla(keys, wide))
    ref = xla(keys, states)
    t_xla, _ = bench.timed(xla, keys, states, repeats=args.repeats)
    with jax.default_matmul_precision("highest"):
        xla_hi = jax.jit(jax.vmap(lambda k, s: online.update(k, s, params)))
        ref_hi = xla_hi(keys, states)
        t_xla_hi, _ = bench.timed(xla_hi, keys, states, repeats=args.repeats)
    rows = [
        dict(path="xla", us=t_xla * 1e6, max_abs_error_vs_float64=max_error(ref[:2], exact[:2])),
        dict(path="xla_highest", us=t_xla_hi * 1e6, max_abs_error_vs_float64=max_error(ref_hi[:2], exact[:2])),
    ]
    leaves = {"xla": leaf_errors(ref[:2], exact[:2])}
    for w, prec in [(w, prec) for prec in args.precision for w in args.num_warps]:
        kernel = jax.jit(lambda k, s, w=w, prec=prec: fused.update(k, s, params, num_warps=w, precision=prec))
        out = kernel(keys, states)
        t, _ = bench.timed(kernel, keys, states, repeats=args.repeats)
        rows.append(
            dict(
                path=f"fused_w{w}_{prec}",
                num_warps=w,
                precision=prec,
                us=t * 1e6,
                max_abs_error_vs_float64=max_error(out[:2], exact[:2]),
                max_abs_diff_to_xla=max_error(out[:2], ref[:2]),
                loss_max_abs_diff_to_xla=float(jnp.max(jnp.abs(ref[2] - out[2]))),
            )
        )
        leaves[f"fused_w{w}_{prec}"] = leaf_errors(out[:2], exact[:2])
    for r in rows:
        r["speedup_vs_xla"] = t_xla * 1e6 / r["us"]
        print(
            f"{args.slots} updates, {r['path']:>20}: {r['us']:8.0f} us ({r['speedup_vs_xla']:.2f}x XLA), "
            f"largest error against float64 {r['max_abs_error_vs_float64']:.2e}"
        )
    record = dict(slots=args.slots, rows=rows, leaf_error_vs_float64=leaves, interpreted=jax.default_backend() != "gpu")
    path = bench.write(args.out, "fused_update.json", {**record, **bench.facts()})
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
