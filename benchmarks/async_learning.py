"""How much the asynchronous learner's delay changes what the DAN learns: sync vs async on one recorded stream.

One recorded stream per arm, replayed under each schedule:

* ``sync``: the paper; the update runs in the step that keeps the datum and the next
  command already uses the new network (:func:`dan_jax.replay.replay`, the controller's
  synchronous learner);
* ``async lag L``: ``ControllerConfig(schedule="async")`` with
  ``dan_jax.driver.AsyncLearner(lag=L, block=True)``: the update trained on the buffer at
  submit time is swapped in ``L`` periods later (:func:`dan_jax.replay.replay_async`,
  tested equal to that host loop; a worker thread whose update takes ``L`` periods; on the
  CPU an update takes a few ms, so lag 1-2 is the realistic case, the larger lags are the
  sensitivity).

Every schedule runs with ``--seeds`` learner seeds (shuffling); the same seed is given to
sync and async, so each async run has a paired sync run, and the sync runs of different
seeds give the spread that is noise, not delay.

Streams: randomized actual arms (``sims.randomize``) of the built-in arm stepped in
MuJoCo C (``sims.mjc``) through the controller's step (``driver.run``'s packed step), the
paper's random motion, the safety mechanism in the loop (learning off while recording).
With modification off the commands do not depend on the network, so every schedule sees
exactly the same stream and differs only in learning. Each network snapshot (0, 1/3, 2/3,
3/3 of the training time) is scored on another random motion of the same arm (its own
recorded stream): agreement of ``p_pred > 0.1`` with the label (the paper's number),
balanced accuracy, and ROC-AUC (``dan_jax.metrics.roc_auc``). Recording is the host loop
(about 1 ms a period); the replays are one vmapped program over arms and seeds.

    python benchmarks/async_learning.py --quick --out runs/async   # 2 arms, 60 s (CPU, minutes)
    python benchmarks/async_learning.py --out runs/async           # 8 arms x 4 seeds, 300 s
"""

from __future__ import annotations

import functools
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
    metrics,
    network,
    pretrain,
    replay,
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
    """Closed loop on the C arm with the safety mechanism, learning off: the learner's stream
    ``(l_target (T, m) [mm], label (T,))``, datum t's label read in the step after it."""
    m = l_refs.shape[1]
    state = controller.init(jax.random.key(0), v, m, params, l_current=physics.wire)
    fast = controller.PackedStep(state, params, ControllerConfig(learn=False))  # driver.run's step
    packed = fast.pack(state)
    f = np.zeros(m, np.float32)
    targets, labels = np.empty_like(l_refs), np.full(len(l_refs), np.nan, np.float32)
    for t in range(len(l_refs)):
        packed, sent, info = fast(packed, l_refs[t], f)
        f = physics.step(np.asarray(sent, np.float64)).astype(np.float32)
        i = fast.info(info)
        targets[t] = i.l_target
        if t:
            labels[t - 1] = i.label
    _, _, info = fast(packed, l_refs[-1], f)
    labels[-1] = fast.info(info).label
    return targets, labels


