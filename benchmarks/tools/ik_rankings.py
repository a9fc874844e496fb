"""Replay orders of the IK multistart tries offline, from a candidates file [ours].

``python examples/prioritized_ik.py ... --multistart K [--search-starts K] --save-candidates --out RUN``
writes ``RUN/candidates.npz``: every candidate posture of every pair, the judge's
predicted danger and the label its execution got (reaches the target and executes
safely, with the pair's key, as the ranked tries execute it). This tool runs
``examples/prioritized_ik.py``'s own ``ranked_tries`` on those labels, with an executor
that looks a posture up instead of simulating it. A posture's label does not depend on
when it is tried (each execution starts from rest with the pair's key), so every order
gives the run's result, and a new order costs seconds instead of a run::

    python benchmarks/tools/ik_rankings.py RUN/candidates.npz --avoid 0.1 0.2 0.3 --seeds 5 --out DIR

Reports, per order: the dangerous first solutions made safe within ``--rounds`` tries,
of all of them and of those some reaching posture makes safe (the fixable ones), and
the mean number of tries; beside them the ceiling (any candidate safe). Writes
``DIR/ik_rankings.json`` (impure: file I/O, printing).
"""

from __future__ import annotations

import functools
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from dan_jax import cli, ik
from dan_jax.testing import load_script
from sims import bench
from sims import cli as sims_cli

ROOT = Path(__file__).resolve().parents[2]


@functools.cache
def _script():
    return load_script(ROOT / "examples" / "prioritized_ik.py")


FIELDS = ("thetas", "p_all", "order", "ik_status", "ee_all", "dangerous_first", "candidate_safe")


def load(path) -> dict:
    """The arrays of a candidates file, checked for the shapes ``ranked_tries`` needs."""
    with np.load(path) as z:
        missing = [f for f in FIELDS if f not in z]
        if missing:
            raise ValueError(f"{path}: not a candidates file (missing {missing}); write one with --save-candidates")
        c = {f: z[f] for f in FIELDS}
        searched = z["safe_any"] if "safe_any" in z else None
        if "hold_tension" in z:  # (A, T, K, m) [N]: each candidate's tensions in its execution
            c["hold_tension"] = z["hold_tension"].astype(np.float32)
    A, T, K, _ = c["thetas"].shape
    if c["candidate_safe"].shape != (K, A, T) or c["dangerous_first"].shape != (A, T):
        raise ValueError(f"{path}: candidate_safe must be ({K}, {A}, {T}) and dangerous_first ({A}, {T})")
    # fixable: some reaching posture is safe (the search's too, the goal's own angles included, when it ran)
    c["safe_any"] = c["candidate_safe"][1:].any(0) | (False if searched is None else searched)
    return c


def lookup_executor(cands: dict):
    """An executor for ``ranked_tries``: each posture's label (and ``hold_tension`` [N], where the
    file has it) is the one its candidate row got."""
    thetas, danger = cands["thetas"], ~np.moveaxis(cands["candidate_safe"], 0, -1)  # (A, T, K)
    tension = cands.get("hold_tension")

    def execute(models, variables, theta, keys):
        eq = np.all(thetas == np.asarray(theta)[:, :, None, :], axis=-1)  # (A, T, K)
        row = np.argmax(eq, axis=-1)
        out = {"danger_hold": np.where(eq.any(-1), np.take_along_axis(danger, row[..., None], -1)[..., 0], True)}
        if tension is not None:  # an unknown posture reads as no tension: its label already says dangerous
            t = np.take_along_axis(tension, row[..., None, None], 2)[:, :, 0]
            out["hold_tension"] = np.where(eq.any(-1)[..., None], t, np.nan)
        return out

    return execute


