"""The learner's update, XLA's chain against the fused kernel, on this device (impure: timing, files).

    python benchmarks/tools/fused_update.py --slots 64 --out DIR

Builds ``--slots`` learners with the paper's DAN and ``OnlineParams`` (full and partial
buffers, noise on the inputs), then times one batched update both ways,
``jax.vmap(online.update)`` and :func:`dan_jax.fused.update` (median of ``--repeats``
blocked calls after a warm-up), and reports the largest difference between their
weights, momentum and BatchNorm statistics. On a CPU the kernel runs interpreted, so
only the difference means anything there. Writes ``fused_update.json``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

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


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--slots", type=cli.count(), default=64, help="learners updated in one call")
    p.add_argument("--repeats", type=cli.count(), default=20)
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
    kernel = jax.jit(lambda k, s: fused.update(k, s, params))
    ref, out = xla(keys, states), kernel(keys, states)
    diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(ref[:2]), jax.tree.leaves(out[:2])))
    t_xla, _ = bench.timed(xla, keys, states, repeats=args.repeats)
    t_fused, _ = bench.timed(kernel, keys, states, repeats=args.repeats)
    row = dict(
        slots=args.slots,
        xla_us=t_xla * 1e6,
        fused_us=t_fused * 1e6,
        speedup=t_xla / t_fused,
        max_abs_diff=diff,
        loss_max_abs_diff=float(jnp.max(jnp.abs(ref[2] - out[2]))),
        interpreted=jax.default_backend() != "gpu",
    )
    print(
        f"{args.slots} updates: XLA {row['xla_us']:.0f} us, fused {row['fused_us']:.0f} us ({row['speedup']:.1f}x); "
        f"largest difference {diff:.2e}"
    )
    path = bench.write(args.out, "fused_update.json", {**row, **bench.facts()})
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
