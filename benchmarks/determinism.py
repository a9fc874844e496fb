"""Is the closed loop bit-identical run to run on this device? (impure: timing, files)

    python benchmarks/determinism.py --arms 4 --steps 500 --out DIR      # CPU, a minute
    python benchmarks/determinism.py --arms 256 --steps 5000 --out DIR   # GPU; run it in two
        processes (and with XLA_FLAGS=--xla_gpu_deterministic_ops=true) and compare digests

One process builds the ``sims`` population (randomized arms, one initially trained DAN),
runs the whole loop (safety mechanism, DAN, modification, online learning) for
``--steps`` control steps twice from the same seed with the same compiled program, and
once from the state rebuilt afresh, and writes the SHA-256 of every run's final state
and records, plus the first step at which two runs' records part (if they do). The
same digest in two processes means bit-identical across processes; the ``XLA_FLAGS``
in effect are recorded with it. Tests cover the CPU (``tests/test_determinism.py``);
this is for the device the tests never see.
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np

from dan_jax import CommandParams, OnlineParams, SafetyParams, checkpoint, cli, loop, runner
from dan_jax.loop import LoopConfig, LoopParams
from sims import bench
from sims.config import IMPLS


def first_divergence(a, b) -> int | None:
    """The first control step at which two runs' records differ (None: identical)."""
    steps = None
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        if x.shape != y.shape:
            return 0
        differ = ~((x == y) | (np.isnan(x) & np.isnan(y))) if np.issubdtype(x.dtype, np.floating) else x != y
        if not differ.any():
            continue
        if x.ndim < 2:  # not a per-arm, per-step record: no step to name
            return 0
        s = int(np.argwhere(differ.reshape(differ.shape[0], differ.shape[1], -1).any(-1))[:, 1].min())
        steps = s if steps is None else min(steps, s)
    return steps


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arms", type=cli.arms, default=4)
    p.add_argument("--steps", type=cli.count(), default=500, help="control steps per run")
    p.add_argument("--chunk", type=cli.count(), default=250)
    p.add_argument("--seed", type=cli.seed, default=0)
    p.add_argument("--impl", choices=IMPLS, default="jax", help="physics backend")
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.steps % args.chunk:
        p.error(f"--steps ({args.steps}) must be a multiple of --chunk ({args.chunk})")
    return args


def main(argv=None):
    args = parse_args(argv)
    facts = bench.facts()
    t0 = time.perf_counter()
    pop = bench.population("sims", args.arms, args.seed, impl=args.impl)
    params = LoopParams(safety=SafetyParams(), online=OnlineParams(), commands=CommandParams())
    v = bench.initial_dan(pop, args.seed, True)
    fn = loop.batched_rollout(
        pop.plant, pop.geometric, LoopConfig(update_slots=loop.auto_update_slots(args.arms)), model_axes=pop.axes
    )

    def one_run():
        state = bench.init_states(pop, v, params, args.seed + 1, args.arms)
        state, recs = runner.run(fn, state, pop.model, params, args.steps, chunk=args.chunk, progress=False)
        return jax.device_get(state), runner.concat(recs)

    runs = [one_run() for _ in range(3)]
    digests = [{"state": checkpoint.digest(s), "records": checkpoint.digest(r)} for s, r in runs]
    out = {
        "benchmark": "determinism",
        "config": vars(args),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "digests": digests,
        "within_process_identical": len({d["state"] + d["records"] for d in digests}) == 1,
        "first_divergent_step": [first_divergence(runs[0][1], r[1]) for r in runs[1:]],
        "updates": int(np.asarray(runs[0][0].learner.n_updates).sum()),
        "wall_s": time.perf_counter() - t0,
        **facts,
    }
    print(
        f"device {facts['device']} XLA_FLAGS={out['xla_flags']!r}: {args.arms} arms x {args.steps} steps, "
        f"{out['updates']} learner updates; identical within the process: {out['within_process_identical']} "
        f"(first divergent step {out['first_divergent_step']}); state {digests[0]['state'][:16]} "
        f"records {digests[0]['records'][:16]}"
    )
    path = bench.write(args.out, "determinism.json", out)
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
