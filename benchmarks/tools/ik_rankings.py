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

from dan_jax import cli
from dan_jax.testing import load_script
from sims import bench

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
    A, T, K, _ = c["thetas"].shape
    if c["candidate_safe"].shape != (K, A, T) or c["dangerous_first"].shape != (A, T):
        raise ValueError(f"{path}: candidate_safe must be ({K}, {A}, {T}) and dangerous_first ({A}, {T})")
    # fixable: some reaching posture is safe (the search's too, the goal's own angles included, when it ran)
    c["safe_any"] = c["candidate_safe"][1:].any(0) | (False if searched is None else searched)
    return c


def lookup_executor(cands: dict):
    """An executor for ``ranked_tries``: each posture's label is the one its candidate row got."""
    thetas, danger = cands["thetas"], ~np.moveaxis(cands["candidate_safe"], 0, -1)  # (A, T, K)

    def execute(models, variables, theta, keys):
        eq = np.all(thetas == np.asarray(theta)[:, :, None, :], axis=-1)  # (A, T, K)
        row = np.argmax(eq, axis=-1)
        return {"danger_hold": np.where(eq.any(-1), np.take_along_axis(danger, row[..., None], -1)[..., 0], True)}

    return execute


def replay(cands: dict, rounds: int, rule: str = "judge", avoid: float | None = None, seed: int = 0) -> dict:
    """``ranked_tries`` with the candidates' own labels; counts over the dangerous first solutions."""
    ranked_tries = _script().ranked_tries
    info = SimpleNamespace(**{f: cands[f] for f in ("thetas", "order", "ik_status", "ee_all")})
    D = cands["dangerous_first"]
    rt = ranked_tries(
        lookup_executor(cands), None, None, info, None, D, rounds, avoid=avoid, rule=rule, seed=seed, label=rule
    )
    return summarize(cands, rt["safe"], rt["tries"])  # at most ``rounds`` tries each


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
    for s in range(args.seeds):
        rows[f"random, seed {s} (multistart_random)"] = replay(cands, args.rounds, rule="random", seed=s)
    first = next(iter(rows.values()))
    print(
        f"{first['dangerous_first']} dangerous first solutions, {first['fixable']} fixable; within {args.rounds} tries:"
    )
    for name, r in rows.items():
        tries = f"  tries {r['tries_mean']:.2f}" if r.get("tries_mean") is not None else ""
        print(
            f"  {name:48s} {r['made_safe_of_fixable']:4d} of the fixable ({r['made_safe_of_fixable_fraction']:.1%}){tries}"
        )
    if args.out is not None:
        if (Path(args.out) / "ik_rankings.json").exists():
            raise SystemExit(f"{args.out}/ik_rankings.json exists: choose another --out (nothing is overwritten)")
        record = {"candidates": str(args.candidates), "rounds": args.rounds, "rows": rows}
        print(f"wrote {bench.write(args.out, 'ik_rankings.json', record)}")


if __name__ == "__main__":
    main()
