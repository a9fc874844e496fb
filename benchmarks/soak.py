"""Soak: >= 1e7 arm-control-steps of the closed loop with random faults on every arm.

Every arm of a randomized population runs the paper's whole loop (random motion,
muscle-length modification, safety mechanism, online learning, updating once more
than ``--n-thre`` data are kept, the update amortised over ``--update-every`` steps) while :func:`dan_jax.faults.random`
injects, per arm and kind, fault episodes of ``--duration`` steps starting with
probability ``--rate`` per step: tension sensor
stuck / zero / spike / NaN / inf, stuck or slow motor, slack wire, sudden payload
(sims: +kg on the hand; toy: joint torque). Each chunk's records are reduced on the
device to a few counters and two overshoot histograms, so memory stays flat.

Reported (``soak.json``): non-finite commands (must be 0), largest relaxation vs its
bound ``c_gain (f_clip - f_thre)``, data the learner kept on faulted steps (must be
0), arms whose learner state went non-finite (must be 0), fault counts per kind, and
the distribution of the true tension's overshoot above ``f_thre`` (1 N bins:
fraction of arm-steps above, percentiles, max), on healthy and on faulted steps.

    python benchmarks/soak.py --quick --out benchmarks/results          # CPU, a few minutes
    python benchmarks/soak.py --arms 4096 --steps 2500 --out DIR        # 1.02e7 arm-steps, GPU
    python benchmarks/soak.py --plant toy --quick                       # pure-JAX test plant
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import CommandParams, OnlineParams, SafetyParams, cli, faults, loop, runner
from dan_jax.loop import LoopConfig, LoopParams
from sims import bench
from sims.config import IMPLS


def make_reduce(pop, f_thre):
    bins = bench.OVERSHOOT_MAX + 1

    @jax.jit
    def reduce(rec):
        e = rec.extras
        over = jnp.maximum(pop.peak(e) - f_thre, 0.0)
        idx = jnp.clip(jnp.floor(over), 0, bench.OVERSHOOT_MAX).astype(jnp.int32).ravel()
        faulted = rec.fault != 0
        hist = lambda mask: jnp.zeros(bins, jnp.int32).at[idx].add(mask.ravel().astype(jnp.int32))  # noqa: E731
        above = over > 0
        return dict(
            arm_steps=jnp.asarray(rec.fault.size, jnp.int32),
            nonfinite_commands=jnp.sum(~jnp.all(jnp.isfinite(e.command), -1)),
            nonfinite_applied=jnp.sum(~jnp.all(jnp.isfinite(e.applied), -1)),
            dl_max=jnp.max(rec.dl_max),
            faulted_steps=jnp.sum(faulted),
            kind_steps=jnp.stack([jnp.sum((rec.fault >> i) & 1) for i in range(faults.N_KINDS)]),
            reading_invalid_steps=jnp.sum((rec.fault & faults.READING_INVALID) > 0),
            added=jnp.sum(rec.added),
            added_on_faulted=jnp.sum(rec.added & faulted),
            updates=jnp.sum(rec.updated),
            nonfinite_physics=jnp.sum(~rec.finite),
            hist_healthy=hist(above & ~faulted),
            hist_faulted=hist(above & faulted),
            max_over_healthy=jnp.max(jnp.where(~faulted, over, 0.0)),
            max_over_faulted=jnp.max(jnp.where(faulted, over, 0.0)),
        )

    return reduce


def summarize_overshoot(hist, n, peak):
    return {
        "fraction_of_steps_above_f_thre": float(hist.sum() / max(n, 1)),
        "steps_above": int(hist.sum()),
        "percentiles_N": bench.percentiles_from_hist(hist, peak),
        "max_N": float(peak),
    }


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plant", choices=["sims", "toy"], default="sims")
    p.add_argument("--arms", type=cli.arms, default=4096)
    p.add_argument("--steps", type=cli.count(), default=2500, help="control steps (8 ms each)")
    p.add_argument("--chunk", type=cli.count(), default=250, help="steps per compiled call")
    p.add_argument("--update-every", type=cli.count(), default=10, help="learner update amortised over this many steps")
    p.add_argument(
        "--n-thre",
        type=cli.count(0, 10**6),
        default=5,
        help="learner updates once its buffer holds more than this [ours: the paper's 30 is rarely reached "
        "in a soak's few seconds of robot time, and the point is to train while faults happen]",
    )
    p.add_argument(
        "--rate", type=cli.real(0.0, 1.0), default=2e-4, help="per kind, per step probability that an episode starts"
    )
    p.add_argument("--duration", type=cli.count(), default=100, help="[steps] length of a fault episode")
    p.add_argument(
        "--payload",
        type=cli.nonnegative(1e7),
        default=None,
        help="payload magnitude (sims: kg, default 2; toy: N mm, default 6000)",
    )
    p.add_argument(
        "--no-modify",
        action="store_true",
        help="leave muscle-length modification off (on by default: every part of the loop runs while faults happen)",
    )
    p.add_argument("--seed", type=cli.seed, default=0)
    p.add_argument(
        "--impl",
        choices=IMPLS,
        default="auto",
        help="physics backend of the sims arms (auto: MuJoCo Warp on a GPU with warp-lang)",
    )
    p.add_argument("--quick", action="store_true", help="small CPU run: 32 arms x 500 steps (toy: 256 x 2000)")
    p.add_argument("--out", type=cli.out_dir(), default=None, help="folder for soak.json")
    p.add_argument("--no-progress", action="store_true")
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.quick:
        args.arms, args.steps = (32, 500) if args.plant == "sims" else (256, 2000)
    if args.steps % args.chunk or args.chunk % args.update_every:
        p.error("--steps must be a multiple of --chunk, and --chunk of --update-every")
    return args


def main(argv=None):
    args = parse_args(argv)
    payload = args.payload if args.payload is not None else (2.0 if args.plant == "sims" else 6000.0)
    facts = bench.facts()
    print(
        f"device {facts['device']}: soak {args.arms} {args.plant} arms x {args.steps} steps = "
        f"{args.arms * args.steps:.3g} arm-steps, fault rate {args.rate}/kind/step, {args.duration}-step episodes"
    )

    fault_params = lambda m: faults.random(args.rate, args.duration, {"PAYLOAD": payload}, n_arms=args.arms)  # noqa: E731
    pop = bench.population(args.plant, args.arms, args.seed, fault_params, impl=args.impl)
    params = LoopParams(safety=SafetyParams(), online=OnlineParams(n_thre=args.n_thre), commands=CommandParams())
    t = time.perf_counter()
    v = bench.initial_dan(pop, args.seed, args.quick)
    jax.block_until_ready(v)
    t_pre = time.perf_counter() - t
    state = bench.init_states(pop, v, params, args.seed + 1, args.arms)
    fn = loop.batched_rollout(
        pop.plant,
        pop.geometric,
        LoopConfig(modify=not args.no_modify, update_every=args.update_every, record_extras=True),
        model_axes=pop.axes,
    )
    reduce = make_reduce(pop, params.safety.f_thre)
    totals, marks = {}, []

    def keep(rec):
        r = jax.device_get(reduce(rec))
        for k, x in r.items():
            x = np.asarray(x, np.float64 if k.startswith("max") or k == "dl_max" else np.int64)
            totals[k] = (
                x
                if k not in totals
                else (np.maximum(totals[k], x) if k.startswith("max") or k == "dl_max" else totals[k] + x)
            )
        marks.append(time.perf_counter())

    t0 = time.perf_counter()
    state, _ = runner.run(
        fn,
        state,
        pop.model,
        params,
        args.steps,
        chunk=args.chunk,
        reduce=keep,
        progress=not args.no_progress,
        desc="soak",
    )
    jax.block_until_ready(state)
    wall = time.perf_counter() - t0
    first = marks[0] - t0  # includes the compile
    steady = (marks[-1] - marks[0]) / max(len(marks) - 1, 1)
    learner_ok = bench.all_finite((state.learner.variables, state.learner.buffer_l, state.learner.buffer_p))
    sp = params.safety
    n = int(totals["arm_steps"])
    result = {
        "arm_steps": n,
        "nonfinite_commands": int(totals["nonfinite_commands"]),
        "nonfinite_commands_after_motor_faults": int(totals["nonfinite_applied"]),
        "dl_max_mm": float(totals["dl_max"]),
        "dl_bound_mm": float(sp.c_gain * (sp.f_clip - sp.f_thre)),
        "faulted_arm_steps": int(totals["faulted_steps"]),
        "faulted_fraction": float(totals["faulted_steps"] / n),
        "fault_steps_by_kind": {k: int(c) for k, c in zip(faults.KINDS, totals["kind_steps"])},
        "reading_invalid_steps": int(totals["reading_invalid_steps"]),
        "data_kept": int(totals["added"]),
        "data_kept_on_faulted_steps": int(totals["added_on_faulted"]),
        "updates": int(totals["updates"]),
        "learner_nonfinite_arms": int((~learner_ok).sum()),
        "bn_stats": bench.bn_stats(state.learner.variables),
        "nonfinite_physics_arm_steps": int(totals["nonfinite_physics"]),
        "overshoot_healthy": summarize_overshoot(
            totals["hist_healthy"], n - int(totals["faulted_steps"]), totals["max_over_healthy"]
        ),
        "overshoot_faulted": summarize_overshoot(
            totals["hist_faulted"], int(totals["faulted_steps"]), totals["max_over_faulted"]
        ),
    }
    timing = {
        "pretrain_s": t_pre,
        "wall_s": wall,
        "first_chunk_incl_compile_s": first,
        "steady_arm_steps_per_s": args.arms * args.chunk / steady if len(marks) > 1 else None,
        "peak_memory_bytes": bench.peak_memory_bytes(),
        **bench.memory_bytes(),
    }
    out = {
        "benchmark": "soak",
        "config": vars(args),
        "f_thre": float(sp.f_thre),
        "result": result,
        "timing": timing,
        "physics": pop.impl,
        **facts,
    }
    path = bench.write(args.out, "soak.json", out)
    print(
        f"{n:,} arm-steps, {result['faulted_fraction']:.1%} faulted; non-finite commands {result['nonfinite_commands']}; "
        f"dl max {result['dl_max_mm']:.1f} mm (bound {result['dl_bound_mm']:.0f}); kept on faulted steps "
        f"{result['data_kept_on_faulted_steps']}; non-finite learners {result['learner_nonfinite_arms']}"
    )
    for name in ("overshoot_healthy", "overshoot_faulted"):
        o = result[name]
        print(
            f"  {name}: {o['fraction_of_steps_above_f_thre']:.2%} of steps above f_thre, {o['percentiles_N']}, max {o['max_N']:.0f} N"
        )
    print(
        f"  wall {wall:.1f} s (first chunk incl. compile {first:.1f} s), steady {timing['steady_arm_steps_per_s'] or 0:,.0f} arm-steps/s"
    )
    if path:
        print(f"wrote {path}")
    bad = result["nonfinite_commands"] or result["data_kept_on_faulted_steps"] or result["learner_nonfinite_arms"]
    raise SystemExit(1 if bad else 0)


if __name__ == "__main__":
    main()
