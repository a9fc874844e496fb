"""Execute the IK multistart candidates again under new noise draws [ours]: how much of the ceiling is luck.

A candidates file (``examples/prioritized_ik.py --save-candidates``) labels every
candidate posture by one execution, with the pair's noise key. Its ceiling ("some
candidate executed safely") knows that draw of the noise, which no judge can foresee.
This tool rebuilds the run's arms from its metrics JSON, executes every candidate again
with the file's keys (``reproduced``: the labels must agree, up to the device's
numerics) and with ``--draws`` new keys, and reports:

- how often a candidate's label flips between draws;
- the ranked tries of a judge that *knows each candidate's odds* on this arm: the
  share of the new draws in which it executed safely, as its ``p``; evaluated on the
  file's draw, which it never saw (the ceiling of a judge that cannot foresee the noise);
- the file's learned judge (``multistart_avoiding``) on each new draw, of the pairs that
  draw makes fixable (some candidate safe in it): the spread of the figure of record
  across noise draws.

``--tensions NEW.npz`` also writes the candidates file again with ``hold_tension``, what
each muscle's tension sensor read during the hold of the run's own draw, for judges that
learn from the tensions of the postures already tried.

::

    python benchmarks/tools/ik_repeat.py RUN_candidates.npz --draws 4 --out DIR

The run's metrics JSON is ``RUN.json`` beside ``RUN_candidates.npz`` (or ``metrics.json``
beside ``candidates.npz``), or ``--run``. Writes ``DIR/ik_repeat.json`` (impure: builds
arms, runs the simulation, file I/O, printing).
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from dan_jax import cli, ik
from dan_jax.testing import load_script
from sims import bench
from sims.config import IMPLS

ROOT = Path(__file__).resolve().parents[2]
#: new draws' keys: ``fold_in(k_exec, DRAW_SALT + d)``, never one of the run's own
DRAW_SALT = 1000


def _tools():
    return load_script(ROOT / "benchmarks" / "tools" / "ik_rankings.py"), load_script(
        ROOT / "examples" / "prioritized_ik.py"
    )


def run_json(candidates: Path) -> Path:
    """The metrics JSON written beside a candidates file."""
    name = candidates.name
    if name == "candidates.npz":
        return candidates.with_name("metrics.json")
    if name.endswith("_candidates.npz"):
        return candidates.with_name(name[: -len("_candidates.npz")] + ".json")
    raise ValueError(f"{candidates}: name the run's metrics JSON with --run")


def flips(a, b, reached) -> float:
    """Share of the reached candidates whose label differs between draws ``a`` and ``b`` (K, A, T)."""
    r = np.moveaxis(reached, -1, 0)
    return float((a != b)[r].mean()) if r.any() else 0.0


def known_odds(draws) -> np.ndarray:
    """(A, T, K) ``p = 1 - share of the draws (D, K, A, T) in which a candidate executed safely``."""
    return np.moveaxis(1.0 - np.mean(np.asarray(draws, np.float32), axis=0), 0, -1)


def with_labels(cands: dict, safe) -> dict:
    """The candidates with another draw's labels (K, A, T); fixable recomputed from them alone."""
    return {**cands, "candidate_safe": safe, "safe_any": safe[1:].any(0)}


def write_with_tensions(src, dst, tension) -> None:
    """The candidates file ``src`` again at ``dst``, a new file (never overwritten), with
    ``hold_tension`` (A, T, K, m): each candidate's peak tension per muscle during the hold [N]."""
    with np.load(src) as z:
        fields = {f: z[f] for f in z.files if f != "hold_tension"}
    A, T, K, _ = fields["thetas"].shape
    tension = np.asarray(tension)
    if tension.ndim != 4 or tension.shape[:3] != (A, T, K):
        raise ValueError(f"hold_tension must be ({A}, {T}, {K}, m), got {tension.shape}")
    with open(dst, "xb") as f:  # "x": an existing file is an error, not lost
        np.savez_compressed(f, **fields, hold_tension=tension.astype(np.float16))


