"""The paper's muscle-length modification experiment (Sec. IV-C) on randomized arms.

Each arm's DAN after online learning (loaded from ``--dan`` — the ``dan/`` folder
that ``online_learning.py`` writes — or learned here first for ``--seconds``) runs
the *same* random motion twice, without and with modification, networks frozen.
Reports how often the arm is in danger in each case (the paper: 15 % -> 3 %) and
what modification costs: ``|l_safe - l_ref|`` on steps that were safe anyway, and
on the steps it changed.

    python examples/muscle_modification.py --dan out/online_learning/dan
    python examples/muscle_modification.py --judge lookahead --method approach   # [ours] the ceiling
    python examples/muscle_modification.py --fleet-prior --dan-input length+tension --no-online \
        --method approach --slew 2 --n-relax 4       # [ours] the frozen l + tension fleet prior judges
    python examples/muscle_modification.py --fleet-prior --prior-label lookahead --dan-input length+tension \
        --no-online --method approach --slew 2 --n-relax 4   # [ours] the look-ahead distilled into that prior
    python examples/muscle_modification.py --fleet-prior --dan-input length+tension+wire --no-online \
        --method approach --slew 2 --n-relax 4 --threshold tuned --tune-grid 0.02 0.05 0.1 \
        --tune-leash 10 20 40                                # [ours] the best: the wire prior, leashed

``--n-relax K --relax MM`` [ours] (``ModifyParams.n_relax``, ``relax``): when the command
already sent is itself flagged, the approach also tries it with every muscle lengthened
by up to ``MM`` mm in ``K`` steps, and sends the least-lengthened one judged safe.

``--judge lookahead`` [ours, simulation only] replaces the DAN as modification's judge
by :func:`dan_jax.judge.lookahead`: each candidate command is held for ``--horizon``
steps on a copy of the arm, and is dangerous if a tension would pass ``f_thre``. It is a
0/1 judge without gradient, so it needs ``--method approach`` or ``hold``.

``--prior-label lookahead`` [ours, simulation only] fits the fleet prior to the look-ahead's
answers instead: on the prior's other arms, every 50th step's candidates of the approach
(``l_ref``, the command sent, two points of the walk, the lengthened copies) are each
held for ``--horizon`` steps on a copy of the arm (:func:`dan_jax.judge.lookahead_rows`),
and the DAN learns which ones passed ``f_thre``: the ceiling's judge, distilled.

``--threshold validation`` [ours] sets each arm's ``p_threshold`` to the threshold of the
grid at which its DAN's balanced accuracy is best on a third motion run without
modification (another seed: never the compared motion), and runs the paper's 0.1 on the
same arms and motion too (``paper_threshold`` in the metrics). ``--threshold tuned`` [ours] runs
modification on that third motion once per ``--tune-grid`` value and keeps the one that
leaves the least danger while moving the commands that were safe anyway by at most
``--lag-budget`` mm on average (5 mm by default, the goal in docs/experiments/modification.md); the compared
motion then runs with it and with the paper's 0.1. ``--tune-leash L ...`` [ours] tries every
``(p_threshold, leash)`` pair instead (``ModifyParams.leash``: the command stays within ``L`` mm
of ``l_ref``), and both compared runs keep the chosen leash. The grid's ``G`` values (pairs)
run on the validation motion as ``G x --arms`` arms of one compiled program. ``--p-threshold X`` sets one
threshold for every arm instead of the paper's 0.1 (e.g. one chosen on another motion with
``benchmarks/modification_study.py``).

Writes ``OUT/metrics.json`` and ``OUT/modification.png``.
"""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import ModifyParams, SafetyParams, cli, experiments, judge, loop, metrics, runner
from dan_jax.loop import LoopConfig, LoopParams
from sims import scripts as common

TUNE_GRID = (0.01, 0.02, 0.05, 0.1, 0.2)  # --threshold tuned's default p_threshold grid
LAG_BUDGET = 5.0  # [mm] its default lag budget: the goal in docs/experiments/modification.md