def replay(
    cands: dict,
    rounds: int,
    rule: str = "judge",
    avoid: float | None = None,
    seed: int = 0,
    danger_weight: float = 0.0,
    p: np.ndarray | None = None,
    relearn=None,
    tension: np.ndarray | None = None,
) -> dict:
    """``ranked_tries`` with the candidates' own labels; counts over the dangerous first solutions.

    ``p`` (A, T, K): another judge's predicted danger of the candidates, in place of the
    file's (its order follows, :func:`dan_jax.ik.try_order`). ``relearn`` and ``tension``
    (the first solutions' hold tensions (A, T, m) [N]): ``ranked_tries``' (re-rank before
    every try; :func:`tension_judge` wants ``tension``).
    """
    ranked_tries = _script().ranked_tries
    info = SimpleNamespace(**{f: cands[f] for f in ("thetas", "order", "ik_status", "ee_all", "p_all")})
    if p is not None:
        reached = cands["ik_status"] != ik.Status.LEVEL1_INFEASIBLE
        info.p_all, info.order = p, np.asarray(ik.try_order(p, cands["ee_all"], reached))
    D = cands["dangerous_first"]
    rt = ranked_tries(
        lookup_executor(cands),
        None,
        None,
        info,
        None,
        D,
        rounds,
        avoid=avoid,
        rule=rule,
        seed=seed,
        label=rule,
        danger_weight=danger_weight,
        relearn=relearn,
        tension=tension,
    )
    return summarize(cands, rt["safe"], rt["tries"])  # at most ``rounds`` tries each


def muscle_lengths(geometric, f_target):
    """``jit`` of ``(..., n) theta [rad] -> (..., m)`` the muscle lengths [mm] at target tension ``f_target`` [N]."""
    import jax
    import jax.numpy as jnp

    f_t = jnp.broadcast_to(jnp.asarray(f_target, jnp.float32), (geometric.n_muscles,))
    return jax.jit(jnp.vectorize(lambda th: geometric.muscle_length(th, f_t), signature="(n)->(m)"))


def tension_judge(cands: dict, geometric, f_target, f_thre: float, weight: float = 3.0):
    """``examples/prioritized_ik.py``'s :func:`make_tension_judge` on the file's candidates [ours]:
    the file's ``p`` plus ``weight`` x each candidate's peak hold tension [N] over ``f_thre``,
    predicted from the tensions of the postures tried so far on its arm (the file's
    ``hold_tension``; ``ik_repeat.py --tensions`` writes it for an older file)."""
    if "hold_tension" not in cands:
        raise ValueError("the candidates file has no hold_tension: write it with ik_repeat.py --tensions NEW.npz")
    lengths = muscle_lengths(geometric, f_target)
    return _script().make_tension_judge(cands["p_all"], lengths, cands["thetas"], f_thre, weight=weight)


def offline_judges(cands: dict, geometric, f_target, fit_params=None, key=None, pretrain_params=None) -> dict:
    """Two judges fitted on the file's own labels [ours, offline]: denominators for a learned judge.

    Each candidate is judged at its muscle lengths ``geometric.muscle_length(theta,
    f_target)`` [mm]; a label is 1 when the candidate was dangerous when executed (or did
    not reach). Neither judge ever sees the labels of the pair it ranks:

    - ``"posture prior"``: one DAN (:func:`dan_jax.pretrain.fleet_prior`) fitted on every
      candidate of the *other* half of the arms (two folds): what a prior recorded from
      other arms' executed reaching postures could know;
    - ``"per-arm offline"``: that DAN fitted again, on each arm separately, to every
      candidate of the arm's *other* half of targets (two folds; 8 K labelled postures
      per target, more than a robot trying 3 would have): what a judge that knew the arm
      well could rank.

    ``fit_params`` / ``pretrain_params``: the prior's fit and geometric samples (defaults:
    the fleet prior's). Returns ``{name: p (A, T, K)}``. Impure only in its cost (six fits,
    about a minute on a 2-core CPU for 64 x 64 x 17 candidates).
    """
    import jax
    import jax.numpy as jnp

    from dan_jax.params import FitParams, PretrainParams

    fit_params = FitParams() if fit_params is None else fit_params
    pretrain_params = PretrainParams() if pretrain_params is None else pretrain_params
    key = jax.random.key(0) if key is None else key
    thetas = cands["thetas"]
    A, T, K, n = thetas.shape
    L = np.asarray(muscle_lengths(geometric, f_target)(jnp.asarray(thetas)))  # (A, T, K, m) [mm]
    y = (~np.moveaxis(cands["candidate_safe"], 0, -1)).astype(np.float32)
    reached = cands["ik_status"] != ik.Status.LEVEL1_INFEASIBLE
    prior_fit, fit_arm, predict = _fitters(geometric, fit_params, pretrain_params)
    out = {"posture prior": np.zeros((A, T, K), np.float32), "per-arm offline": np.zeros((A, T, K), np.float32)}
    arm_half = np.arange(A) >= A // 2
    target_half = np.arange(T) >= T // 2
    for a_fold in (False, True):
        test_arms = arm_half == a_fold
        train = (~test_arms)[:, None, None] & reached
        k_prior, k_arm = jax.random.split(jax.random.fold_in(key, int(a_fold)))
        v = prior_fit(k_prior, jnp.asarray(L[train]), jnp.asarray(y[train]))
        vs = jax.tree.map(lambda x: jnp.broadcast_to(x, (A, *x.shape)), v)
        p = np.asarray(predict(vs, jnp.asarray(L.reshape(A, T * K, -1)))).reshape(A, T, K)
        out["posture prior"][test_arms] = p[test_arms]
        for t_fold in (False, True):
            test_t = target_half == t_fold
            # an unreached candidate trains as a copy of its pair's first solution (shapes stay fixed under vmap)
            Lt = np.where(reached[..., None], L, L[:, :, :1])[:, ~test_t].reshape(A, -1, L.shape[-1])
            yt = np.where(reached, y, y[:, :, :1])[:, ~test_t].reshape(A, -1)
            keys = jax.random.split(jax.random.fold_in(k_arm, int(t_fold)), A)
            va = fit_arm(keys, v, jnp.asarray(Lt), jnp.asarray(yt))
            pa = np.asarray(predict(va, jnp.asarray(L.reshape(A, T * K, -1)))).reshape(A, T, K)
            sel = test_arms[:, None] & test_t[None, :]
            out["per-arm offline"][sel] = pa[sel]
    return out