def learn(v, x, p, params, lags, seeds, snaps, window=256):
    """Every schedule on every arm's stream: snapshots (schedule, seed, arm, snap, ...) and update counts.

    Schedules: sync, then one per lag; learner seed s is ``controller.init``'s key ``s``.
    One jitted program, vmapped over seeds and arms (and lags for the async replays).
    """
    A, m = x.shape[0], x.shape[-1]
    states = jax.vmap(
        lambda s: jax.vmap(lambda _: controller.init(jax.random.key(s), v, m, params).learner)(jnp.arange(A))
    )(jnp.asarray(seeds))

    def sync(st, xa, pa):
        r = replay.replay(replay.dan(), st, xa, pa, snaps, params.online, window)
        return r.snapshots, r.state.n_updates

    def lagged(lag, st, xa, pa):
        r = replay.replay_async(st, xa, pa, snaps, params.online, lag, window)
        return r.snapshots, r.state.n_updates

    per_seed = lambda f: jax.vmap(jax.vmap(f), in_axes=(0, None, None))  # noqa: E731 (seeds share the streams)
    s_nets, s_upd = jax.jit(per_seed(sync))(states, x, p)
    a_nets, a_upd = jax.jit(jax.vmap(lambda lag: per_seed(functools.partial(lagged, lag))(states, x, p)))(
        jnp.asarray(lags, jnp.int32)
    )
    nets = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), s_nets, a_nets)
    return nets, jnp.concatenate([s_upd[None], a_upd])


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
    p.add_argument("--seeds", type=cli.count(1, 1000), default=4, help="learner seeds per schedule and arm")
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
    t0 = time.perf_counter()
    streams = []
    for i in range(n_cand):
        k = jax.random.fold_in(jax.random.key(args.seed + 1), i)
        l_tr, l_ev = motion(arm, jax.random.fold_in(k, 0), n_train), motion(arm, jax.random.fold_in(k, 1), n_eval)
        phys = mjc.randomized_physics(arm, models, i, seed=i)
        x_tr, y_tr = record(phys, l_tr, v0, params)
        x_ev, y_ev = record(mjc.randomized_physics(arm, models, i, seed=10_000 + i), l_ev, v0, params)
        streams.append(dict(arm=i, x_tr=x_tr, y_tr=y_tr, x_ev=x_ev, y_ev=y_ev))
        print(f"arm {i}: danger {np.nanmean(y_tr):.3%} (train), {np.nanmean(y_ev):.3%} (eval)", flush=True)
    t_record = time.perf_counter() - t0
    streams.sort(key=lambda s: -np.nanmean(s["y_tr"]) - np.nanmean(s["y_ev"]))
    kept = streams[: args.arms]

    snaps = (0, n_train // 3, 2 * n_train // 3, n_train)
    seeds = list(range(1, args.seeds + 1))
    names = ["sync"] + [f"async lag {L}" for L in args.lags]
    t0 = time.perf_counter()
    nets, updates = learn(
        v0, np.stack([s["x_tr"] for s in kept]), np.stack([s["y_tr"] for s in kept]), params, args.lags, seeds, snaps
    )
    jax.block_until_ready(nets)
    t_learn = time.perf_counter() - t0

    # score: (schedule, seed, arm, snapshot) on the arm's evaluation stream
    x_ev = jnp.asarray(np.stack([s["x_ev"] for s in kept]))  # (A, T_ev, m)
    y_ev = jnp.asarray(np.stack([s["y_ev"] for s in kept]))

    def score(v, xa, ya):
        pr = network.predict(v, xa)
        sc = metrics.scores(pr, ya)
        return sc.agreement, sc.balanced_accuracy, metrics.roc_auc(pr, ya)

    per_arm_fn = jax.vmap(jax.vmap(score, in_axes=(0, None, None)))  # arms, then the snapshots of one arm
    shared = lambda f: jax.vmap(f, in_axes=(0, None, None))  # noqa: E731 (schedules and seeds share the streams)
    sc = jax.jit(shared(shared(per_arm_fn)))(nets, x_ev, y_ev)
    agree, ba, auc = (np.asarray(a) for a in sc)  # (schedule, seed, arm, snapshot)
    upd = np.asarray(updates)  # (schedule, seed, arm)

    keys = ("agreement", "balanced_accuracy", "roc_auc")
    summary, per_arm = {}, {}
    for k, name in enumerate(names):
        summary[name] = [
            dict(t_s=snaps[j] * dt, **{n: float(np.nanmean(a[k, :, :, j])) for n, a in zip(keys, (agree, ba, auc))})
            for j in range(len(snaps))
        ]
        per_arm[name] = [
            dict(
                arm=s["arm"],
                updates=[int(u) for u in upd[k, :, i]],
                at_end={n: [float(v) for v in a[k, :, i, -1]] for n, a in zip(keys, (agree, ba, auc))},
            )
            for i, s in enumerate(kept)
        ]

    # paired differences at the end: the same arm and seed under async and sync [BA points]
    def paired(a, k):
        d = 100 * (a[k, :, :, -1] - a[0, :, :, -1])  # (seed, arm)
        arm_mean = np.nanmean(d, axis=0)
        half = 1.96 * np.nanstd(arm_mean, ddof=1) / np.sqrt(len(arm_mean)) if len(arm_mean) > 1 else float("nan")
        return dict(mean=float(np.nanmean(d)), ci95_half=float(half))

    differences = {name: {n: paired(a, k) for n, a in zip(keys, (agree, ba, auc))} for k, name in enumerate(names) if k}
    # noise: how far two sync seeds of the same arm land apart (mean |BA_s - BA_s'| over pairs) [points]
    b = 100 * ba[0, :, :, -1]
    pairs = [abs(b[i] - b[j]) for i in range(len(seeds)) for j in range(i + 1, len(seeds))]
    seed_spread = float(np.nanmean(pairs)) if pairs else None

    print(f"\nmean over {len(kept)} arms x {len(seeds)} seeds at {args.seconds:g} s (device {info['device']}):")
    print(f"{'schedule':16s} {'agreement':>10s} {'bal. acc.':>10s} {'ROC-AUC':>8s} {'dBA vs sync [pts, 95% CI]':>26s}")
    for name, c in summary.items():
        last = c[-1]
        d = differences.get(name, {}).get("balanced_accuracy")
        txt = "" if d is None else f"{d['mean']:+.1f} +- {d['ci95_half']:.1f}"
        print(
            f"{name:16s} {last['agreement']:10.3f} {last['balanced_accuracy']:10.3f} {last['roc_auc']:8.3f} {txt:>26s}"
        )
    spread = "one seed" if seed_spread is None else f"{seed_spread:.1f} pts"
    print(f"sync seed-to-seed |dBA| (same arm): {spread}; record {t_record:.0f} s, learn {t_learn:.0f} s")
    res = dict(
        arms=[s["arm"] for s in kept],
        danger_train=[float(np.nanmean(s["y_tr"])) for s in kept],
        danger_eval=[float(np.nanmean(s["y_ev"])) for s in kept],
        seconds=args.seconds,
        eval_seconds=args.eval_seconds,
        seeds=seeds,
        lags=list(args.lags),
        summary=summary,
        differences_at_end=differences,
        sync_seed_spread_ba_pts=seed_spread,
        per_arm=per_arm,
        record_s=t_record,
        learn_s=t_learn,
        wall_s=time.perf_counter() - t_start,
        **info,
    )
    path = bench.write(args.out, "async_learning.json", res)
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