def build_parser():
    p = common.parser(__doc__.splitlines()[0], arms=8, seconds=120.0)
    common.add_dan_args(p)
    p.add_argument(
        "--eval-seconds",
        type=cli.seconds,
        default=None,
        help="length of the compared motion [s] (default: --seconds / 2, in whole chunks)",
    )
    p.add_argument("--c-loss", type=cli.positive(1e6), default=None, help="override ModifyParams.c_loss")
    p.add_argument("--f-thre", type=cli.positive(1e5), default=SafetyParams().f_thre, help="[N]")
    p.add_argument(
        "--method",
        choices=["gradient", "approach", "hold"],
        default="gradient",
        help="ModifyParams.method: the paper's line search, or [ours] approach / hold",
    )
    p.add_argument(
        "--slew",
        type=cli.positive(inf=True),
        default=float("inf"),
        help="ModifyParams.slew [mm per step]: bound on the sent command's move (inf: the paper)",
    )
    p.add_argument(
        "--leash",
        type=cli.positive(inf=True),
        default=None,
        help="ModifyParams.leash [mm]: bound on the sent command's distance from l_ref (default inf: the paper)",
    )
    p.add_argument(
        "--n-relax",
        type=cli.count(0, 1000),
        default=0,
        help="ModifyParams.n_relax [ours]: with --method approach, lengthened copies of a flagged current command "
        "among the candidates (0: the walk toward l_ref only)",
    )
    p.add_argument(
        "--relax",
        type=cli.positive(),
        default=ModifyParams().relax,
        help="ModifyParams.relax [mm]: the longest of those copies, added to every muscle",
    )
    p.add_argument(
        "--modify-space",
        choices=["length", "joint"],
        default="length",
        help="search muscle lengths (the paper) or the posture behind l_ref [ours]",
    )
    p.add_argument(
        "--judge",
        choices=["dan", "lookahead"],
        default="dan",
        help="who judges modification's candidates: the DAN (the paper) or the simulation-only look-ahead [ours]",
    )
    p.add_argument(
        "--horizon",
        type=cli.count(1, 1000),
        default=10,
        help="--judge lookahead / --prior-label lookahead: control steps each candidate is held",
    )
    p.add_argument(
        "--lookahead-noise",
        choices=["replay", "fresh"],
        default="replay",
        help="--judge lookahead: replay the plant noise the arm will see (clairvoyant, the ceiling) or [ours] draw "
        "fresh noise (a judge that knows the arm but not its future noise)",
    )
    p.add_argument(
        "--modify-slots",
        type=cli.count(0),
        default=0,
        help="[ours] run the modification search for at most this many flagged arms per step "
        "(LoopConfig.modify_slots; 0: every arm, the plain vmap); the look-ahead judge's cost is in the search",
    )
    p.add_argument(
        "--threshold",
        choices=["paper", "validation", "tuned"],
        default="paper",
        help="modification's p_threshold: the paper's 0.1; [ours] validation: per arm the threshold of best balanced "
        "accuracy of its DAN on another motion run without modification; [ours] tuned: the one value of --tune-grid "
        "whose modification leaves the least danger on another motion within --lag-budget (never the compared "
        "motion, either way); the run then also reports the paper's threshold on the same arms",
    )
    p.add_argument(
        "--tune-grid",
        type=cli.real(0.0, 1.0, lo_open=True),
        nargs="+",
        default=None,
        help="--threshold tuned: the p_threshold values tried on the validation motion (default: "
        + " ".join(f"{t:g}" for t in TUNE_GRID)
        + ")",
    )
    p.add_argument(
        "--tune-leash",
        type=cli.positive(inf=True),
        nargs="+",
        default=None,
        help="[ours] --threshold tuned: also try each of these --leash values [mm] on the validation motion, with "
        "every --tune-grid threshold, and keep the pair of least danger within --lag-budget (default: --leash only)",
    )
    p.add_argument(
        "--lag-budget",
        type=cli.real(0.0, float("inf")),
        default=None,
        help="--threshold tuned: the most mean |l_safe - l_ref| [mm] allowed on the validation motion's safe steps "
        f"(default {LAG_BUDGET:g})",
    )
    p.add_argument(
        "--p-threshold",
        type=cli.real(0.0, 1.0, lo_open=True),
        default=None,
        help="modification's p_threshold for every arm (default: the paper's 0.1); not with --threshold validation",
    )
    p.add_argument(
        "--dan-input",
        choices=["length", "length+tension", "length+tension+wire"],
        default="length",
        help="what the DAN sees: the command (paper) or [ours] the command and the tension measured before it, "
        "and also the wire travel the command asks for from the measured wire length",
    )
    common.add_wire_args(p)
    common.add_prior_args(p)
    p.add_argument(
        "--prior-label",
        choices=["safety", "lookahead"],
        default="safety",
        help="with --fleet-prior: the prior's rows are the commands sent labelled by the safety mechanism (the "
        "paper's label), or [ours, simulation only] lookahead: modification's candidates on the other arms' motion "
        "labelled by the --horizon-step look-ahead judge (the ceiling's answers distilled into the DAN)",
    )
    p.add_argument(
        "--no-online",
        action="store_true",
        help="no learning run: modify with the initial DAN as it is (with --fleet-prior: the frozen prior, "
        "the best DAN at 300 s in benchmarks/learnability.py)",
    )
    return p


