"""Memory held per compiled chunk call, after returning free heap pages (impure: process memory, files).

    python benchmarks/tools/call_memory.py --arms 4 --chunk 50 --calls 300 --out results/call_memory_cpu

The long run's resident memory grows by a few MiB per window on the CPU. This runs the
same closed loop (``sims`` arms, the long run's per-chunk reduction) for ``--calls``
compiled calls of ``--chunk`` steps, and after every ``--every`` calls returns the C
heap's free pages to the OS (glibc ``malloc_trim``) before reading the RSS: what grows
then is memory held, per call, rather than pages ``free`` kept for reuse.
"""

from __future__ import annotations

import jax

from dan_jax import CommandParams, OnlineParams, SafetyParams, cli, loop, runner
from dan_jax.loop import LoopConfig, LoopParams
from sims import bench


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arms", type=cli.arms, default=4)
    p.add_argument("--chunk", type=cli.count(), default=50, help="steps per compiled call")
    p.add_argument("--calls", type=cli.count(), default=300)
    p.add_argument("--every", type=cli.count(), default=10, help="trim and read the RSS every this many calls")
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.calls % args.every or args.calls < 3 * args.every:
        p.error("--calls must be a multiple of --every and at least 3 of them")
    return args


def main(argv=None):
    args = parse_args(argv)
    pop = bench.population("sims", args.arms, 0, impl="jax")
    params = LoopParams(safety=SafetyParams(), online=OnlineParams(), commands=CommandParams())
    state = bench.init_states(pop, bench.initial_dan(pop, 0, True), params, 1, args.arms)
    fn = loop.batched_rollout(
        pop.plant, pop.geometric, LoopConfig(update_slots=loop.auto_update_slots(args.arms)), model_axes=pop.axes
    )
    trace = []
    for _ in range(args.calls // args.every):
        state = runner.run(
            fn,
            state,
            pop.model,
            params,
            args.every * args.chunk,
            chunk=args.chunk,
            reduce=lambda r: jax.device_get(bench.chunk_sums(r)),
            progress=False,
        )[0]
        trimmed = bench.malloc_trim()
        trace.append(bench.memory_bytes()["rss_bytes"])
    # from the second point on: the first includes compilation and first allocations
    per_call = (trace[-1] - trace[1]) / (args.every * (len(trace) - 2))
    out = {
        "benchmark": "call_memory",
        "config": vars(args),
        "trimmed": trimmed,
        "rss_after_trim_MiB": [round(t / 2**20, 2) for t in trace],
        "held_bytes_per_call": per_call,
        **bench.facts(),
    }
    print(
        f"RSS after trim every {args.every} calls: {' '.join(f'{t / 2**20:.1f}' for t in trace)} MiB; "
        f"{per_call / 1024:.1f} KiB held per call of {args.chunk} steps x {args.arms} arms"
    )
    path = bench.write(args.out, "call_memory.json", out)
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
