"""Closed-loop throughput against the physics floor, and sweep efficiency.

For each arm count, in one process and with the same arms and steps:

* ``physics``: the plant alone (MJX substeps + muscle law), fixed command;
* ``loop_nolearn``: + command generator, safety mechanism, DAN prediction, label;
* ``loop_learn``: + online learner, update every step (the paper);
* ``loop_full``: + muscle-length modification, update every step;
* ``loop_full_u8``: full loop with the learner's update amortised over 8 steps;
* ``loop_full_compact``: full loop, update every step, but at most ``ceil(arms / 64)``
  updates computed per step across the batch (`LoopConfig.update_slots`; pending arms
  beyond wait a step; ~0.4 % of arms have a pending datum per step in the paper's motion);
* ``loop_full_compact_mod``: ``loop_full_compact`` with the modification search run for at
  most ``ceil(arms / 4)`` flagged arms per step (`LoopConfig.modify_slots`; the rows of the
  modification variants record the flagged share and the most arms flagged in one step,
  so a row shows whether the slots sufficed, where the commands are the full loop's).
* ``loop_full_compact_approach``: ``loop_full_compact`` with the recommended modification
  [ours]: ``ModifyParams(method="approach", slew=2, n_relax=4, relax=2)``, the walk toward
  ``l_ref`` and the lengthened candidates judged in one batched DAN call (35 points) instead
  of the paper's line search (up to 30 sequential iterations of 10 candidates).
* ``loop_learn_compact_fused``, ``loop_full_compact_approach_fused``: the same with each
  update slot's 30 momentum-SGD steps run as one kernel (``LoopConfig(fused_update=True)``,
  :mod:`dan_jax.fused`) [ours]; the same updates up to float rounding.
  ``loop_full_compact_approach_fused_tf32``: the kernel with TF32 matmuls and 8 warps per
  arm (``fused_precision="default"``, ``fused_warps=8``), XLA's default precision on NVIDIA
  GPUs, the fastest kernel of ``tools/fused_update.py``.

Throughput is arm-control-steps per second (each step = 8 ms of robot time);
``overhead = physics time / loop time`` ratio is reported as loop/physics cost
(goal <= 1.25). ``--sweep`` also times 64 configs x (N/64) arms against N arms of
one config (goal >= 0.9). Compile times are recorded per variant.

``--backend jax warp`` times every variant once per physics backend of the plant
(`sims.config.ArmConfig.impl`: MJX's JAX implementation, MuJoCo Warp), in the same
process; rows carry the backend and the ratio is against that backend's physics.
The sweep runs on the first backend named.

    python benchmarks/throughput.py --quick                    # CPU, a few minutes
    python benchmarks/throughput.py --arms 256 1024 4096 --sweep --out benchmarks/results
    python benchmarks/throughput.py --arms 1 256 4096 --steps 64 --backend jax warp \
        --variants physics loop_full --out benchmarks/results  # needs warp-lang
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp

from dan_jax import cli, loop, pretrain, stack
from dan_jax.loop import LoopConfig, LoopParams
from sims import bench

VARIANTS = {
    "loop_nolearn": LoopConfig(learn=False),
    "loop_learn": LoopConfig(learn=True),
    "loop_full": LoopConfig(learn=True, modify=True),
    "loop_full_u8": LoopConfig(learn=True, modify=True, update_every=8),
    # [ours] at most ceil(arms / 64) learner updates computed per step across the batch
    # (online.update_some); the slot count is set per arm count in `variant`.
    "loop_full_compact": LoopConfig(learn=True, modify=True, update_slots=1),
    "loop_learn_compact": LoopConfig(learn=True, update_slots=1),
    # [ours] + at most ceil(arms / 4) modification searches per step (set per arm count in `variant`)
    "loop_full_compact_mod": LoopConfig(learn=True, modify=True, update_slots=1, modify_slots=1),
    # [ours] loop_full_compact with the recommended modification (docs/experiments/modification.md):
    # `approach` + slew 2 mm + 4 lengthened candidates, one batched DAN call over the walk instead
    # of the paper's 30 sequential line-search iterations
    "loop_full_compact_approach": LoopConfig(learn=True, modify=True, update_slots=1),
    # [ours] each update slot's 30 SGD steps in one kernel (LoopConfig.fused_update, dan_jax.fused)
    "loop_learn_compact_fused": LoopConfig(learn=True, update_slots=1, fused_update=True),
    "loop_full_compact_approach_fused": LoopConfig(learn=True, modify=True, update_slots=1, fused_update=True),
    # [ours] the same kernel with TF32 matmuls (XLA's default precision on NVIDIA GPUs) and 8 warps per arm
    "loop_full_compact_approach_fused_tf32": LoopConfig(
        learn=True, modify=True, update_slots=1, fused_update=True, fused_precision="default", fused_warps=8
    ),
}
# parameter options of a variant, on top of LoopParams(): {sub-params name: {field: value}}
_APPROACH = dict(method="approach", slew=2.0, n_relax=4, relax=2.0)
VARIANT_PARAMS = {
    "loop_full_compact_approach": dict(modify=_APPROACH),
    "loop_full_compact_approach_fused": dict(modify=_APPROACH),
    "loop_full_compact_approach_fused_tf32": dict(modify=_APPROACH),
}


def variant(name: str, n_arms: int) -> LoopConfig:
    cfg = VARIANTS[name]
    if cfg.update_slots:
        cfg = dataclasses.replace(cfg, update_slots=loop.auto_update_slots(n_arms))
    if cfg.modify_slots:
        cfg = dataclasses.replace(cfg, modify_slots=loop.auto_modify_slots(n_arms))
    return cfg


def population(arm, n: int):
    """``(models, axes, keys)``: n randomized copies of ``arm`` and their plant keys."""
    from sims import randomize

    models, axes = randomize.randomize(arm.nominal, jax.random.split(jax.random.key(1), n))
    return models, axes, jax.random.split(jax.random.key(2), n)


def physics_floor(arm, axes):
    """``fn(plant_states, models, command, n_steps)``: the plant alone under a fixed command, jitted."""

    def physics(s, m, c, nsteps):
        @jax.named_scope("physics")
        def body(s, k):
            s, meas = arm.plant.step(k, c, s, m)
            return s, meas.tension

        return jax.lax.scan(body, s, jax.random.split(jax.random.key(3), nsteps))

    return jax.jit(jax.vmap(physics, in_axes=(0, axes, 0, None)), static_argnums=3)


def loop_states(arm, variables, models, axes, keys, params: LoopParams):
    """The closed loop's initial states, every arm starting from the same ``variables``."""
    n = keys.shape[0]
    v = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), variables)
    init = lambda k, v, m: loop.init(k, arm.plant, arm.geometric, v, m, params)  # noqa: E731
    return jax.jit(jax.vmap(init, in_axes=(0, 0, axes)))(keys, v, models)