def parse_args(argv=None):
    """Flags checked, the --dan population adopted and durations fitted, before anything is built."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.judge == "lookahead" and (args.method == "gradient" or args.modify_space != "length"):
        p.error(
            "--judge lookahead is a 0/1 judge of muscle lengths: use it with --method approach or hold "
            "and --modify-space length"
        )
    if args.n_relax and args.method != "approach":
        p.error("--n-relax adds candidates to --method approach")
    if args.p_threshold is not None and (args.threshold != "paper" or args.judge == "lookahead"):
        p.error(
            "--p-threshold sets the DAN's one threshold: not with --threshold validation/tuned or --judge lookahead"
        )
    if args.judge == "lookahead" and args.threshold != "paper":
        p.error(
            f"--threshold {args.threshold} chooses the DAN's threshold; the look-ahead judge has none (--judge dan)"
        )
    if args.lookahead_noise != "replay" and args.judge != "lookahead":
        p.error("--lookahead-noise sets the look-ahead judge's noise: use it with --judge lookahead")
    if args.prior_label == "lookahead" and (
        not args.fleet_prior or args.method != "approach" or args.prior_horizon > 1
    ):
        p.error(
            "--prior-label lookahead labels the candidates of --method approach for a --fleet-prior "
            "(and is its own look-ahead: not with --prior-horizon)"
        )
    if args.dan is not None and (args.fleet_prior or args.no_online):
        p.error("--dan brings learned DANs: not with --fleet-prior or --no-online")
    if args.threshold != "tuned" and (
        args.tune_grid is not None or args.tune_leash is not None or args.lag_budget is not None
    ):
        p.error(
            "--tune-grid, --tune-leash and --lag-budget set --threshold tuned's search: not with --threshold "
            + args.threshold
        )
    if args.tune_leash is not None and args.leash is not None:
        p.error("--tune-leash chooses the leash on the validation motion: not with --leash")
    args.leash = float("inf") if args.leash is None else args.leash
    args.tune_grid = list(TUNE_GRID) if args.tune_grid is None else args.tune_grid
    args.tune_leash = [args.leash] if args.tune_leash is None else args.tune_leash
    args.lag_budget = LAG_BUDGET if args.lag_budget is None else args.lag_budget
    args.saved = common.adopt(p, args)
    # with --dan nothing is learned here: --seconds only sets the default --eval-seconds
    common.fit_durations(p, args, eval_fraction=0.5, snapshot_fractions=(1.0,), learn=args.saved is None)
    common.auto_scale(p, args, argv, {"f_thre": "tension"})
    return args


def main(argv=None):
    args = parse_args(argv)
    saved = args.saved
    out = common.out_dir(args, "muscle_modification")
    eval_s = args.eval_seconds
    facts = common.device_facts()
    arm, models, axes = common.make_arms(args)
    facts["physics"] = arm.impl
    dt = arm.plant.dt
    params = LoopParams(safety=SafetyParams(f_thre=args.f_thre, f_fault=max(400.0, 2 * args.f_thre)))
    c_loss = ModifyParams().c_loss if args.c_loss is None else args.c_loss
    p_thr = ModifyParams().p_threshold if args.p_threshold is None else args.p_threshold
    params = params.replace(
        modify=ModifyParams(
            c_loss=c_loss,
            p_threshold=p_thr,
            slew=args.slew,
            leash=args.leash,
            method=args.method,
            relax=args.relax,
            n_relax=args.n_relax,
        )
    )

    tension, wire = args.dan_input in loop.READING_INPUTS, args.dan_input == "length+tension+wire"
    prior_facts = {}
    if args.fleet_prior:  # [ours] the initial DAN from another population's streams (sims.scripts.fleet_prior)
        v_one, prior_facts = common.fleet_prior(args, arm, params, args.chunk, tension=tension, wire=wire)
    else:
        v_one, _ = common.initial_dan(arm, args.seed, noise_std=args.pretrain_noise, tension=tension, wire=wire)
    v0 = common.broadcast(v_one, args.arms)
    if saved is not None:
        step, variables = common.restore_dans(args, v_one, saved)
        source = f"{args.dan} step {step}" + (f", first {args.arms} of {saved} arms" if args.arms < saved else "")
    elif args.no_online:
        variables = v0
        source = "the fleet prior, frozen" if args.fleet_prior else "the initial DAN, no learning"
    else:
        learn_fn = common.learn_rollout(
            arm, LoopConfig(dan_input=args.dan_input, wire_reach=args.wire_reach), axes, args
        )
        state = common.init_states(arm, v0, models, axes, params, args.seed + 1, args.arms)
        state, snaps, _, _ = experiments.learn(
            learn_fn, state, models, params, args.seconds, [args.seconds], dt, args.chunk, progress=not args.no_progress
        )
        variables = snaps[args.seconds]
        source = f"learned here for {args.seconds:g} s"
    print(f"device {facts['device']}; DAN: {source}")

    state0 = common.init_states(arm, v0, models, axes, params, args.seed + 3, args.arms)
    params_with, params_axes, chosen = params, None, None
    if args.threshold == "validation":
        chosen, val_scores = validation_thresholds(args, arm, models, axes, params, v0, variables, eval_s)
        params_with = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (args.arms,) + np.shape(x)), params)
        params_with = params_with.replace(modify=params_with.modify.replace(p_threshold=chosen.astype(np.float32)))
        params_axes = 0
        print(f"p_threshold per arm (validation motion): {np.round(chosen, 3).tolist()}")
    elif args.threshold == "tuned":
        (thr, leash), val_scores = tuned_threshold(args, arm, models, axes, params, v0, variables, eval_s)
        params = params.replace(modify=params.modify.replace(leash=leash))  # the paper's-threshold row keeps it
        params_with = params.replace(modify=params.modify.replace(p_threshold=thr))
        print(
            f"p_threshold, leash (tuned on the validation motion, lag budget {args.lag_budget:g} mm): "
            f"{thr:g}, {leash:g} mm"
        )
    runs = {}
    plan = [("without", False, params, None), ("with", True, params_with, params_axes)]
    if args.threshold != "paper":
        plan.append(("with_paper_threshold", True, params, None))
    for name, modify, run_params, run_axes in plan:
        runs[name] = run_motion(
            args,
            arm,
            motion_config(args, arm, modify),
            axes,
            state0,
            models,
            run_params,
            variables,
            eval_s,
            f"{name} modification",
            run_axes,
        )

    rec_wo, rec_w = runs["without"][1], runs["with"][1]
    mod = np.asarray(rec_w.modified)
    report = {
        **compared(runs["without"], runs["with"], eval_s),
        # with --modify-slots, flagged arms beyond the slots on a step held their command instead of searching
        "flagged_arms_per_step_max": int(mod.sum(0).max()),
        "steps_with_more_flagged_than_slots": (
            float((mod.sum(0) > args.modify_slots).mean()) if 0 < args.modify_slots < args.arms else 0.0
        ),
        "config": {
            "arms": args.arms,
            "seconds": args.seconds,
            "eval_seconds": eval_s,
            "seed": args.seed,
            "update_slots": common.update_slots(args),
            "dan": source,
            "c_loss": float(params.modify.c_loss),
            "f_thre": args.f_thre,
            "modify_space": args.modify_space,
            "method": args.method,
            "judge": args.judge,
            "dan_input": args.dan_input,
            "fleet_prior": args.fleet_prior,
            "online": not args.no_online and saved is None,
            **prior_facts,
            "horizon": args.horizon if args.judge == "lookahead" else None,
            "lookahead_noise": args.lookahead_noise if args.judge == "lookahead" else None,
            "modify_slots": min(args.modify_slots, args.arms),
            "slew_mm_per_step": args.slew if np.isfinite(args.slew) else None,
            "leash_mm": float(params_with.modify.leash) if np.isfinite(params_with.modify.leash) else None,
            "n_relax": args.n_relax,
            "relax_mm": args.relax if args.n_relax else None,
            "model": args.model or "built-in",
            "chunk": args.chunk,
            "auto_scale": args.auto_scale,
            "threshold": args.threshold,
            # the DAN's one threshold (per arm: p_threshold_per_arm; the look-ahead judge has none)
            "p_threshold": (
                None
                if args.threshold == "validation" or args.judge == "lookahead"
                else float(params_with.modify.p_threshold)
            ),
        },
        **facts,
    }
    if args.threshold != "paper":
        if chosen is not None:
            report["p_threshold_per_arm"] = [float(x) for x in chosen]
        report["validation"] = val_scores
        report["paper_threshold"] = compared(runs["without"], runs["with_paper_threshold"], eval_s)
    common.write_json(out / "metrics.json", report)
    print(
        f"danger fraction without {report['danger_fraction_pooled']['without']:.3f} -> with "
        f"{report['danger_fraction_pooled']['with']:.3f}; mean |l_safe - l_ref| on safe steps "
        f"{report['mod_dist_safe_steps_mean']['mean']}"
    )
    figure(out, rec_wo, rec_w, dt, arm.muscle_names)
    print(f"wrote {out / 'metrics.json'}")


def motion_config(args, arm, modify: bool) -> LoopConfig:
    """The compared motion's loop, with or without modification (judged by ``--judge``)."""
    return LoopConfig(
        learn=False,
        modify=modify,
        record_vectors=True,
        modify_space=args.modify_space,
        judge=judge.lookahead(arm.plant, args.horizon, args.lookahead_noise)
        if modify and args.judge == "lookahead"
        else None,
        dan_input=args.dan_input,
        wire_reach=args.wire_reach,
        modify_slots=min(args.modify_slots, args.arms) if modify else 0,
    )


