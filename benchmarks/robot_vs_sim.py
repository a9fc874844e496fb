"""The stand-in robot against the batched simulation: the same arm learning under the same protocol.

* **stand-in robot**: one randomized actual arm of the built-in arm in MuJoCo's C engine,
  stepped at real time in its own thread (``sims.mjc.RealTimeArm``), driven through
  ``dan_jax.driver.run`` exactly as ``examples/robot_loop.py`` drives it (the
  asynchronous learner by default, ``--schedule sync`` for the paper's);
* **batched simulation**: the same actual arm in MJX with the plant inside ``jit``
  (``dan_jax.loop``, the paper's synchronous rule), ``--sim-copies`` copies in one batch,
  each with its own motion and plant noise: the spread that another random motion alone
  gives.

Both start from the same initial DAN (trained on the geometric model), follow the paper's
random motion with the safety mechanism on and modification off, and learn for
``--seconds``. Every snapshot (0, 1/3, 2/3, 3/3 of the time) is scored on one held-out
stream of the same arm (another motion, recorded in the C engine with learning off):
agreement of ``p_pred > 0.1`` with the label (the paper's number), balanced accuracy,
ROC-AUC. The stand-in's curve should lie within the simulation's spread.

    python benchmarks/robot_vs_sim.py --quick                 # 20 s, 2 copies (CPU, about 3 min)
    python benchmarks/robot_vs_sim.py --out runs/robot_vs_sim # 300 s, 8 copies (CPU, about 20 min, quiet machine)

Impure: the stand-in runs at wall-clock time; keep the machine otherwise idle.
"""

from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import OnlineParams, PretrainParams, cli, controller, driver, experiments, loop, metrics, network, pretrain
from dan_jax.controller import ControllerConfig, ControllerParams
from dan_jax.loop import LoopConfig, LoopParams
from sims import bench


def record(physics, l_refs, v, params) -> np.ndarray:
    """Labels of a closed-loop run on the C arm with the safety mechanism, learning off (no clock)."""
    m = l_refs.shape[1]
    state = controller.init(jax.random.key(0), v, m, params, l_current=physics.wire)
    fast = controller.PackedStep(state, params, ControllerConfig(learn=False))
    packed = fast.pack(state)
    f = np.zeros(m, np.float32)
    labels = np.full(len(l_refs), np.nan)
    for t in range(len(l_refs) + 1):
        packed, sent, info = fast(packed, l_refs[min(t, len(l_refs) - 1)], f)
        if t:
            labels[t - 1] = fast.info(info).label
        if t < len(l_refs):
            f = physics.step(np.asarray(sent, np.float64)).astype(np.float32)
    return labels


def scores(variables, l_ev, y_ev) -> dict:
    p = network.predict(variables, jnp.asarray(l_ev))
    s = metrics.scores(p, jnp.asarray(y_ev))
    return dict(
        agreement=float(s.agreement),
        balanced_accuracy=float(s.balanced_accuracy),
        roc_auc=float(metrics.roc_auc(p, jnp.asarray(y_ev))),
    )


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="20 s of learning, 2 copies, 20 s of evaluation")
    p.add_argument("--seconds", type=cli.seconds, default=300.0, help="learning time [s] (wall time of the stand-in)")
    p.add_argument("--eval-seconds", type=cli.seconds, default=120.0, help="held-out stream [s]")
    p.add_argument("--sim-copies", type=cli.count(1, 4096), default=8, help="copies of the arm in the batched run")
    p.add_argument(
        "--arm",
        type=cli.integer(0),
        default=3,
        help="which of --candidates randomized arms (seed --seed); 3 of 4 is one with frequent danger",
    )
    p.add_argument("--candidates", type=cli.count(1, 10**4), default=4)
    p.add_argument("--schedule", type=cli.choice("async", "sync"), default="async", help="the stand-in's schedule")
    p.add_argument("--prewarm-ms", type=cli.nonnegative(7.0), default=1.0, help="[ms] driver.run(prewarm_s=...)")
    p.add_argument("--chunk", type=cli.count(1, 10**6), default=625, help="steps per compiled chunk of the batched run")
    p.add_argument("--seed", type=cli.integer(0), default=0)
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.quick:
        args.seconds, args.eval_seconds, args.sim_copies = 20.0, 20.0, 2
    if args.arm >= args.candidates:
        parser.error(f"--arm {args.arm} must be below --candidates {args.candidates}")
    return args


