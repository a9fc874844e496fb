"""A hyperparameter sweep of online learning compiled into one program.

Every config of a grid over ``c_diff``, ``n_thre``, the online learning rate,
``f_thre`` and the buffer's replacement rule (``--balance``) runs on the same ``--arms`` randomized arms: configs x arms are one
batch of one jitted, vmapped closed loop (params are traced leaves, so no
recompiles). Each config learns for ``--seconds``, then its networks are scored
on other random motions for ``--eval-seconds``.

    python examples/sweep.py --arms 2 --seconds 60
    python examples/sweep.py --arms 16 --seconds 300 --c-diff 5 10 20 40 --lr 0.003 0.01 0.03 0.1   # GPU

Writes ``OUT/sweep.json``, ``OUT/sweep.md`` (table) and ``OUT/heatmap.png``.
"""

from __future__ import annotations

import itertools
import time

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import OnlineParams, SafetyParams, cli, experiments, loop, stack
from dan_jax.loop import LoopConfig, LoopParams
from sims import scripts as common


def build_parser():
    p = common.parser(__doc__.splitlines()[0], arms=2, seconds=60.0)
    p.add_argument(
        "--eval-seconds",
        type=cli.seconds,
        default=None,
        help="evaluation run [s] (default: --seconds / 2, in whole chunks)",
    )
    p.add_argument("--c-diff", type=cli.nonnegative(1e4), nargs="+", default=[10.0, 20.0], help="[mm]")
    p.add_argument("--n-thre", type=cli.nonnegative(1e6), nargs="+", default=[10.0, 30.0])
    p.add_argument("--lr", type=cli.positive(10.0), nargs="+", default=[0.01, 0.03])
    p.add_argument("--f-thre", type=cli.positive(1e5), nargs="+", default=[150.0, 200.0], help="[N]")
    p.add_argument(
        "--balance",
        type=cli.real(0.0, 1.0),
        nargs="+",
        default=[0.0],
        help="buffer replacement: 0 = FIFO (paper), 1 = drop the majority class's oldest row [ours]",
    )
    p.add_argument("--update-every", type=cli.count(1, 10**6), default=1)
    return p


def parse_args(argv=None):
    """Flags checked and durations fitted to whole chunks, before anything is built."""
    p = build_parser()
    args = p.parse_args(argv)
    common.fit_durations(
        p, args, eval_fraction=0.5, snapshot_fractions=(1.0,), multiple_of=("--update-every", args.update_every)
    )
    common.auto_scale(p, args, argv, {"f_thre": "tension", "c_diff": "length"})
    return args