def run_motion(args, arm, cfg, axes, state, models, params, variables, seconds, desc, params_axes=None):
    """One motion of every arm with fixed DANs: ``(tally, timeline)`` (impure: progress bar)."""
    fn = loop.batched_rollout(arm.plant, arm.geometric, cfg, model_axes=axes, params_axes=params_axes)
    n_arms = int(state.t.shape[0])
    tallier = experiments.Tallier(n_arms, keep_arms=n_arms)
    s = loop.set_variables(state, jax.tree.map(jax.numpy.asarray, variables))
    n = int(round(seconds / arm.plant.dt))
    runner.run(fn, s, models, params, n, chunk=args.chunk, reduce=tallier, progress=not args.no_progress, desc=desc)
    return tallier.tally, tallier.timeline()


THRESHOLD_GRID = np.concatenate([[0.005, 0.01, 0.02, 0.03], np.arange(0.05, 0.96, 0.05), [0.97, 0.98, 0.99, 0.995]])


def validation_thresholds(args, arm, models, axes, params, v0, variables, seconds):
    """Per arm, the grid threshold of best balanced accuracy of its DAN (p_pred vs label) on a
    motion of its own run without modification (seed + 5: not the compared motion's)."""
    cfg = LoopConfig(learn=False, modify=False, dan_input=args.dan_input, wire_reach=args.wire_reach)
    s = common.init_states(arm, v0, models, axes, params, args.seed + 5, args.arms)
    _, rec = run_motion(args, arm, cfg, axes, s, models, params, variables, seconds, "validation motion")
    ok = (np.asarray(rec.fault) == 0) & np.asarray(rec.finite)
    p, y = np.asarray(rec.p_pred), np.asarray(rec.label)
    chosen = np.asarray(metrics.best_threshold(p, y, THRESHOLD_GRID, mask=ok), np.float64)
    ba = lambda thr: np.asarray(metrics.scores(p, y, ok, thr).balanced_accuracy)  # noqa: E731 (per arm)
    return chosen, {
        "seconds": seconds,
        "danger_fraction": float(np.sum(y[ok] > 0.5) / max(ok.sum(), 1)),
        "balanced_accuracy_at_paper_threshold": experiments.spread(ba(params.modify.p_threshold)),
        "balanced_accuracy_at_chosen": experiments.spread(ba(chosen[:, None])),  # each arm at its own
    }