def flag_threshold(arm, state, models, axes, params: LoopParams, n_steps: int, share: float) -> float:
    """The p_threshold that the DAN's predictions for these arms' l_ref pass on ``share`` of the steps."""
    probe = loop.batched_rollout(arm.plant, arm.geometric, LoopConfig(learn=False), model_axes=axes)
    p_ref = jax.device_get(probe(state, models, params, n_steps)[1].p_ref)
    return float(jnp.quantile(jnp.asarray(p_ref), 1.0 - share))


def variant_params(name: str, params: LoopParams) -> LoopParams:
    """``params`` with the options of variant ``name`` (VARIANT_PARAMS)."""
    for sub, fields in VARIANT_PARAMS.get(name, {}).items():
        params = params.replace(**{sub: getattr(params, sub).replace(**fields)})
    return params


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arms", type=cli.arms, nargs="+", default=[1, 8, 32])
    p.add_argument("--steps", type=cli.count(), default=200, help="control steps per timed call")
    p.add_argument("--repeats", type=cli.count(1, 10**4), default=3)
    p.add_argument(
        "--variants",
        nargs="+",
        default=list(VARIANTS),
        choices=["physics", *VARIANTS],
        help="closed-loop variants to time (the physics floor is always timed)",
    )
    p.add_argument(
        "--backend",
        nargs="+",
        default=["jax"],
        choices=["jax", "warp"],
        help="physics backends of the plant, timed in this order in one process",
    )
    p.add_argument("--sweep", action="store_true", help="also time configs x arms against arms of one config")
    p.add_argument(
        "--flag-share",
        type=cli.real(0.0, 1.0),
        default=None,
        help="set the modification threshold so that the DAN flags this share of the timed steps (e.g. 0.15, "
        "what learned DANs flag); default the paper's p_threshold 0.1, which the pretrained DAN seldom "
        "passes in the first steps from rest, so modification would be timed on its unflagged path only",
    )
    p.add_argument("--quick", action="store_true", help="small CPU run (arms 1 4, 80 steps)")
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.quick:
        args.arms, args.steps, args.repeats = [1, 4], 80, 2
    if args.steps % 8 and "loop_full_u8" in args.variants:
        p.error("--steps must be a multiple of 8 (loop_full_u8 updates every 8 steps)")
    if "warp" in args.backend:
        try:
            import warp  # noqa: F401
        except ImportError:
            p.error("--backend warp needs warp-lang (pip install warp-lang)")
    return args