def main(argv=None):
    args = parse_args(argv)
    out = common.out_dir(args, "sweep")
    eval_s = args.eval_seconds
    facts = common.device_facts()

    grid = list(itertools.product(args.c_diff, args.n_thre, args.lr, args.f_thre, args.balance))
    configs = [
        LoopParams(
            safety=SafetyParams(f_thre=f, f_fault=max(400.0, 2 * f)),
            online=OnlineParams(c_diff=c, n_thre=n, learning_rate=lr, balance=b),
        )
        for c, n, lr, f, b in grid
    ]
    C, A = len(configs), args.arms
    print(f"device {facts['device']}: {C} configs x {A} arms = {C * A} closed loops in one program")

    arm, models_a, axes = common.make_arms(args, max_batch=C * A)
    facts["physics"] = arm.impl
    dt = arm.plant.dt
    # configs x arms flattened into one batch axis: config-major.
    tile = lambda x, ax: x if ax is None else jnp.tile(x, (C,) + (1,) * (x.ndim - 1))  # noqa: E731
    models = jax.tree.map(tile, models_a, axes)
    params = jax.tree.map(lambda x: jnp.repeat(x, A, axis=0), stack(configs))
    v0, _ = common.initial_dan(arm, args.seed, noise_std=args.pretrain_noise)
    v0 = common.broadcast(v0, C * A)
    state = common.init_states(arm, v0, models, axes, configs[0], args.seed + 1, C * A, repeat=C)
    # Paired runs: arm j of every config gets the same keys (motions, noise), so configs differ only in params.
    learn_fn = common.learn_rollout(
        arm, LoopConfig(update_every=args.update_every), axes, args, params_axes=0, n_arms=C * A
    )
    eval_fn = loop.batched_rollout(arm.plant, arm.geometric, LoopConfig(learn=False), model_axes=axes, params_axes=0)

    t0 = time.perf_counter()
    state, snaps, tally_learn, _ = experiments.learn(
        learn_fn, state, models, params, args.seconds, [args.seconds], dt, args.chunk, progress=not args.no_progress
    )
    t_learn = time.perf_counter() - t0
    # The learning run's per-config figures are written before the evaluation, so a sweep cut off
    # by a time limit keeps them (impure: file I/O).
    per_config = lambda x: x.reshape(C, A).mean(1)  # noqa: E731  (config-major batch -> mean over arms)
    names = [{"c_diff": c, "n_thre": n, "learning_rate": lr, "f_thre": f, "balance": b} for c, n, lr, f, b in grid]
    kept = per_config(tally_learn.added)
    learned = [
        {**nm, "learn_danger_fraction": float(dg), "data_kept": float(k), "updates": float(u)}
        for nm, dg, k, u in zip(
            names, per_config(tally_learn.danger / tally_learn.steps), kept, per_config(tally_learn.updated)
        )
    ]
    common.write_json(
        out / "sweep.json",
        {
            "complete": False,
            "learned": learned,
            "configs": C,
            "arms_per_config": A,
            "seconds": args.seconds,
            "learn_wall_s": t_learn,
            **facts,
        },
    )
    eval_state = common.init_states(arm, v0, models, axes, configs[0], args.seed + 2, C * A, repeat=C)
    tally, _ = experiments.evaluate(
        eval_fn, eval_state, models, params, snaps[args.seconds], eval_s, dt, args.chunk, progress=not args.no_progress
    )
    s = tally.scores()
    auc, ap = tally.roc_auc(), tally.pr_auc()
    rows = []
    for i, nm in enumerate(names):
        sl = slice(i * A, (i + 1) * A)
        rows.append(
            {
                **nm,
                "agreement": float(np.nanmean(s.agreement[sl])),
                "balanced_accuracy": float(np.nanmean(s.balanced_accuracy[sl])),
                "recall": float(np.nanmean(s.recall[sl])),
                "precision": float(np.nanmean(s.precision[sl])),
                "roc_auc": float(np.nanmean(auc[sl])),
                "pr_auc": float(np.nanmean(ap[sl])),
                "danger_fraction": float(np.mean(tally.danger[sl] / tally.steps[sl])),
                "data_kept": float(kept[i]),
            }
        )
    rows.sort(key=lambda r: -r["balanced_accuracy"])
    result = {
        "complete": True,
        "rows": rows,
        "configs": C,
        "arms_per_config": A,
        "seconds": args.seconds,
        "eval_seconds": eval_s,
        "learn_wall_s": t_learn,
        "arm_steps_per_s": C * A * args.seconds / dt / t_learn,
        **facts,
    }
    common.write_json(out / "sweep.json", result)
    head = (
        "| c_diff [mm] | n_thre | lr | f_thre [N] | balance | agreement | balanced acc. | precision | recall "
        "| ROC-AUC | danger frac. | data kept |"
    )
    lines = [head, "|" + "---|" * 12]
    for r in rows:
        lines.append(
            f"| {r['c_diff']:g} | {r['n_thre']:g} | {r['learning_rate']:g} | {r['f_thre']:g} | {r['balance']:g} "
            f"| {r['agreement']:.3f} | "
            f"{r['balanced_accuracy']:.3f} | {r['precision']:.3f} | {r['recall']:.3f} | {r['roc_auc']:.3f} | {r['danger_fraction']:.3f} | {r['data_kept']:.1f} |"
        )
    (out / "sweep.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines[:12]))
    heatmap(out, rows, args)
    print(f"wrote {out / 'sweep.json'}")


def heatmap(out, rows, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cs, lrs = sorted(set(args.c_diff)), sorted(set(args.lr))
    grid = np.full((len(cs), len(lrs)), np.nan)
    for i, c in enumerate(cs):
        for j, lr in enumerate(lrs):
            vals = [r["balanced_accuracy"] for r in rows if r["c_diff"] == c and r["learning_rate"] == lr]
            grid[i, j] = np.mean(vals)
    fig, ax = plt.subplots(figsize=(5, 4))
    im = ax.imshow(grid, origin="lower", cmap="viridis", vmin=0.5, vmax=1.0)
    ax.set_xticks(range(len(lrs)), [f"{x:g}" for x in lrs])
    ax.set_yticks(range(len(cs)), [f"{x:g}" for x in cs])
    ax.set_xlabel("online learning rate")
    ax.set_ylabel("C_diff [mm]")
    for i in range(len(cs)):
        for j in range(len(lrs)):
            ax.text(j, i, f"{grid[i, j]:.2f}", ha="center", va="center", color="w", fontsize=8)
    fig.colorbar(im, label="balanced accuracy (mean over n_thre, f_thre, arms)")
    fig.tight_layout()
    fig.savefig(out / "heatmap.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