_FITTERS = {}  # compiled once per (geometric, fit_params, pretrain_params): the folds share shapes


def _fitters(geometric, fit_params, pretrain_params):
    """``(prior_fit(key, l, y) -> v, fit_arm(keys, v, l, y) -> per-arm v, predict(vs, l) -> p)``, jitted."""
    import jax

    from dan_jax import network, pretrain
    from dan_jax.params import FitParams

    key = (id(geometric), id(fit_params), id(pretrain_params))
    if key not in _FITTERS:
        prior_fit = jax.jit(lambda k, l, y: pretrain.fleet_prior(k, geometric, l, y, pretrain_params, fit_params)[0])
        arm_params = FitParams(fit_params.learning_rate / 3, 64, 10)  # a few hundred rows per arm
        fit_arm = jax.jit(jax.vmap(lambda k, v, l, y: pretrain.fit(k, v, l, y, arm_params)[0], (0, None, 0, 0)))
        predict = jax.jit(jax.vmap(jax.vmap(network.predict, (None, 0)), (0, 0)))  # per-arm DANs, (A, rows, m)
        _FITTERS[key] = (prior_fit, fit_arm, predict, (geometric, fit_params, pretrain_params))  # ids stay taken
    return _FITTERS[key][:3]


def summarize(cands: dict, safe, tries=None) -> dict:
    D, fixable = cands["dangerous_first"], cands["dangerous_first"] & cands["safe_any"]
    out = {
        "dangerous_first": int(D.sum()),
        "fixable": int(fixable.sum()),
        "made_safe": int((safe & D).sum()),
        "made_safe_of_fixable": int((safe & fixable).sum()),
        "made_safe_of_fixable_fraction": float((safe & fixable).sum() / max(1, fixable.sum())),
    }
    if tries is not None:
        out["tries_mean"] = float(tries[D].mean()) if D.any() else None
    return out


def ceiling(cands: dict) -> dict:
    """Any reaching candidate but row 0 (the first solution) executed safe: the best any order can do."""
    return summarize(cands, cands["candidate_safe"][1:].any(0))  # labels are "reaches and executes safely"


