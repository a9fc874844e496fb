"""The paper's online-learning experiment (Sec. IV-B) on a population of randomized arms.

Every arm starts from the DAN trained on the geometric model, moves randomly for
``--seconds`` of robot time with the safety mechanism and online learning on, and
its DAN is saved at 0, 1/3, 2/3 and 3/3 of the run (the paper: 0/100/200/300 s).
Each saved network is then evaluated, without learning, on *other* random motions
of the same arm for ``--eval-seconds``: how often ``p_pred > 0.1`` agrees with the
danger label (the paper's 72 % at 300 s), balanced accuracy, precision, recall, and
the never-danger baseline.

    python examples/online_learning.py                       # CPU default, a few minutes
    python examples/online_learning.py --arms 256 --seconds 300   # the paper's protocol, GPU
    python examples/online_learning.py --fleet-prior              # [ours] start from other arms' experience
    python examples/online_learning.py --fleet-prior --dan-input length+tension --no-online  # [ours] the best DAN at 300 s

Writes ``OUT/metrics.json``, ``OUT/timeline.png``, ``OUT/accuracy.png`` and the
learned networks (``OUT/dan/step_*``, orbax).
"""

from __future__ import annotations

import time

import numpy as np

from dan_jax import CommandParams, OnlineParams, SafetyParams, checkpoint, cli, experiments, loop
from dan_jax.loop import LoopConfig, LoopParams
from sims import scripts as common


def build_parser():
    p = common.parser(__doc__.splitlines()[0], arms=8, seconds=120.0)
    p.add_argument(
        "--eval-seconds",
        type=cli.seconds,
        default=None,
        help="evaluation run per snapshot [s] (default: --seconds / 4, in whole chunks)",
    )
    p.add_argument("--no-online", action="store_true", help="ablation: no online learning (initial training only)")
    p.add_argument(
        "--dan-input",
        choices=list(loop.DAN_INPUTS),
        default="length",
        help="what the DAN sees: the command (paper), the joint target (ablation) or [ours] the command and the "
        "tension measured before it (and the wire travel from the measured wire length)",
    )
    p.add_argument("--own-dan", action="store_true", help="each arm pretrains its own initial DAN")
    p.add_argument("--learning-rate", type=cli.positive(10.0), default=OnlineParams().learning_rate)
    p.add_argument("--c-diff", type=cli.nonnegative(1e4), default=OnlineParams().c_diff, help="[mm]")
    p.add_argument("--n-max", type=cli.count(1, 10**6), default=OnlineParams().n_max)
    p.add_argument("--f-thre", type=cli.positive(1e5), default=SafetyParams().f_thre, help="[N]")
    common.add_wire_args(p)
    common.add_prior_args(p)
    p.add_argument(
        "--balance",
        type=cli.real(0.0, 1.0),
        default=OnlineParams().balance,
        help="buffer replacement once full: 0 = FIFO (paper), 1 = drop the majority class's oldest row [ours]",
    )
    return p


