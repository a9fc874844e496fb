"""A driver loop on a stand-in robot: the built-in arm in MuJoCo C at real time, learning as it runs.

The arm (``sims.mjc.RealTimeArm``: MuJoCo's C engine, not MJX) steps in its own thread,
one 8 ms period per 8 ms of wall time, and talks to the controller only through the
``dan_jax.driver.Robot`` interface a real driver implements: ``read()`` the newest
tensions, ``write(l)`` the next muscle lengths. The controller
(``dan_jax.controller.step``) runs the paper's safety mechanism, danger label and online
learning; with ``--schedule async`` the updates run in a worker thread
(``dan_jax.driver.AsyncLearner``). The commands are the paper's random motion.

On exit (the end of ``--seconds``, or Ctrl-C) the controller state is saved to
``--checkpoint``; the next run resumes from it (same learner, same buffer).

    python examples/robot_loop.py --seconds 60 --checkpoint out/robot_loop/ckpt
    python examples/robot_loop.py --seconds 60 --checkpoint out/robot_loop/ckpt   # resumes
    python examples/robot_loop.py --dan out/online_learning/dan --dan-arm 0        # warm start from simulation
    python examples/robot_loop.py --dan out/prior_lfw/dan --dan-input length+tension+wire \
        --modify --leash 20 --p-threshold 0.02     # [ours] the leashed wire prior modifies the commands

``--dan-input length+tension+wire`` [ours] gives the controller a DAN on ``[l, f, travel]``
(a saved one: ``online_learning.py --dan-input length+tension+wire --fleet-prior --no-online``)
and the arm encoders' wire lengths with each tension (``RealTimeArm(wire=True)``).
``--modify`` runs modification before each command with the measured best of
docs/experiments/modification.md: ``approach``, ``slew`` 2 mm, four lengthened candidates
up to 2 mm, and ``--leash`` / ``--p-threshold``.

Prints (and writes to ``--out``) the step latency, the commands the arm received too
late (missed deadlines), danger and learning counts.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import (
    CommandParams,
    ModifyParams,
    OnlineParams,
    PretrainParams,
    checkpoint,
    cli,
    commands,
    controller,
    driver,
    network,
    pretrain,
)
from dan_jax.controller import ControllerConfig, ControllerParams


def references(arm, seed: int, start: int, n_steps: int, chunk: int = 1250) -> np.ndarray:
    """The paper's random motion: (n_steps, m) ``l_ref`` [mm], made before the robot starts so
    the loop never waits for it (an hour is 18 MB)."""
    geo, cp, dt = arm.geometric, CommandParams(), arm.plant.dt

    @jax.jit
    def block(cs, key):
        def body(c, k):
            c, cmd = commands.step(k, c, geo, cp, dt)
            return c, cmd.l_ref

        return jax.lax.scan(body, cs, jax.random.split(key, chunk))

    k_init, key = jax.random.split(jax.random.fold_in(jax.random.key(seed), start))  # a resumed run: new motions
    cs = commands.init(k_init, geo, cp, theta0=arm.theta0)
    out = []
    for i in range(-(-n_steps // chunk)):
        cs, l_refs = block(cs, jax.random.fold_in(key, i))
        out.append(np.asarray(l_refs))
    return np.concatenate(out)[:n_steps]


def widen(variables, dan_input: str):
    """A length DAN widened to what ``dan_input`` needs (new inputs with zero weights)."""
    return network.widened(variables, dan_input != "length", dan_input == "length+tension+wire")


def initial_variables(arm, args):
    """A DAN learned in simulation (``--dan``, of ``--dan-input``'s width), or initial training on the
    geometric model (widened to ``--dan-input``)."""
    if args.dan:
        like = pretrain.pretrain(jax.random.key(0), arm.geometric, PretrainParams(n_samples=100, epochs=1))[0]
        like = widen(like, args.dan_input)
        n = checkpoint.metadata(args.dan).get("arms")
        if n is None:  # one network
            return checkpoint.restore(args.dan, like)[1]
        pop = jax.tree.map(lambda x: jnp.broadcast_to(x, (int(n),) + x.shape), like)
        return jax.tree.map(lambda x: x[args.dan_arm], checkpoint.restore(args.dan, pop)[1])
    pp = PretrainParams(epochs=args.pretrain_epochs)
    v = jax.jit(lambda k: pretrain.pretrain(k, arm.geometric, pp)[0])(jax.random.key(args.seed + 1000))
    return widen(v, args.dan_input)


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=cli.seconds, default=10.0, help="wall-clock (= robot) time to run [s]")
    p.add_argument(
        "--schedule",
        type=cli.choice("sync", "async"),
        default="async",
        help="online update inside the control step (the paper) or in a worker thread",
    )
    p.add_argument(
        "--checkpoint", type=cli.out_dir(), default=None, help="folder: resume from its latest state, save on exit"
    )
    p.add_argument(
        "--dan",
        type=cli.checkpoint_dir(),
        default=None,
        help="orbax folder of a DAN learned in simulation (warm start)",
    )
    p.add_argument("--dan-arm", type=cli.integer(0), default=0, help="which arm's DAN of a saved population")
    p.add_argument("--pretrain-epochs", type=cli.count(1, 10**5), default=100, help="initial training without --dan")
    p.add_argument("--c-diff", type=cli.nonnegative(1e4), default=20.0, help="[mm] OnlineParams.c_diff")
    p.add_argument(
        "--dan-input",
        type=cli.choice("length", "length+tension", "length+tension+wire"),
        default="length",
        help="what the DAN sees: the command (paper), [ours] and the tension, and the wire travel",
    )
    p.add_argument("--modify", action="store_true", help="muscle-length modification before each command")
    p.add_argument(
        "--leash",
        type=cli.positive(inf=True),
        default=float("inf"),
        help="with --modify: ModifyParams.leash [mm] (inf: none)",
    )
    p.add_argument(
        "--p-threshold",
        type=cli.real(0.0, 1.0, lo_open=True),
        default=ModifyParams().p_threshold,
        help="with --modify: ModifyParams.p_threshold (the paper's 0.1)",
    )
    cli.driver_flags(p)  # --prewarm-ms, --realtime-priority
    p.add_argument("--seed", type=cli.integer(0), default=0)
    p.add_argument("--out", type=cli.out_dir(), default=None, help="folder for robot_loop.json")
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built."""
    p = build_parser()
    args = p.parse_args(argv)
    if not args.modify and (np.isfinite(args.leash) or args.p_threshold != ModifyParams().p_threshold):
        p.error("--leash and --p-threshold set modification: use them with --modify")
    return args


def main(argv=None, arm=None) -> dict:
    """Run the loop; ``arm`` (a :class:`sims.arm.Arm`) skips building it again (tests)."""
    args = parse_args(argv)

    from sims import arm as arm_lib
    from sims import mjc
    from sims.config import ArmConfig

    if arm is None:
        arm = arm_lib.make_arm(None, ArmConfig(impl="jax"))
    m = arm.info.n_muscles
    params = ControllerParams(
        online=OnlineParams(c_diff=args.c_diff),
        modify=ModifyParams(
            method="approach", slew=2.0, n_relax=4, relax=2.0, leash=args.leash, p_threshold=args.p_threshold
        ),
    )
    config = ControllerConfig(schedule=args.schedule, dan_input=args.dan_input, modify=args.modify)
    resume = bool(args.checkpoint and checkpoint.steps(args.checkpoint))
    # resuming restores the learned network: a fresh one only gives the checkpoint's layout (no initial training)
    variables = widen(network.init(jax.random.key(0), m), args.dan_input) if resume else initial_variables(arm, args)
    state = controller.init(jax.random.key(args.seed), variables, m, params, l_current=arm.wire0)
    resumed_from = None
    if resume:
        state = controller.restore(args.checkpoint, state, config, l_current=arm.wire0)  # the arm restarts at rest
        resumed_from = int(state.t)
        print(
            f"resumed from {args.checkpoint} at step {resumed_from} ({int(state.learner.count)} buffered, "
            f"{int(state.learner.n_updates)} updates so far)"
        )
    wire = args.dan_input == "length+tension+wire"
    robot = mjc.RealTimeArm(mjc.physics_of(arm, args.seed), dt=arm.plant.dt, wire=wire)
    n_steps = int(round(args.seconds / arm.plant.dt))
    learner = driver.AsyncLearner(params.online, config.dan) if args.schedule == "async" else None
    t0 = time.perf_counter()
    stats = None
    try:
        state, stats = driver.run(
            robot,
            state,
            references(arm, args.seed, int(state.t), n_steps),
            n_steps,
            params,
            config,
            learner=learner,
            prewarm_s=args.prewarm_ms * 1e-3 if args.prewarm_ms > 0 else None,
            realtime_priority=args.realtime_priority,
        )
    except BaseException as e:  # Ctrl-C included: driver.run hands back the state it reached
        state = getattr(e, "controller_state", state)
        raise
    finally:  # keep what was learned
        if learner is not None:
            state = learner.finish(state)
            learner.close()
        if args.checkpoint and int(state.t) != (resumed_from or 0):  # nothing new: keep the last checkpoint
            path = controller.save(args.checkpoint, state, config, {"seed": args.seed})
            print(f"saved {path}")
    wall = time.perf_counter() - t0
    res = {
        "steps": n_steps,
        "wall_s": wall,
        "schedule": args.schedule,
        "dan_input": args.dan_input,
        "modify": args.modify,
        "leash_mm": args.leash if args.modify and np.isfinite(args.leash) else None,
        "p_threshold": args.p_threshold if args.modify else None,
        "prewarm_ms": args.prewarm_ms,
        "realtime_priority": args.realtime_priority,
        "resumed_from": resumed_from,
        "latency": stats.summary(),
        "robot": {
            "periods": robot.periods,
            "missed_deadlines": robot.missed,
            "physics_overruns": robot.overruns,
            "skipped_reads": robot.skipped_reads,
            "wake_late_ms_p99": float(np.percentile(robot.wake_late_s, 99) * 1e3) if robot.wake_late_s else None,
        },
        "danger_fraction": float(np.nanmean(stats.labels)) if n_steps > 1 else None,
        "buffered": int(state.learner.count),
        "updates_total": int(state.learner.n_updates),
        "async_updates": None
        if learner is None
        else {
            "swapped": learner.swapped,
            "delay_periods_max": max(learner.delays, default=0),
            "update_ms_median": float(np.median(learner.durations) * 1e3) if learner.durations else None,
        },
        "device": jax.devices()[0].platform,
        "cpu_count": os.cpu_count(),
        "command": " ".join(["python"] + sys.argv),
    }
    lat = res["latency"]
    print(
        f"{n_steps} periods ({args.schedule}): step median {lat['median_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms, "
        f"max {lat['max_ms']:.2f} ms; missed deadlines {robot.missed} (robot's count), physics overruns "
        f"{robot.overruns}; danger {res['danger_fraction']:.3f}; buffered {res['buffered']}, "
        f"updates {res['updates_total']}"
    )
    if args.out:
        d = Path(args.out)
        d.mkdir(parents=True, exist_ok=True)
        (d / "robot_loop.json").write_text(json.dumps(res, indent=2))
    res["_robot"], res["_state"] = robot, state  # for tests; not written
    return res


if __name__ == "__main__":
    driver.cpu_inline_dispatch()  # before the first JAX computation: each step runs on the driver's thread
    main()
