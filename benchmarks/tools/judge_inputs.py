"""Which DAN input tells modification's candidates apart [ours]: fleet priors scored on the look-ahead's answers.

Modification asks its judge, at one state of the arm, which of a few candidate commands
is safe: ``l_ref``, the command already sent, points of the walk between them, and the
lengthened copies (``ModifyParams.n_relax``). A DAN that detects danger well on the
recorded motion may still rank those candidates at random: they share the state's
reading, and differ by a few millimetres of length.

This tool fits the fleet priors of ``examples/muscle_modification.py --fleet-prior``
(``sims.scripts.fleet_prior``, the same recording and fit) on one population of arms,
for each DAN input (``[l, f]``, ``[l, f, travel]`` with the travel from the measured wire
length, :func:`dan_jax.network.wire_travel`) and label (the safety mechanism's on
the commands sent, or the look-ahead's on modification's candidates,
``--prior-label lookahead``), and scores them on *another* population's candidates,
labelled by the look-ahead judge (:func:`dan_jax.judge.lookahead_rows`, 10 steps, every
``--stride``-th step after the first second):

- ``roc_auc``: over all candidates of all steps;
- on the *hard* steps, where ``l_ref`` is dangerous and some candidate is safe (those
  where modification can help): ``within_step_auc``, the share of (dangerous, safe)
  candidate pairs of one step that the DAN orders right, and ``argmin_safe``, the share
  of hard steps whose candidate of least predicted danger is safe;
- ``l_ref_recall``: the share of dangerous ``l_ref`` flagged at ``p_threshold`` 0.1 and 0.01.

::

    python benchmarks/tools/judge_inputs.py --arms 512 --seconds 20 --out DIR

Writes ``DIR/judge_inputs.json`` (impure: builds arms, runs the simulation, fits, file
I/O, printing).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dan_jax import cli
from sims.config import IMPLS

#: (DAN input, prior label) pairs scored, in table order
CASES = (
    ("length+tension", "safety"),
    ("length+tension+wire", "safety"),
    ("length+tension", "lookahead"),
    ("length+tension+wire", "lookahead"),
)
#: the candidates' population is this seed offset from --seed (the priors' is sims.scripts.PRIOR_SEED_OFFSET)
TEST_SEED_OFFSET = 3


def build_parser() -> cli.ArgumentParser:
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arms", type=cli.count(2, 65536), default=512, help="arms of each population")
    p.add_argument("--seconds", type=cli.positive(3600.0), default=20.0, help="motion recorded per arm [s]")
    p.add_argument("--stride", type=cli.count(1, 250), default=25, help="steps between two labelled candidate sets")
    p.add_argument("--seed", type=cli.integer(0, 2**31 - 1), default=0)
    p.add_argument("--impl", choices=IMPLS, default="auto", help="physics (ArmConfig.impl)")
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def scores(p: np.ndarray, q: np.ndarray) -> dict:
    """The judge's ranking of one population's candidates: ``p`` (S, K) the look-ahead's 0/1
    labels (candidate 0 is ``l_ref``), ``q`` (S, K) the DAN's predictions, one row per step.
    AUCs are :func:`dan_jax.metrics.roc_auc` (ties count half)."""
    from dan_jax import metrics

    p, q = np.asarray(p) > 0.5, np.asarray(q, np.float32)
    hard = p[:, 0] & ~p.all(1)
    pick = np.argmin(q[hard], 1)
    ref = q[p[:, 0], 0]

    def mean(x):
        return float(np.mean(x)) if np.size(x) else None

    auc = float(metrics.roc_auc(q.reshape(-1), p.reshape(-1)))
    return {
        "candidates": int(p.size),
        "danger_fraction": float(p.mean()),
        "roc_auc": None if np.isnan(auc) else auc,
        "hard_steps": int(hard.sum()),
        "within_step_auc": mean(np.asarray(metrics.roc_auc(q[hard], p[hard]))) if hard.any() else None,
        "argmin_safe": mean(~p[hard][np.arange(pick.size), pick]),
        "l_ref_recall_0.1": mean(ref > 0.1),
        "l_ref_recall_0.01": mean(ref > 0.01),
    }


def main(argv=None):
    import jax
    import jax.numpy as jnp

    from dan_jax import ModifyParams, SafetyParams, judge, loop, network
    from dan_jax.loop import LoopParams
    from sims import scripts as common

    args = parse_args(argv)
    base = argparse.Namespace(
        arms=args.arms, seconds=args.seconds, seed=args.seed, impl=args.impl, model=None, no_progress=True, horizon=10
    )
    facts = common.device_facts()
    arm, _, _ = common.make_arms(base)
    dt, chunk = arm.plant.dt, 250
    f_thre = SafetyParams().f_thre
    params = LoopParams(safety=SafetyParams(f_thre=f_thre, f_fault=max(400.0, 2 * f_thre)))
    params = params.replace(modify=ModifyParams(method="approach", slew=2.0, n_relax=4, relax=2.0))

    priors, recordings = {}, {}
    for dan_input, label in CASES:  # the fleet priors of examples/muscle_modification.py, on the prior seed's arms
        if label not in recordings:  # one recording per label, with the wire lengths: both inputs fit on it
            a = argparse.Namespace(**vars(base), prior_arms=args.arms, prior_seconds=args.seconds, prior_label=label)
            t0 = time.perf_counter()
            rec, rf = common.prior_recording(a, arm, params, chunk, tension=True, wire=True)
            recordings[label] = rec, rf, time.perf_counter() - t0
        rec, rf, record_s = recordings[label]
        t0 = time.perf_counter()
        wire = dan_input == "length+tension+wire"
        v, loss, ok, p = common.fit_prior(arm, rec, rf["prior_seed"], True, wire, network.WIRE_REACH)
        pf = {
            "prior_rows": int(ok.sum()),
            "prior_danger_fraction": float(p.mean()),
            "prior_loss_last": float(loss[-1]),
            "prior_record_s": record_s,
            "prior_fit_s": time.perf_counter() - t0,
        }
        print(f"prior {dan_input} / {label}: {pf['prior_rows']} rows, fit {pf['prior_fit_s']:.0f} s")
        priors[(dan_input, label)] = (v, pf)

    # another population's candidates, labelled by the look-ahead, with the reading and wire length beside
    t0 = time.perf_counter()
    test = argparse.Namespace(**{**vars(base), "seed": args.seed + TEST_SEED_OFFSET})
    _, models, axes = common.make_arms(test)
    v_rec = network.with_wire(network.with_tension(common.initial_dan(arm, test.seed)[0]))
    state = common.init_states(arm, common.broadcast(v_rec, args.arms), models, axes, params, test.seed + 1, args.arms)
    rollout = judge.lookahead_rows(arm.plant, arm.geometric, base.horizon, args.stride, 2, "length+tension+wire")
    n_steps = -(-int(round(args.seconds / dt)) // args.stride) * args.stride
    _, rows = loop.Batched(rollout, model_axes=axes)(state, models, params, n_steps)
    rows = jax.tree.map(np.asarray, rows)
    skip = int(round(1.0 / dt)) // args.stride  # the first second: the start from rest, in danger for every judge
    ok = rows["ok"].copy()
    ok[:, :skip] = False
    l, f, w, p = rows["l"][ok], rows["f"][ok], rows["w"][ok], rows["p"][ok]  # (S, K, m), (S, m), (S, m), (S, K)
    f_k, w_k = (np.broadcast_to(x[:, None], l.shape) for x in (f, w))
    record_s = time.perf_counter() - t0
    print(f"test candidates: {args.arms} arms x {n_steps * dt:g} s, {p.shape[0]} steps, {record_s:.0f} s")

    results = {}
    for (dan_input, label), (v, pf) in priors.items():
        travel = [np.asarray(network.wire_travel(l, w_k))] if dan_input == "length+tension+wire" else []
        x = np.concatenate([l, f_k, *travel], -1)
        q = np.asarray(jax.jit(lambda xx, v=v: network.predict(v, xx))(jnp.asarray(x, jnp.float32)))
        r = scores(p, q)
        r.update(pf)
        results[f"{dan_input}/{label}"] = r
        print(dan_input, label, {k: round(vv, 3) if isinstance(vv, float) else vv for k, vv in r.items()})

    out = common.out_dir(args, "judge_inputs")
    common.write_json(
        out / "judge_inputs.json",
        {
            **facts,
            "arms": args.arms,
            "seconds": args.seconds,
            "stride_steps": args.stride,
            "horizon_steps": base.horizon,
            "test_seed": test.seed,
            "test_steps": int(p.shape[0]),
            "test_record_s": record_s,
            "results": results,
        },
    )
    print(f"wrote {out / 'judge_inputs.json'}")


if __name__ == "__main__":
    main()