def parse_args(argv=None):
    """Flags checked and durations fitted to whole chunks, before anything is built."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.fleet_prior and (args.own_dan or args.dan_input == "joint"):
        p.error(
            "--fleet-prior is one initial DAN for all arms on muscle lengths: not with --own-dan or --dan-input joint"
        )
    # the snapshots at 1/3 and 2/3 of the run fall on chunk boundaries too
    common.fit_durations(p, args, eval_fraction=0.25, snapshot_fractions=(0.0, 1 / 3, 2 / 3, 1.0))
    common.auto_scale(p, args, argv, {"f_thre": "tension", "c_diff": "length"})
    return args


def main(argv=None):
    args = parse_args(argv)
    out = common.out_dir(args, "online_learning")
    eval_s = args.eval_seconds
    facts = common.device_facts()
    print(f"device {facts['device']}, {args.arms} arms, learn {args.seconds:g} s, evaluate {eval_s:g} s per snapshot")

    arm, models, axes = common.make_arms(args)
    facts["physics"] = arm.impl
    dt = arm.plant.dt
    params = LoopParams(
        safety=SafetyParams(f_thre=args.f_thre, f_fault=max(400.0, 2 * args.f_thre)),
        online=OnlineParams(
            learning_rate=args.learning_rate, c_diff=args.c_diff, n_max=args.n_max, balance=args.balance
        ),
        commands=CommandParams(),
    )
    prior_facts = {}
    if args.fleet_prior:
        # with the tension input, the prior is fitted on the other arms' [l, f] rows too
        tension, wire = args.dan_input in loop.READING_INPUTS, args.dan_input == "length+tension+wire"
        variables, prior_facts = common.fleet_prior(args, arm, params, args.chunk, tension=tension, wire=wire)
        t_pre = prior_facts["prior_wall_s"]
    else:
        variables, t_pre = common.initial_dan(
            arm,
            args.seed,
            args.arms if args.own_dan else None,
            joint=args.dan_input == "joint",
            noise_std=args.pretrain_noise,
            tension=args.dan_input in loop.READING_INPUTS,
            wire=args.dan_input == "length+tension+wire",
        )
    print(f"initial training: {t_pre:.1f} s")
    if not args.own_dan:
        variables = common.broadcast(variables, args.arms)
    cfg = LoopConfig(learn=not args.no_online, dan_input=args.dan_input, wire_reach=args.wire_reach)
    learn_fn = common.learn_rollout(arm, cfg, axes, args)
    eval_fn = loop.batched_rollout(
        arm.plant,
        arm.geometric,
        LoopConfig(learn=False, dan_input=args.dan_input, wire_reach=args.wire_reach),
        model_axes=axes,
    )

    state = common.init_states(arm, variables, models, axes, params, args.seed + 1, args.arms)
    t0 = time.perf_counter()
    snaps = args.snapshots
    state, snapshots, tally, timeline = experiments.learn(
        learn_fn, state, models, params, args.seconds, snaps, dt, args.chunk, progress=not args.no_progress
    )
    t_learn = time.perf_counter() - t0
    steps = args.arms * args.seconds / dt
    print(f"learning: {t_learn:.1f} s wall, {steps / t_learn:,.0f} arm-steps/s (incl. compile)")

    ckpt_dir = out / "dan"
    for t_snap, v in snapshots.items():
        step = int(round(t_snap / dt))
        if step not in checkpoint.steps(ckpt_dir):
            checkpoint.save(ckpt_dir, step, v, {"seconds": t_snap, "arms": args.arms, "seed": args.seed})

    # The learning run's figures are written before the (long) evaluation, so a run cut off by a
    # time limit keeps them (impure: file I/O).
    config = {
        "arms": args.arms,
        "seconds": args.seconds,
        "eval_seconds": eval_s,
        "seed": args.seed,
        "update_slots": common.update_slots(args),
        "online": not args.no_online,
        "dan_input": args.dan_input,
        "own_dan": args.own_dan,
        "learning_rate": args.learning_rate,
        "c_diff": args.c_diff,
        "n_max": args.n_max,
        "f_thre": args.f_thre,
        "balance": args.balance,
        "model": args.model or "built-in",
        "chunk": args.chunk,
        "auto_scale": args.auto_scale,
        "pretrain_noise_mm": args.pretrain_noise,
        "fleet_prior": args.fleet_prior,
        **prior_facts,
    }
    timing = {"pretrain_s": t_pre, "learn_wall_s": t_learn, "arm_steps_per_s": steps / t_learn}
    common.write_json(
        out / "metrics.json",
        {
            **experiments.learning_metrics(tally, args.seconds),
            "complete": False,
            "config": config,
            "timing": timing,
            **facts,
        },
    )

    # Evaluate every snapshot on the same *other* random motions (other command keys).
    eval_state = common.init_states(arm, variables, models, axes, params, args.seed + 2, args.arms)
    t0 = time.perf_counter()
    tallies = experiments.evaluate_snapshots(
        eval_fn,
        eval_state,
        models,
        params,
        snapshots,
        eval_s,
        dt,
        args.chunk,
        model_axes=axes,
        progress=not args.no_progress,
    )
    t_eval = time.perf_counter() - t0
    results = {}
    for t_snap, tly in tallies.items():
        r = results[t_snap] = experiments.summarize(tly, eval_s)
        print(
            f"  after {t_snap:5.0f} s: agreement {r['agreement']['mean']:.3f}  balanced {r['balanced_accuracy']['mean']:.3f}"
            f"  never-danger {r['never_danger']['agreement']['mean']:.3f}  danger {r['danger_fraction']['mean']:.3f}"
        )

    metrics = {
        **experiments.online_learning_metrics(results, tally, args.seconds),
        "complete": True,
        "config": config,
        "timing": {**timing, "eval_wall_s": t_eval},
        **facts,
    }
    common.write_json(out / "metrics.json", metrics)
    figures(out, timeline, results, dt)
    print(f"wrote {out / 'metrics.json'}")


def figures(out, timeline, results, dt):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.arange(timeline.label.shape[1]) * dt
    fig, ax = plt.subplots(3, 1, figsize=(9, 5.5), sharex=True)
    ax[0].fill_between(t, 0, timeline.label[0], step="post", color="tab:red", alpha=0.6, lw=0)
    ax[0].set_ylabel("danger state")
    kept = np.flatnonzero(timeline.added[0])
    ax[1].vlines(t[kept], 0, 1, color="tab:blue", lw=0.8)
    ax[1].set_ylabel("data kept")
    ax[2].plot(t, timeline.p_pred[0], lw=0.6, color="k")
    ax[2].axhline(0.1, ls="--", color="gray", lw=0.8)
    ax[2].set_ylabel("p_pred")
    ax[2].set_xlabel("time [s]")
    fig.suptitle("Online learning, arm 0: danger state, data accumulation and prediction")
    fig.tight_layout()
    fig.savefig(out / "timeline.png", dpi=120)
    plt.close(fig)

    ts = sorted(results)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, color in (("agreement", "tab:blue"), ("balanced_accuracy", "tab:orange")):
        m = [results[x][name]["mean"] for x in ts]
        lo = [results[x][name]["p10"] for x in ts]
        hi = [results[x][name]["p90"] for x in ts]
        ax.plot(ts, m, "o-", color=color, label=name.replace("_", " "))
        ax.fill_between(ts, lo, hi, color=color, alpha=0.2)
    ax.plot(ts, [results[x]["never_danger"]["agreement"]["mean"] for x in ts], "k:", label="never-danger agreement")
    ax.axhline(0.72, color="gray", ls="--", lw=0.8, label="paper, 300 s (72 %)")
    ax.set_xlabel("online learning time [s]")
    ax.set_ylabel("score on other random motions")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=8)
    ax.set_title("Prediction accuracy vs learning time (mean, p10-p90 over arms)")
    fig.tight_layout()
    fig.savefig(out / "accuracy.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