def tuned_threshold(args, arm, models, axes, params, v0, variables, seconds):
    """The ``(p_threshold, leash)`` of ``--tune-grid`` x ``--tune-leash`` whose modification
    leaves the least pooled danger on a motion of its own (seed + 5: not the compared
    motion's), among those that move the steps safe without modification by at most
    ``--lag-budget`` mm on average (``mod_dist_safe_steps_mean``, mean over arms); the
    smallest lag if none fits. Returns ``((threshold, leash), scores)``.

    The grid runs as one program: its ``G`` pairs x ``A`` arms are ``G * A`` arms of one
    batched rollout (:func:`grid_batch`), arm ``i`` of every pair with arm ``i``'s model,
    network, motion and noise."""
    s = common.init_states(arm, v0, models, axes, params, args.seed + 5, args.arms)
    without = run_motion(
        args, arm, motion_config(args, arm, False), axes, s, models, params, variables, seconds, "validation, off"
    )
    pairs = list(itertools.product(args.tune_leash, args.tune_grid))
    g = len(pairs)
    cfg = dataclasses.replace(
        motion_config(args, arm, True),
        record_vectors=False,  # the grid's figures need the labels and moves only
        modify_slots=min(args.modify_slots * g, args.arms * g),  # each pair keeps its slots
    )
    s_g, models_g, params_g, variables_g = grid_batch(pairs, s, models, axes, params, variables)
    with_g = run_motion(args, arm, cfg, axes, s_g, models_g, params_g, variables_g, seconds, "validation grid", 0)
    rows = []
    for (leash, thr), with_ in zip(pairs, grid_split(with_g, g)):
        c = compared(without, with_, seconds)
        rows.append(
            {
                "p_threshold": float(thr),
                "leash_mm": float(leash) if np.isfinite(leash) else None,
                "danger_fraction_pooled": c["danger_fraction_pooled"],
                "danger_fraction_pooled_after_start": c["danger_fraction_pooled_after_start"],
                "mod_dist_safe_steps_mean": c["mod_dist_safe_steps_mean"]["mean"],
                "modified_fraction": c["modified_fraction"]["mean"],
            }
        )
    return choose_tuned(rows, args.lag_budget), {"seconds": seconds, "lag_budget_mm": args.lag_budget, "grid": rows}