def main(argv=None):
    args = parse_args(argv)
    loop_variants = [v for v in args.variants if v != "physics"]
    from sims import arm as arm_lib
    from sims.config import ArmConfig

    info = bench.facts()
    if "warp" in args.backend:
        try:
            import warp

            info["warp"] = warp.__version__
        except ImportError:  # refused by parse_args already; kept for the record's version
            pass
    # one arm per backend; warp's contact buffer is shared by the arms of a batch
    arms = {b: arm_lib.make_arm(config=ArmConfig(impl=b, warp_max_arms=max(args.arms))) for b in args.backend}
    arm = arms[args.backend[0]]
    variables = jax.jit(lambda k: pretrain.pretrain(k, arm.geometric)[0])(jax.random.key(0))
    params = LoopParams()
    rows = []

    def save(sweep=None, complete=False):  # impure: after every row, so a run stopped by a time limit keeps its rows
        return bench.write(
            args.out,
            "throughput.json",
            {
                "rows": rows,
                "sweep": sweep,
                "steps_per_call": args.steps,
                "backends": args.backend,
                "complete": complete,
                **info,
            },
        )

    print(f"device {info['device']}  steps/call {args.steps}  backends {' '.join(args.backend)}")
    print(f"{'arms':>6} {'backend':>7} {'variant':>14} {'compile s':>10} {'arm-steps/s':>13} {'x physics time':>15}")
    for n in args.arms:
        for backend, arm in arms.items():
            models, axes, keys = population(arm, n)
            # physics floor
            pstate = jax.vmap(arm.plant.init, in_axes=(0, axes))(keys, models)
            cmd = jnp.broadcast_to(arm.wire0, (n, arm.plant.n_muscles))
            pf = physics_floor(arm, axes)
            t = time.perf_counter()
            pc = pf.lower(pstate, models, cmd, args.steps).compile()
            t_comp = time.perf_counter() - t
            t_phys, _ = bench.timed(lambda: pc(pstate, models, cmd), repeats=args.repeats)
            rows.append(
                dict(
                    arms=n,
                    backend=backend,
                    variant="physics",
                    compile_s=t_comp,
                    seconds=t_phys,
                    arm_steps_per_s=n * args.steps / t_phys,
                    ratio=1.0,
                )
            )
            print(
                f"{n:>6} {backend:>7} {'physics':>14} {t_comp:>10.1f} {n * args.steps / t_phys:>13,.0f} {1.0:>15.2f}",
                flush=True,
            )
            save()
            state = loop_states(arm, variables, models, axes, keys, params)
            run_params = params
            if args.flag_share is not None:
                thr = flag_threshold(arm, state, models, axes, params, args.steps, args.flag_share)
                run_params = params.replace(modify=params.modify.replace(p_threshold=thr))
                print(f"  flag threshold {thr:.3g} (DAN flags {args.flag_share:.0%} of these steps)", flush=True)
            for name in loop_variants:
                cfg = variant(name, n)
                vparams = variant_params(name, run_params)
                fn = loop.batched_rollout(arm.plant, arm.geometric, cfg, model_axes=axes)
                t = time.perf_counter()
                _, rec = jax.block_until_ready(fn(state, models, vparams, args.steps))
                t_comp = time.perf_counter() - t
                flags = {}
                if cfg.modify:
                    flagged = jax.device_get(rec.modified)  # (arms, steps)
                    flags = dict(
                        flagged_fraction=float(flagged.mean()),
                        flagged_per_step_max=int(flagged.sum(0).max()),
                        modify_slots=cfg.modify_slots or None,
                        p_threshold=float(vparams.modify.p_threshold),
                    )
                t_loop, _ = bench.timed(lambda: fn(state, models, vparams, args.steps), repeats=args.repeats)
                rows.append(
                    dict(
                        arms=n,
                        backend=backend,
                        variant=name,
                        compile_s=t_comp,
                        seconds=t_loop,
                        arm_steps_per_s=n * args.steps / t_loop,
                        ratio=t_loop / t_phys,
                        **flags,
                    )
                )
                print(
                    f"{n:>6} {backend:>7} {name:>14} {t_comp:>10.1f} {n * args.steps / t_loop:>13,.0f} "
                    f"{t_loop / t_phys:>15.2f}",
                    flush=True,
                )
                save()
            # process peak so far (covers the backends timed before this one)
            rows[-1]["peak_memory_bytes"] = bench.peak_memory_bytes()
            save()
    arm = arms[args.backend[0]]

    sweep = None
    if args.sweep:
        n = max(args.arms)
        c = 64 if n >= 64 else max(1, n // 2)
        models, axes, keys = population(arm, n)
        state = loop_states(arm, variables, models, axes, keys, params)
        grid = stack(
            [
                params.replace(online=params.online.replace(c_diff=5.0 + i, learning_rate=0.001 * (1 + i % 8)))
                for i in range(c)
            ]
        )
        grid = jax.tree.map(lambda x: jnp.repeat(x, n // c, axis=0), grid)
        cfg = VARIANTS["loop_full_u8"]
        one = loop.batched_rollout(arm.plant, arm.geometric, cfg, model_axes=axes)
        many = loop.batched_rollout(arm.plant, arm.geometric, cfg, model_axes=axes, params_axes=0)
        t_one, _ = bench.timed(lambda: one(state, models, params, args.steps), repeats=args.repeats)
        t_many, _ = bench.timed(lambda: many(state, models, grid, args.steps), repeats=args.repeats)
        sweep = dict(
            arms=n,
            configs=c,
            arms_per_config=n // c,
            one_config_s=t_one,
            sweep_s=t_many,
            efficiency=t_one / t_many,
            backend=args.backend[0],
        )
        print(f"sweep: {c} configs x {n // c} arms vs {n} arms of one config: efficiency {t_one / t_many:.2f}")
    path = save(sweep, complete=True)
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
