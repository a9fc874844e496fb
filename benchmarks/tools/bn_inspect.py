"""Per-layer, per-arm BatchNorm statistics and kernel norms of a long run's checkpoints.

Reads every complete step in ``long_run.py``'s ``--checkpoint-dir`` (sims arms; the
template state is built for ``--arms`` arms, so it must match the run) and prints, per
step and layer, the largest running variance, the median arm's largest, the arm that
holds the maximum, and the Dense kernel norms (max and median over arms) as JSON.
Impure: reads files, prints.

    python benchmarks/tools/bn_inspect.py runs/long_run_hour/ckpt --arms 64 [--out FILE.json]

With ``--out`` the JSON goes to a file (never over an existing one) instead of stdout,
which MJX shares with its import messages ("Failed to import warp" without warp-lang).
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from dan_jax import CommandParams, OnlineParams, SafetyParams, checkpoint, cli, network
from dan_jax.loop import LoopParams
from sims import bench


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint_dir", type=cli.checkpoint_dir(), help="the long run's --checkpoint-dir")
    p.add_argument("--arms", type=cli.arms, default=64)
    p.add_argument(
        "--impl", choices=["jax", "warp"], default="jax", help="physics backend the run used (its state tree)"
    )
    p.add_argument(
        "--out", type=cli.out_file(new=True), default=None, help="write the JSON here (refused if the file exists)"
    )
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.out is not None and args.out.exists():
        p.error(f"--out {args.out} exists; not overwriting it")
    args.out = None if args.out is None else Path(args.out)
    return args


def main(argv=None):
    args = parse_args(argv)
    pop = bench.population("sims", args.arms, 0, impl=args.impl)
    v = network.init(jax.random.key(0), pop.geometric.n_muscles)  # a template: values are replaced
    params = LoopParams(safety=SafetyParams(), online=OnlineParams(), commands=CommandParams())
    like = bench.init_states(pop, v, params, 1, args.arms)
    out = {}
    for step in checkpoint.steps(args.checkpoint_dir):
        variables = checkpoint.restore(args.checkpoint_dir, like, step)[1].learner.variables
        row = {}
        for name, s in variables["batch_stats"].items():
            var = np.asarray(s["var"]).reshape(args.arms, -1)
            mean = np.abs(np.asarray(s["mean"])).reshape(args.arms, -1)
            row[name] = {
                "max_var": float(var.max()),
                "median_arm_max_var": float(np.median(var.max(1))),
                "max_var_arm": int(var.max(1).argmax()),
                "max_abs_mean": float(mean.max()),
                "median_arm_max_abs_mean": float(np.median(mean.max(1))),
            }
        for name, leaf in variables["params"].items():
            if "kernel" in leaf:
                norm = np.linalg.norm(np.asarray(leaf["kernel"]).reshape(args.arms, -1), axis=1)
                row[f"{name}_kernel_norm"] = {"max": float(norm.max()), "median": float(np.median(norm))}
        out[step] = row
    text = json.dumps(out, indent=1)
    if args.out is None:
        print(text)
    else:  # impure: file I/O; exclusive create, so a file made meanwhile is not replaced either
        with open(args.out, "x") as f:
            f.write(text + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