def grid_batch(pairs, states, models, axes, params: LoopParams, variables):
    """``A`` arms' states, models and networks repeated for each ``(leash, p_threshold)`` of
    ``pairs``, pair-major (arm ``i`` of pair ``j`` is batch element ``j * A + i``), with one
    :class:`LoopParams` per batch element (``params_axes=0``)."""
    g, a = len(pairs), int(states.t.shape[0])
    tile = lambda x: jnp.tile(x, (g,) + (1,) * (jnp.ndim(x) - 1))  # noqa: E731
    if axes is None or isinstance(axes, int):  # one in_axes for every field
        axes = jax.tree.map(lambda _: axes, models)
    models_g = jax.tree.map(lambda x, ax: x if ax is None else tile(x), models, axes)
    per_arm = jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (g * a,) + np.shape(x)), params)
    per_arm = per_arm.replace(
        modify=per_arm.modify.replace(
            p_threshold=np.repeat(np.float32([t for _, t in pairs]), a),
            leash=np.repeat(np.float32([lsh for lsh, _ in pairs]), a),
        )
    )
    return jax.tree.map(tile, states), models_g, per_arm, jax.tree.map(tile, variables)


def grid_split(run, g: int) -> list:
    """A grid run's ``(tally, timeline)`` as ``g`` runs of its ``A`` arms each (pair-major)."""
    tally, rec = run
    a = tally.steps.shape[0] // g
    part = lambda tree, j: jax.tree.map(lambda x: x[j * a : (j + 1) * a], tree)  # noqa: E731
    return [(part(tally, j), part(rec, j)) for j in range(g)]


def choose_tuned(rows: list[dict], lag_budget: float) -> tuple[float, float]:
    """The ``(p_threshold, leash)`` of least pooled danger among ``rows`` whose lag on safe
    steps is within ``lag_budget`` [mm] (a tie goes to the higher threshold, then the
    shorter leash: fewer false alarms, less drift); the row of least lag if none is.
    A row without ``leash_mm`` (or ``None``) is unleashed (inf)."""
    leash = lambda r: np.inf if r.get("leash_mm") is None else r["leash_mm"]  # noqa: E731
    fits = [r for r in rows if r["mod_dist_safe_steps_mean"] <= lag_budget]
    if not fits:
        best = min(rows, key=lambda r: r["mod_dist_safe_steps_mean"])
    else:
        best = min(fits, key=lambda r: (r["danger_fraction_pooled"]["with"], -r["p_threshold"], leash(r)))
    return best["p_threshold"], float(leash(best))