def build_parser() -> cli.ArgumentParser:
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "candidates", type=cli.existing_file(), help="a candidates.npz of examples/prioritized_ik.py --save-candidates"
    )
    p.add_argument("--rounds", type=cli.count(1, 100), default=3, help="tries per pair (the goal: 3)")
    p.add_argument(
        "--avoid", type=cli.nonnegative(10.0), nargs="+", default=[0.2], help="avoidance distances [rad] to replay"
    )
    p.add_argument("--seeds", type=cli.count(0, 1000), default=3, help="random orders to replay (seeds 0..N-1)")
    p.add_argument(
        "--weights",
        type=cli.nonnegative(100.0),
        nargs="+",
        default=[],
        metavar="RAD",
        help="[ours] also farthest-first traded against the judge: distance [rad] minus W times p, for each W",
    )
    p.add_argument(
        "--offline",
        action="store_true",
        help="[ours] also rank with two judges fitted on the file's labels, none on the pair it ranks: a posture "
        "prior from the other half of the arms, and that prior fitted per arm on the arm's other targets",
    )
    p.add_argument(
        "--f-target",
        type=cli.nonnegative(1e5),
        default=20.0,
        help="--offline, --tension-judge: the run's target tension [N]",
    )
    p.add_argument(
        "--model",
        type=sims_cli.model,
        default=None,
        help="--offline, --tension-judge: the run's arm model (MJCF; default: built-in)",
    )
    p.add_argument(
        "--tension-judge",
        type=cli.positive(1e5),
        default=None,
        metavar="F_THRE",
        help="[ours] also rank by the file's p plus the tensions read on the postures tried so far (the run's "
        "safety threshold F_THRE [N]; needs hold_tension in the file), at each --avoid",
    )
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    cands = load(args.candidates)
    rows = {"ceiling (any candidate)": ceiling(cands)}
    rows["judge (multistart_executed)"] = replay(cands, args.rounds)
    for d in args.avoid:
        rows[f"judge, avoid {d:g} rad (multistart_avoiding)"] = replay(cands, args.rounds, avoid=d)
    rows["farthest (multistart_farthest)"] = replay(cands, args.rounds, rule="farthest")
    for w in args.weights:
        rows[f"judge, farthest - {w:g} p"] = replay(cands, args.rounds, rule="farthest", danger_weight=w)
    for s in range(args.seeds):
        rows[f"random, seed {s} (multistart_random)"] = replay(cands, args.rounds, rule="random", seed=s)
    if args.offline:
        from sims import arm as arm_lib

        for name, p in offline_judges(cands, arm_lib.make_arm(args.model).geometric, args.f_target).items():
            rows[f"{name}"] = replay(cands, args.rounds, p=p)
            for d in args.avoid:
                rows[f"{name}, avoid {d:g} rad"] = replay(cands, args.rounds, avoid=d, p=p)
            for w in args.weights:
                rows[f"{name}, farthest - {w:g} p"] = replay(cands, args.rounds, rule="farthest", danger_weight=w, p=p)
    if args.tension_judge is not None:
        from sims import arm as arm_lib

        relearn = tension_judge(cands, arm_lib.make_arm(args.model).geometric, args.f_target, args.tension_judge)
        for d in args.avoid:
            rows[f"tension judge, avoid {d:g} rad (multistart_tension)"] = replay(
                cands, args.rounds, avoid=d, relearn=relearn, tension=cands["hold_tension"][:, :, 0]
            )
    first = next(iter(rows.values()))
    print(
        f"{first['dangerous_first']} dangerous first solutions, {first['fixable']} fixable; within {args.rounds} tries:"
    )
    for name, r in rows.items():
        tries = f"  tries {r['tries_mean']:.2f}" if r.get("tries_mean") is not None else ""
        print(
            f"  {name:52s} {r['made_safe_of_fixable']:4d} of the fixable ({r['made_safe_of_fixable_fraction']:.1%}){tries}"
        )
    if args.out is not None:
        if (Path(args.out) / "ik_rankings.json").exists():
            raise SystemExit(f"{args.out}/ik_rankings.json exists: choose another --out (nothing is overwritten)")
        record = {
            "candidates": str(args.candidates),
            "rounds": args.rounds,
            "offline": {"f_target_N": args.f_target, "model": args.model or "built-in"} if args.offline else None,
            "tension_judge_f_thre_N": args.tension_judge,
            "rows": rows,
        }
        print(f"wrote {bench.write(args.out, 'ik_rankings.json', record)}")


if __name__ == "__main__":
    main()
