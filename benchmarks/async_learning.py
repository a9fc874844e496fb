"""How much the asynchronous learner's delay changes what the DAN learns: sync vs async on one recorded stream.

One recorded stream per arm, replayed through ``dan_jax.controller`` under each schedule:

* ``sync``: the paper; the update runs in the step that keeps the datum and the next
  command already uses the new network;
* ``async lag L``: ``dan_jax.driver.AsyncLearner(lag=L, block=True)``: the update trained
  on the buffer at submit time is swapped in ``L`` periods later (deterministic stand-in
  for a worker thread whose update takes ``L`` periods; on the CPU an update takes a few
  ms, so lag 1-2 is the realistic case, the larger lags are the sensitivity);
* ``sync, seed 2``: the synchronous schedule with another learner seed (shuffling) —
  the spread that is noise, not delay (async shuffles with its own key sequence too).

Streams: randomized actual arms (``sims.randomize``) of the built-in arm stepped in
MuJoCo C (``sims.mjc``), the paper's random motion, the safety mechanism in the loop
(learning off while recording). With modification off the commands do not depend on the
network, so every schedule sees exactly the same stream and differs only in learning.
Each network snapshot (0, 1/3, 2/3, 3/3 of the training time) is scored on another
random motion of the same arm (its own recorded stream): agreement of ``p_pred > 0.1``
with the label (the paper's number), balanced accuracy, and ROC-AUC (``dan_jax.metrics.roc_auc``).

    python benchmarks/async_learning.py --quick --out runs/async   # 2 arms, 60 s (CPU, minutes)
    python benchmarks/async_learning.py --out runs/async           # 8 arms, 300 s (resolves a 2-point difference)
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import (
    CommandParams,
    OnlineParams,
    PretrainParams,
    cli,
    commands,
    controller,
    driver,
    metrics,
    network,
    pretrain,
)
from dan_jax.controller import ControllerConfig, ControllerParams
from sims import bench


def motion(arm, key, n: int) -> np.ndarray:
    """(n, m) l_ref [mm] of the paper's random motion from the arm's initial posture."""
    geo, cp, dt = arm.geometric, CommandParams(), arm.plant.dt
    k0, k1 = jax.random.split(key)
    cs = commands.init(k0, geo, cp, theta0=arm.theta0)

    def body(c, k):
        c, cmd = commands.step(k, c, geo, cp, dt)
        return c, cmd.l_ref

    return np.asarray(jax.jit(lambda cs: jax.lax.scan(body, cs, jax.random.split(k1, n))[1])(cs))


def record(physics, l_refs, v, params):
    """Closed loop on the C arm with the safety mechanism, learning off: (tensions, labels)."""
    m = l_refs.shape[1]
    state = controller.init(jax.random.key(0), v, m, params, l_current=physics.wire)
    fast = controller.PackedStep(state, params, ControllerConfig(learn=False))  # driver.run's step
    packed = fast.pack(state)
    f = np.zeros(m, np.float32)
    tensions, labels = np.empty_like(l_refs), np.full(len(l_refs), np.nan)
    for t in range(len(l_refs)):
        packed, sent, info = fast(packed, l_refs[t], f)
        f = physics.step(np.asarray(sent, np.float64)).astype(np.float32)
        tensions[t] = f
        if t:
            labels[t - 1] = fast.info(info).label
    _, _, info = fast(packed, l_refs[-1], f)
    labels[-1] = fast.info(info).label
    return tensions, labels


def replay(v, l_refs, tensions, l0, params, schedule: str, lag: int, seed: int, snaps):
    """Learn on the recorded stream (through driver.run's packed step); the network at each snapshot step."""
    m = l_refs.shape[1]
    state = controller.init(jax.random.key(seed), v, m, params, l_current=l0)
    cfg = ControllerConfig(schedule=schedule)
    fast = controller.PackedStep(state, params, cfg)
    packed = fast.pack(state)
    learner = driver.AsyncLearner(params.online, cfg.dan, lag=lag, block=True) if schedule == "async" else None
    out = {0: v}
    try:
        for t in range(len(l_refs)):
            f = np.zeros(m, np.float32) if t == 0 else tensions[t - 1]
            packed, _, info = fast(packed, l_refs[t], f)
            if learner is not None:
                packed = learner.exchange_packed(packed, fast, fast.info(info).pending)
            if t + 1 in snaps:
                out[t + 1] = fast.unpack(packed).learner.variables
        state = fast.unpack(packed)
    finally:
        if learner is not None:
            learner.close()
    return out, int(state.learner.n_updates)


def _lags(text: str) -> list[int]:
    lags = [int(x) for x in text.split(",")]
    if not lags or any(x < 1 or x > 10**6 for x in lags):
        raise ValueError("lags are whole periods in [1, 1e6]")
    return lags


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="2 arms, 60 s of learning, 60 s of evaluation")
    p.add_argument("--arms", type=cli.arms, default=8)
    p.add_argument("--seconds", type=cli.seconds, default=300.0)
    p.add_argument("--eval-seconds", type=cli.seconds, default=120.0)
    p.add_argument(
        "--lags",
        type=cli.ArgType(_lags, "comma-separated periods >= 1", ["0", "x", "1,-2"], "1,4"),
        default="1,4,16",
        help="async lags [periods]",
    )
    p.add_argument(
        "--candidates", type=cli.count(1, 1000), default=3, help="randomized arms drawn per arm kept (most danger kept)"
    )
    p.add_argument("--seed", type=cli.integer(0), default=0)
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built."""
    args = build_parser().parse_args(argv)
    if isinstance(args.lags, str):
        args.lags = _lags(args.lags)
    if args.quick:
        args.arms, args.seconds, args.eval_seconds = 2, 60.0, 60.0
    return args


def main(argv=None):
    args = parse_args(argv)
    from sims import arm as arm_lib
    from sims import mjc
    from sims import randomize as rnd
    from sims.config import ArmConfig

    t_start = time.perf_counter()
    info = bench.facts()
    arm = arm_lib.make_arm(None, ArmConfig(impl="jax"))
    dt = arm.plant.dt
    n_train, n_eval = int(round(args.seconds / dt)), int(round(args.eval_seconds / dt))
    pp = PretrainParams(epochs=20 if args.quick else 100)
    v0 = jax.jit(lambda k: pretrain.pretrain(k, arm.geometric, pp)[0])(jax.random.key(args.seed + 1000))
    params = ControllerParams(online=OnlineParams())
    n_cand = args.arms * args.candidates
    models, _ = rnd.randomize(arm.nominal, jax.random.split(jax.random.key(args.seed), n_cand))

    # record: training and evaluation streams of every candidate arm; keep the arms with most danger
    streams = []
    for i in range(n_cand):
        k = jax.random.fold_in(jax.random.key(args.seed + 1), i)
        l_tr, l_ev = motion(arm, jax.random.fold_in(k, 0), n_train), motion(arm, jax.random.fold_in(k, 1), n_eval)
        phys = mjc.randomized_physics(arm, models, i, seed=i)
        l0 = phys.wire.astype(np.float32)
        f_tr, y_tr = record(phys, l_tr, v0, params)
        _, y_ev = record(mjc.randomized_physics(arm, models, i, seed=10_000 + i), l_ev, v0, params)
        streams.append(dict(arm=i, l_tr=l_tr, f_tr=f_tr, y_tr=y_tr, l_ev=l_ev, y_ev=y_ev, l0=l0))
        print(f"arm {i}: danger {np.nanmean(y_tr):.3%} (train), {np.nanmean(y_ev):.3%} (eval)")
    streams.sort(key=lambda s: -np.nanmean(s["y_tr"]) - np.nanmean(s["y_ev"]))
    kept = streams[: args.arms]

    snaps = sorted({n_train // 3, 2 * n_train // 3, n_train})
    schedules = [("sync", "sync", 0, 1)] + [(f"async lag {L}", "async", int(L), 1) for L in args.lags]
    schedules.append(("sync, seed 2", "sync", 0, 2))
    predict = jax.jit(lambda v, x: network.predict(v, x))
    rows = {name: [] for name, *_ in schedules}
    for s in kept:
        for name, schedule, lag, seed in schedules:
            nets, n_upd = replay(v0, s["l_tr"], s["f_tr"], s["l0"], params, schedule, lag, seed, set(snaps))
            per = []
            for step in [0] + snaps:
                pr = np.asarray(predict(nets[step], jnp.asarray(s["l_ev"])))
                sc = metrics.scores(jnp.asarray(pr), jnp.asarray(s["y_ev"]))
                per.append(
                    dict(
                        t_s=step * dt,
                        agreement=float(sc.agreement),
                        balanced_accuracy=float(sc.balanced_accuracy),
                        roc_auc=float(metrics.roc_auc(jnp.asarray(pr), jnp.asarray(s["y_ev"]))),
                    )
                )
            rows[name].append(dict(arm=s["arm"], updates=n_upd, snapshots=per))
            print(
                f"arm {s['arm']} {name:14s} updates {n_upd:4d}  BA "
                + " ".join(f"{r['balanced_accuracy']:.3f}" for r in per)
                + "  AUC "
                + " ".join(f"{r['roc_auc']:.3f}" for r in per)
            )

    summary = {}
    for name, arms in rows.items():
        summary[name] = [
            dict(
                t_s=arms[0]["snapshots"][j]["t_s"],
                **{
                    k: float(np.nanmean([a["snapshots"][j][k] for a in arms]))
                    for k in ("agreement", "balanced_accuracy", "roc_auc")
                },
            )
            for j in range(len(arms[0]["snapshots"]))
        ]
    base = summary["sync"][-1]
    print(f"\nmean over {len(kept)} arms at {args.seconds:g} s (device {info['device']}):")
    print(f"{'schedule':16s} {'agreement':>10s} {'bal. acc.':>10s} {'ROC-AUC':>8s} {'dBA vs sync [pts]':>18s}")
    for name, curve in summary.items():
        last = curve[-1]
        print(
            f"{name:16s} {last['agreement']:10.3f} {last['balanced_accuracy']:10.3f} {last['roc_auc']:8.3f} "
            f"{100 * (last['balanced_accuracy'] - base['balanced_accuracy']):18.1f}"
        )
    res = dict(
        arms=[s["arm"] for s in kept],
        danger_train=[float(np.nanmean(s["y_tr"])) for s in kept],
        danger_eval=[float(np.nanmean(s["y_ev"])) for s in kept],
        seconds=args.seconds,
        eval_seconds=args.eval_seconds,
        summary=summary,
        per_arm=rows,
        wall_s=time.perf_counter() - t_start,
        **info,
    )
    path = bench.write(args.out, "async_learning.json", res)
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