def build_parser() -> cli.ArgumentParser:
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "candidates",
        type=cli.existing_file(),
        help="a RUN_candidates.npz of examples/prioritized_ik.py --save-candidates",
    )
    p.add_argument("--run", type=cli.existing_file(), default=None, help="the run's metrics JSON (default: beside it)")
    p.add_argument("--draws", type=cli.count(1, 64), default=4, help="new noise draws per candidate")
    p.add_argument("--rounds", type=cli.count(1, 100), default=3, help="tries per pair (the goal: 3)")
    p.add_argument("--avoid", type=cli.nonnegative(10.0), default=0.2, help="the learned judge's avoidance [rad]")
    p.add_argument("--impl", choices=IMPLS, default="auto", help="physics of the re-executions (ArmConfig.impl)")
    p.add_argument("--out", type=cli.out_dir(), default=None)
    p.add_argument(
        "--tensions",
        type=cli.out_file(new=True),
        default=None,
        help="also write the candidates file again to this new .npz with hold_tension (A, T, K, m) [N]: each "
        "muscle's peak during the hold in the run's own draw (for ik_rankings.py --tension-judge)",
    )
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def main(argv=None):
    import jax
    import jax.numpy as jnp

    from dan_jax import SafetyParams, network
    from sims import scripts as common

    args = parse_args(argv)
    rankings, script = _tools()
    cands = rankings.load(args.candidates)
    run = json.loads(Path(args.run or run_json(Path(args.candidates))).read_text())
    cfg = run["config"]
    A, T, K, _ = cands["thetas"].shape
    if (cfg["arms"], cfg["targets"]) != (A, T):
        raise SystemExit(f"{args.candidates} holds {A} x {T} pairs, its run {cfg['arms']} x {cfg['targets']}")
    model = None if cfg.get("model", "built-in") == "built-in" else cfg["model"]
    ns = SimpleNamespace(arms=A, seed=cfg["seed"], model=model, impl=args.impl)
    arm, models, axes = common.make_arms(ns, max_batch=A * T)
    geo, dt = arm.geometric, arm.plant.dt
    sp = SafetyParams(f_thre=cfg["f_thre"], f_fault=max(400.0, 2 * cfg["f_thre"]))  # as the run's
    f_t = jnp.full((geo.n_muscles,), cfg["f_target"], jnp.float32)
    n_ramp = max(1, int(round(cfg["ramp_s"] / dt)))
    executor = script.make_executor(arm, axes, f_t, sp, n_ramp, int(round(cfg["hold_s"] / dt)), n_ramp)
    v = network.init(jax.random.key(0), geo.n_muscles)  # the executor's p_pred only: not used here
    variables = jax.tree.map(lambda x: jnp.broadcast_to(x, (A, *x.shape)), v)
    k_exec = script.run_keys(cfg["seed"])[2]
    own = script.execution_keys(k_exec, A, T)["first"]  # the keys the run executed its candidates with
    reached = cands["ik_status"] != ik.Status.LEVEL1_INFEASIBLE

    def draw(keys):
        usable, danger, tension = script.posture_rows(
            executor, models, variables, cands["thetas"], cands["ik_status"], keys
        )
        return np.moveaxis(usable & ~danger, -1, 0), tension  # (K, A, T), (A, T, K, m) [N]

    again, own_tension = draw(own)
    if args.tensions is not None:  # the file again, with what the tension sensors saw in the run's own draw
        write_with_tensions(args.candidates, args.tensions, own_tension)
        print(f"wrote {args.tensions}")
    new = [
        draw(jax.random.split(jax.random.fold_in(k_exec, DRAW_SALT + d), A * T).reshape(A, T))[0]
        for d in range(args.draws)
    ]
    D = cands["dangerous_first"]
    on_d = np.broadcast_to(D[..., None], reached.shape) & reached
    file_safe = cands["candidate_safe"]
    p_odds = known_odds(new)
    rows = {
        "ceiling (any candidate safe in the file's draw)": rankings.ceiling(cands),
        "known odds (p from the new draws), judge order": rankings.replay(cands, args.rounds, p=p_odds),
        f"known odds, avoid {args.avoid:g} rad": rankings.replay(cands, args.rounds, avoid=args.avoid, p=p_odds),
        f"learned judge, avoid {args.avoid:g} rad (the file's)": rankings.replay(cands, args.rounds, avoid=args.avoid),
    }
    on_new = [rankings.replay(with_labels(cands, s), args.rounds, avoid=args.avoid) for s in new]
    uncertain = (p_odds > 0) & (p_odds < 1)
    report = {
        "candidates": str(args.candidates),
        "draws": args.draws,
        "rounds": args.rounds,
        "reproduced_agreement": 1.0 - flips(again, file_safe, reached),
        "flip_fraction": [flips(s, file_safe, reached) for s in new],
        "flip_fraction_dangerous_first_pairs": [flips(s, file_safe, on_d) for s in new],
        # a candidate of a dangerous first solution safe in some new draws and dangerous in others
        "uncertain_share_dangerous_first_pairs": float(uncertain[on_d].mean()) if on_d.any() else None,
        "rows": rows,
        f"learned_judge_avoid_{args.avoid:g}_on_new_draws": on_new,
        "run": {k: cfg[k] for k in ("arms", "targets", "seed", "f_thre", "f_target", "ramp_s", "hold_s")},
        **common.device_facts(),
        "physics": arm.impl,
    }
    print(
        f"reproduced {report['reproduced_agreement']:.4f}; labels flipped per new draw "
        f"{[round(x, 4) for x in report['flip_fraction']]} (on dangerous first pairs "
        f"{[round(x, 4) for x in report['flip_fraction_dangerous_first_pairs']]})"
    )
    first = rows["ceiling (any candidate safe in the file's draw)"]
    print(f"{first['dangerous_first']} dangerous first, {first['fixable']} fixable; within {args.rounds} tries:")
    for name, r in rows.items():
        print(f"  {name:56s} {r['made_safe_of_fixable']:4d} ({r['made_safe_of_fixable_fraction']:.1%})")
    for i, r in enumerate(on_new):  # fixable there: some candidate safe in that draw (its ceiling)
        print(
            f"  new draw {i}: learned judge {r['made_safe_of_fixable']} of its {r['fixable']} fixable "
            f"({r['made_safe_of_fixable_fraction']:.1%})"
        )
    if args.out is not None:
        if (Path(args.out) / "ik_repeat.json").exists():
            raise SystemExit(f"{args.out}/ik_repeat.json exists: choose another --out (nothing is overwritten)")
        print(f"wrote {bench.write(args.out, 'ik_repeat.json', report)}")


if __name__ == "__main__":
    main()