def compared(without, with_, eval_s) -> dict:
    """Danger and cost of one modification run against the run without, on the same motion."""
    (t_wo, rec_wo), (t_w, rec_w) = without, with_
    safe_steps = np.asarray(rec_wo.label) < 0.5  # steps that were safe without modification
    dist = np.asarray(rec_w.mod_dist)
    mod = np.asarray(rec_w.modified)
    return {
        "danger_fraction_without": experiments.spread(t_wo.danger / t_wo.steps),
        "danger_fraction_with": experiments.spread(t_w.danger / t_w.steps),
        "danger_fraction_pooled": {
            "without": float(t_wo.danger.sum() / t_wo.steps.sum()),
            "with": float(t_w.danger.sum() / t_w.steps.sum()),
        },
        "reduction_pooled": float(t_wo.danger.sum() / max(t_w.danger.sum(), 1.0)),
        # per arm too: a pooled gain can hide arms that modification makes worse
        "danger_fraction_per_arm": {
            "without": [float(x) for x in t_wo.danger / t_wo.steps],
            "with": [float(x) for x in t_w.danger / t_w.steps],
        },
        "arms_worse": int(np.sum(t_w.danger / t_w.steps > t_wo.danger / t_wo.steps)),
        **after_start(rec_wo, rec_w, eval_s),
        "episodes_per_300s_without": experiments.spread(t_wo.episodes * 300 / eval_s),
        "episodes_per_300s_with": experiments.spread(t_w.episodes * 300 / eval_s),
        "modified_fraction": experiments.spread(t_w.modified / t_w.steps),
        "mod_dist_safe_steps_mean": experiments.spread(experiments.masked_mean(dist, safe_steps)),
        "mod_dist_safe_steps_max": float(dist[safe_steps].max()) if safe_steps.any() else None,
        "mod_dist_modified_steps_mean": experiments.spread(experiments.masked_mean(dist, mod)),
        "mod_dist_modified_steps_max": float(dist[mod].max()) if mod.any() else None,
        "peak_tension_without": experiments.spread(t_wo.peak_tension),
        "peak_tension_with": experiments.spread(t_w.peak_tension),
    }


#: [s] Every arm starts the compared motion from rest and passes f_thre within its first steps
#: (about 0.2 s in danger), with modification or without: the figures are also given after it.
START_S = 1.0


def after_start(rec_wo, rec_w, eval_s) -> dict:
    """Pooled danger with and without modification on the steps after the first ``START_S``."""
    y_wo, y_w = (np.asarray(r.label) > 0.5 for r in (rec_wo, rec_w))
    k = min(int(round(START_S * y_wo.shape[1] / eval_s)), y_wo.shape[1] - 1)
    wo, w = float(y_wo[:, k:].mean()), float(y_w[:, k:].mean())
    return {
        "start_s": START_S,
        "danger_fraction_pooled_after_start": {"without": wo, "with": w},
        "reduction_pooled_after_start": wo / w if w > 0 else None,
        "arms_in_danger_at_start": int(y_wo[:, :k].any(axis=1).sum()),
    }


def figure(out: Path, rec_wo, rec_w, dt, names):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arm_i = int(np.argmax(np.asarray(rec_wo.label).mean(1)))  # the arm with most danger
    t = np.arange(rec_w.label.shape[1]) * dt
    l_ref = rec_w.vectors["l_ref"][arm_i]
    l_safe = rec_w.vectors["l_target"][arm_i]
    k = int(np.argmax(np.abs(l_safe - l_ref).max(0)))  # the muscle modification moved most
    fig, ax = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    ax[0].plot(t, l_ref[:, k], lw=0.8, label="l_ref")
    ax[0].plot(t, l_safe[:, k], lw=0.8, label="l_safe (sent)")
    ax[0].set_ylabel(f"{names[k]} [mm]")
    ax[0].legend(fontsize=8)
    ax[1].fill_between(t, 0, rec_wo.label[arm_i], step="post", color="tab:red", alpha=0.5, lw=0, label="without")
    ax[1].fill_between(t, 0, -rec_w.label[arm_i], step="post", color="tab:green", alpha=0.5, lw=0, label="with")
    ax[1].set_yticks([-1, 0, 1], ["danger (with)", "", "danger (without)"])
    ax[1].set_xlabel("time [s]")
    ax[1].legend(fontsize=8)
    fig.suptitle(f"Muscle-length modification, arm {arm_i}")
    fig.tight_layout()
    fig.savefig(out / "modification.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