def main(argv=None):
    args = parse_args(argv)
    from dan_jax.testing import load_script  # here: it builds arrays at import, after cpu_inline_dispatch()

    robot_loop = load_script(Path(__file__).resolve().parents[1] / "examples" / "robot_loop.py")  # its motion
    from sims import arm as arm_lib
    from sims import mjc
    from sims import randomize as rnd
    from sims.config import ArmConfig

    t_start = time.perf_counter()
    info = bench.facts()
    arm = arm_lib.make_arm(None, ArmConfig(impl="jax"))
    dt, m = arm.plant.dt, arm.info.n_muscles
    n = int(round(args.seconds / dt))
    chunk = min(args.chunk, n)
    n = n - n % (3 * chunk) if n >= 3 * chunk else n  # snapshots fall on chunk boundaries
    snap_steps = [0, n // 3, 2 * n // 3, n] if n >= 3 * chunk else [0, n]
    online = OnlineParams()
    v0 = jax.jit(lambda k: pretrain.pretrain(k, arm.geometric, PretrainParams())[0])(jax.random.key(args.seed + 1000))
    models, axes = rnd.randomize(arm.nominal, jax.random.split(jax.random.key(args.seed), args.candidates))

    # the held-out stream: another motion of the same arm in the C engine, learning off
    cparams = ControllerParams(online=online)
    l_ev = robot_loop.references(arm, args.seed + 77, 0, int(round(args.eval_seconds / dt)))
    y_ev = record(mjc.randomized_physics(arm, models, args.arm, seed=args.seed + 77), l_ev, v0, cparams)
    print(f"held-out stream: {len(l_ev)} steps, danger {np.nanmean(y_ev):.2%}")

    # 1. the stand-in robot, at real time
    config = ControllerConfig(schedule=args.schedule)
    robot = mjc.RealTimeArm(mjc.randomized_physics(arm, models, args.arm, seed=args.seed), dt=dt)
    state = controller.init(jax.random.key(args.seed), v0, m, cparams, l_current=robot.physics.wire)
    robot_snaps = {0: v0}

    def on_step(i, s, step_info):  # after the write: keep the network at the snapshot steps
        if i + 1 in snap_steps:
            robot_snaps[i + 1] = s.learner.variables

    learner = driver.AsyncLearner(online, config.dan) if args.schedule == "async" else None
    t0 = time.perf_counter()
    try:
        state, stats = driver.run(
            robot,
            state,
            robot_loop.references(arm, args.seed, 0, n),
            n,
            cparams,
            config,
            learner=learner,
            on_step=on_step,
            prewarm_s=args.prewarm_ms * 1e-3 if args.prewarm_ms > 0 else None,
        )
    finally:
        if learner is not None:
            learner.close()
    robot_wall = time.perf_counter() - t0
    robot_row = dict(
        schedule=args.schedule,
        wall_s=robot_wall,
        updates=int(state.learner.n_updates),
        danger_fraction=float(np.nanmean(stats.labels)),
        missed_deadlines=robot.missed,
        physics_overruns=robot.overruns,
        latency=stats.summary(),
        snapshots=[dict(t_s=k * dt, **scores(robot_snaps[k], l_ev, y_ev)) for k in snap_steps],
    )
    print(f"stand-in robot: {robot_wall:.0f} s wall, {robot_row['updates']} updates, missed {robot.missed}")

    # 2. the batched simulation: the same actual arm, --sim-copies motions in one batch
    k = args.sim_copies
    tiled = loop.map_arm_leaves(lambda x: jnp.concatenate([x[args.arm : args.arm + 1]] * k), models, axes)
    params = LoopParams(online=online)
    # compacted updates: the same results as the paper's per-step loop when the slots suffice (tested), faster
    fn = loop.batched_rollout(
        arm.plant, arm.geometric, LoopConfig(update_slots=loop.auto_update_slots(k)), model_axes=axes
    )
    init = jax.jit(
        jax.vmap(lambda key, mm: loop.init(key, arm.plant, arm.geometric, v0, mm, params), in_axes=(0, axes))
    )
    s0 = init(jax.random.split(jax.random.key(args.seed + 1), k), tiled)
    t0 = time.perf_counter()
    _, snaps, tally, _ = experiments.learn(
        fn, s0, tiled, params, n * dt, [t * dt for t in snap_steps[1:]], dt, chunk, progress=False
    )
    sim_wall = time.perf_counter() - t0
    sim_rows = []
    for t in snap_steps:
        per = [scores(v0, l_ev, y_ev)] * k if t == 0 else None
        if per is None:
            v = snaps[min(snaps, key=lambda s: abs(s - t * dt))]
            per = [scores(jax.tree.map(lambda x: x[j], v), l_ev, y_ev) for j in range(k)]
        sim_rows.append(
            dict(
                t_s=t * dt,
                **{f"{q}_mean": float(np.mean([p[q] for p in per])) for q in per[0]},
                **{f"{q}_min": float(np.min([p[q] for p in per])) for q in per[0]},
                **{f"{q}_max": float(np.max([p[q] for p in per])) for q in per[0]},
            )
        )
    sim_row = dict(
        copies=k,
        wall_s=sim_wall,
        updates=[int(x) for x in np.asarray(tally.updated)],
        snapshots=sim_rows,
    )
    print(f"batched simulation: {k} copies, {sim_wall:.0f} s wall")

    print(f"\nheld-out scores (device {info['device']}); simulation: mean [min, max] over {k} motions")
    print(f"{'t [s]':>6s} {'robot BA':>9s} {'sim BA':>22s} {'robot AUC':>10s} {'sim AUC':>22s}")
    for r, s in zip(robot_row["snapshots"], sim_rows):
        print(
            f"{r['t_s']:6.0f} {r['balanced_accuracy']:9.3f} {s['balanced_accuracy_mean']:8.3f} "
            f"[{s['balanced_accuracy_min']:.3f}, {s['balanced_accuracy_max']:.3f}] {r['roc_auc']:10.3f} "
            f"{s['roc_auc_mean']:8.3f} [{s['roc_auc_min']:.3f}, {s['roc_auc_max']:.3f}]"
        )
    res = dict(
        arm=args.arm,
        candidates=args.candidates,
        seed=args.seed,
        seconds=n * dt,
        eval_seconds=args.eval_seconds,
        eval_danger_fraction=float(np.nanmean(y_ev)),
        robot=robot_row,
        simulation=sim_row,
        wall_s=time.perf_counter() - t_start,
        **info,
    )
    path = bench.write(args.out, "robot_vs_sim.json", res)
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    driver.cpu_inline_dispatch()  # before the first JAX computation, as examples/robot_loop.py
    main()
