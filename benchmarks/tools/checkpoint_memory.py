"""Resident memory per checkpoint save (impure: files, process memory).

    for m in dan_jax raw reuse; do python benchmarks/tools/checkpoint_memory.py --modes $m --out results/checkpoint_memory_cpu_$m; done

The long run's memory grows by a few MiB per window, and only when it checkpoints
(``long_run.py --quick`` with and without ``--checkpoint-dir``: docs/reliability.md, "Memory"). This
isolates the save: ``--saves`` saves of a tree of ``--leaves`` (64, 50) float32 leaves,
keeping the last two as ``long_run.py`` does, with ``dan_jax.checkpoint.save``, with a
fresh ``orbax.checkpoint.StandardCheckpointer`` per save (``raw``), or with one reused
(``reuse``). RSS as the long run reads it (``sims.bench.memory_bytes``).
"""

from __future__ import annotations

import os
import shutil
import tempfile

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from dan_jax import checkpoint, cli
from sims import bench


def run(mode: str, leaves: int, saves: int, every: int, fresh: bool = False) -> dict:
    rng = np.random.default_rng(0)
    tree = {f"k{j}": jnp.asarray(rng.random((64, 50), np.float32)) for j in range(leaves)}
    d = tempfile.mkdtemp()
    reused = ocp.StandardCheckpointer() if mode == "reuse" else None
    trace = []
    try:
        for i in range(saves):
            if fresh:  # new buffers every save, as a run's state is after every window
                tree = jax.tree.map(lambda x: x + 1.0, tree)
            if mode == "dan_jax":
                checkpoint.save(d, i, tree)
            else:
                c = reused or ocp.StandardCheckpointer()
                c.save(os.path.join(d, f"step_{i}"), jax.device_get(tree))
                c.wait_until_finished()
                if reused is None:
                    c.close()
            for old in sorted(os.listdir(d), key=lambda n: int(n.split("_")[-1]))[:-2]:
                shutil.rmtree(os.path.join(d, old))
            if (i + 1) % every == 0:
                trace.append({"saves": i + 1, "rss_mib": bench.memory_bytes()["rss_bytes"] / 2**20})
    finally:
        if reused is not None:
            reused.close()
        shutil.rmtree(d, ignore_errors=True)
    first, last = trace[0], trace[-1]
    per_save = (last["rss_mib"] - first["rss_mib"]) / max(last["saves"] - first["saves"], 1)
    return {
        "mode": mode,
        "fresh": fresh,
        "leaves": leaves,
        "bytes": leaves * 64 * 50 * 4,
        "trace": trace,
        "mib_per_save_after_first_point": per_save,
    }


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--leaves", type=cli.count(1, 10**6), default=400)
    p.add_argument("--saves", type=cli.count(1, 10**6), default=160)
    p.add_argument("--every", type=cli.count(), default=20, help="record RSS every this many saves")
    p.add_argument(
        "--modes",
        nargs="+",
        default=["dan_jax"],
        choices=["dan_jax", "raw", "reuse"],
        help="several share one process (later ones start from the earlier ones' memory): "
        "for comparable figures run one per process, as docs/reliability.md does",
    )
    p.add_argument(
        "--fresh",
        action="store_true",
        help="new arrays before every save (a run's state is new "
        "after every window); without it the same arrays are saved again",
    )
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.saves < args.every:
        p.error(f"--saves {args.saves} must be >= --every {args.every}")
    return args


def main(argv=None):
    args = parse_args(argv)
    results = []
    for mode in args.modes:
        r = run(mode, args.leaves, args.saves, args.every, args.fresh)
        results.append(r)
        print(
            f"{mode:8s}: {' '.join(str(round(t['rss_mib'])) for t in r['trace'])} MiB; "
            f"{r['mib_per_save_after_first_point']:.3f} MiB per save"
        )
    bench.write(
        args.out,
        "checkpoint_memory.json",
        {"benchmark": "checkpoint_memory", "config": vars(args), "results": results, **bench.facts()},
    )


if __name__ == "__main__":
    main()
