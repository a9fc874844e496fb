"""Learnability: how well danger can be predicted on these arms, and how close online learning gets.

The paper's random motion with the safety mechanism on and no modification, so no
command depends on any DAN and every learner can be scored on the same recorded motion.

1. **Record.** Every randomized arm runs ``--segments`` independent motions of
   ``--segment-seconds`` each (its own command keys, each from rest). Segments
   ``0 .. S-3`` are the *training* part, segment ``S-2`` the *validation* motion (best
   thresholds, the peer's hyperparameters), segment ``S-1`` the *test* motion: every
   score below is measured there. The online learners see segments ``0 .. S-2`` in order,
   one stream of ``(S-1) x --segment-seconds`` (the default: 1800 s).
2. **Ceilings.** Per arm, a DAN trained offline on the training part
   (:func:`dan_jax.pretrain.fit`, Adam to convergence; the paper's m-64-64-1 and a wider
   m-256-256-1), for each input — ``l`` (the paper), ``l`` with the tension measured
   before the command [ours], ``l`` with its change since the last command [ours] — and
   each label — the paper's (``dl > 0``), tension above ``f_thre`` now, and danger
   (tension above ``f_thre``) within the next ``--horizon`` steps after the command. Also
   one network pooled over all arms, and the fleet prior alone (trained on the other
   half of the arms). The positive labels of the paper's kind that fall where the
   tension is already below ``f_thre`` (the relaxation's tail), and which danger causes
   the ceiling catches, are reported too.
3. **Online.** The paper's learner and its options replayed on the stream
   (:func:`dan_jax.replay.replay`: exactly the closed loop's learner), snapshots at
   0/60/120/300/600/900/1200/1500/1800 s (scaled with ``--segment-seconds``) scored on
   the test motion: the paper's rule (FIFO, ``N_max`` 100), the class-balanced buffer,
   ``N_max`` 300 and 1000, the fleet prior [ours] (initial DAN trained on the geometric
   model plus the streams of the *other* half of the arms, 2 folds; on ``l + f`` also one
   fitted on their ``[l, f]`` rows), kept frozen, at lower rates or with rehearsal rows,
   and the paper's rule on the other two labels (the names: ``DAN_LEARNERS``).
4. **Peer.** A Fastron-style online kernel perceptron (:mod:`dan_jax.kernel`) with the
   same memory (100 support points), on the same stream; its ``gamma`` / ``c_diff`` are
   chosen on the validation motion.

Scores per arm, then mean over arms: agreement, balanced accuracy, precision, recall at
``p > 0.1`` (the kernel peer: at its own decision ``f > 0``) and at the best threshold
(chosen per arm on the validation motion), ROC-AUC and PR-AUC; beside them the
never-danger predictor.

    python benchmarks/learnability.py --quick             # CPU, a few minutes
    python benchmarks/learnability.py --arms 256          # the run of record (GPU)
    python benchmarks/learnability.py --arms 256 --phases online --only "fleet_prior,frozen" --out O
    python benchmarks/learnability.py --merge O/learnability.json RECORD.json --out M   # added to a record

Writes ``OUT/learnability.json`` and ``OUT/learnability.md`` (impure: files, timing).
"""

from __future__ import annotations

import argparse
import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import (
    FitParams,
    OnlineParams,
    PretrainParams,
    SafetyParams,
    cli,
    experiments,
    kernel,
    loop,
    metrics,
    network,
    online,
    pretrain,
    replay,
    runner,
)
from dan_jax import labels as dj_labels
from dan_jax.loop import LoopConfig, LoopParams
from dan_jax.params import DANConfig
from sims.scripts import CONTROL_DT, write_json

LABELS = ("paper", "tension", "within")
INPUTS = ("l", "l+f", "l+dl")
CAUSES = ("pulley_jam", "foam", "torso", "joint_limit", "antagonist")
#: The online DAN learners of ``--phases online``, in replay order (``--only`` picks among them).
DAN_LEARNERS = (
    "paper",
    "balanced",
    "fleet_prior",
    "fleet_prior+balanced",
    "label=tension",
    "label=within",
    "fleet_prior,frozen",
    "fleet_prior,lr=0.003",
    "fleet_prior,lr=0.001",
    "fleet_prior,balanced,lr=0.001",
    "fleet_prior,rehearsal=50",
    "fleet_prior,balanced,rehearsal=50",
    "input=l+f",
    "input=l+f,balanced",
    "input=l+f,label=tension",
    "input=l+f,fleet_prior,balanced",
    "input=l+f,fleet_prior,balanced,lr=0.003",
    "input=l+f,fleet_prior=l+f,frozen",
    "input=l+f,fleet_prior=l+f,balanced",
    "input=l+f,fleet_prior,balanced,rehearsal=50",
    "n_max=300",
    "n_max=1000",
    "fleet_prior,n_max=1000,rehearsal=500",
    "fleet_prior,balanced,n_max=1000,rehearsal=500",
)
THRESHOLDS = np.concatenate([[0.005, 0.01, 0.02, 0.03], np.arange(0.05, 0.96, 0.05), [0.97, 0.98, 0.99, 0.995]])


# ---------------------------------------------------------------------------------------------
# 1. record


def record(args, arm, models, axes, variables):
    """Streams of every arm and segment, (A, S, T, ...) NumPy arrays."""
    A, S = args.arms, args.segments
    dt = arm.plant.dt
    params = LoopParams(safety=SafetyParams(f_thre=args.f_thre, f_fault=max(400.0, 2 * args.f_thre)))
    cfg = LoopConfig(learn=False, record_vectors=True, record_extras=True)
    fn = loop.batched_rollout(arm.plant, arm.geometric, cfg, model_axes=axes)
    tiled = experiments._tile(models, S, axes)  # instance j * A + i: arm i, segment j
    keys = jax.random.split(jax.random.key(args.seed + 1), A * S)
    v = jax.tree.map(lambda x: jnp.broadcast_to(x, (A * S,) + x.shape), variables)
    state = jax.jit(
        jax.vmap(lambda k, vv, m: loop.init(k, arm.plant, arm.geometric, vv, m, params), in_axes=(0, 0, axes))
    )(keys, v, tiled)

    def select(rec):
        e = rec.extras
        cause = (
            e.pulley_jam.astype(jnp.uint8)
            | (e.foam_contact.astype(jnp.uint8) << 1)
            | (e.torso_contact.astype(jnp.uint8) << 2)
            | (e.joint_limit.astype(jnp.uint8) << 3)
        )
        return dict(
            l=rec.vectors["l_target"],
            f=rec.vectors["tension"],
            p=rec.label,
            valid=(rec.fault == 0) & rec.finite,
            cause=cause,
        )

    rec = experiments.record(
        fn, state, tiled, params, args.segment_seconds, dt, args.chunk, select, progress=not args.no_progress
    )
    # (S * A, T, ...) segment-major -> (A, S, T, ...)
    return {k: np.swapaxes(x.reshape((S, A) + x.shape[1:]), 0, 1) for k, x in rec.items()}


def derived_labels(rec, f_thre: float, horizon: int):
    """The three labels, NaN where the learner is given none (a fault step)."""
    over = np.any(rec["f"] > f_thre, axis=-1)  # tension measured after the command
    within = np.stack([np.asarray(dj_labels.ahead(over[a], horizon)) for a in range(over.shape[0])])
    out = {}
    for name, y in (("paper", rec["p"] > 0.5), ("tension", over), ("within", within)):
        out[name] = np.where(rec["valid"], y.astype(np.float32), np.nan).astype(np.float32)
    return out, over


def features(rec, kind: str, segs):
    """Inputs of the chosen segments, (A, len(segs), T, m_in)."""
    l = rec["l"][:, segs]
    if kind == "l":
        return l
    if kind == "l+f":  # the tension measured before the command: what the controller knows then
        f = rec["f"][:, segs]
        prev = np.concatenate([f[:, :, :1], f[:, :, :-1]], axis=2)
        return np.concatenate([l, prev], -1)
    if kind == "l+dl":
        d = np.concatenate([np.zeros_like(l[:, :, :1]), np.diff(l, axis=2)], axis=2)
        return np.concatenate([l, d], -1)
    raise ValueError(kind)


# ---------------------------------------------------------------------------------------------
# scoring


def _per_arm_scores(p, y, threshold):
    """Per-arm scores at a per-arm (A,) or scalar threshold; p, y: (A, T), y NaN = unlabelled."""
    mask = np.isfinite(y)
    thr = np.broadcast_to(np.asarray(threshold, np.float32), (p.shape[0],))[:, None]
    pred, true = (p > thr) & mask, (y > 0.5) & mask
    c = metrics.Counts(
        tp=(pred & true).sum(1), fp=(pred & ~true).sum(1), tn=(~pred & ~true & mask).sum(1), fn=(~pred & true).sum(1)
    )
    return metrics.from_counts(jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), c))


def best_thresholds(p_val, y_val) -> np.ndarray:
    """Per arm, the threshold of the grid with the best balanced accuracy on the validation motion."""
    return np.asarray(metrics.best_threshold(p_val, y_val, THRESHOLDS, mask=np.isfinite(y_val)), np.float64)


def score(p_test, y_test, p_val=None, y_val=None, threshold=0.1, thresholds=None) -> dict:
    """Mean over arms (NaN-ignoring) of every score on the test motion."""
    mask = np.isfinite(y_test)
    yb = np.where(mask, y_test, 0.0)
    at = _per_arm_scores(p_test, y_test, threshold)
    out = {
        f"{k}@{threshold:g}": _mean(getattr(at, k)) for k in ("agreement", "balanced_accuracy", "precision", "recall")
    }
    out["predicted_fraction"] = _mean(at.predicted_fraction)
    out["roc_auc"] = _mean(metrics.roc_auc(jnp.asarray(p_test), jnp.asarray(yb), jnp.asarray(mask)))
    out["pr_auc"] = _mean(metrics.pr_auc(jnp.asarray(p_test), jnp.asarray(yb), jnp.asarray(mask)))
    if thresholds is None and p_val is not None:
        thresholds = best_thresholds(p_val, y_val)
    if thresholds is not None:
        best = _per_arm_scores(p_test, y_test, thresholds)
        out.update(
            {f"{k}@best": _mean(getattr(best, k)) for k in ("agreement", "balanced_accuracy", "precision", "recall")}
        )
        out["best_threshold_median"] = float(np.median(thresholds))
    return out


def _mean(x) -> float | None:
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def baseline(y_test) -> dict:
    never = _per_arm_scores(np.zeros_like(y_test), y_test, 0.5)
    return {
        "danger_fraction": _mean(never.danger_fraction),
        "never_danger_agreement": _mean(never.agreement),
        "arms_with_danger": int(np.sum(np.nansum(y_test, 1) > 0)),
    }


# ---------------------------------------------------------------------------------------------
# 2. ceilings


def _rows_per_arm(x, y, stride: int, rng):
    """(A, N, m), (A, N): every stride-th labelled row of each arm, padded to one N by resampling."""
    A = x.shape[0]
    x = x.reshape(A, -1, x.shape[-1])[:, ::stride]
    y = y.reshape(A, -1)[:, ::stride]
    n = x.shape[1]
    idx = []
    for a in range(A):
        ok = np.flatnonzero(np.isfinite(y[a]))
        if ok.size == 0:
            ok = np.arange(n)  # no label at all: train on zeros (scores will be NaN anyway)
        pad = rng.choice(ok, n - ok.size) if ok.size < n else np.empty(0, int)
        idx.append(np.concatenate([ok, pad]))
    idx = np.stack(idx)
    xs = np.take_along_axis(x, idx[..., None], 1)
    ys = np.nan_to_num(np.take_along_axis(y, idx, 1))
    return xs, ys


def fit_per_arm(key, x, y, hidden, fit_params):
    """One DAN per arm, vmapped: x (A, N, m), y (A, N)."""
    cfg = DANConfig(hidden=hidden)
    m = x.shape[-1]
    mu, sd = x.mean(1), x.std(1)

    def one(k, xa, ya, mua, sda):
        k_init, k_fit = jax.random.split(k)
        v0 = network.init(k_init, m, cfg, l_mean=mua, l_scale=sda)
        return pretrain.fit(k_fit, v0, xa, ya, fit_params, cfg)

    v, loss = jax.jit(jax.vmap(one))(
        jax.random.split(key, x.shape[0]), jnp.asarray(x), jnp.asarray(y), jnp.asarray(mu), jnp.asarray(sd)
    )
    return v, np.asarray(loss), cfg


def _epochs_for(n_rows: int, batch: int, epochs: int, min_steps: int = 3000) -> int:
    """Epochs for a fit on many rows: a third of the per-arm epochs, but at least ``min_steps`` steps."""
    return max(epochs // 3, -(-min_steps // max(n_rows // batch, 1)), 1)


def fit_pooled(key, x, y, hidden, fit_params):
    cfg = DANConfig(hidden=hidden)
    k_init, k_fit = jax.random.split(key)
    v0 = network.init(k_init, x.shape[-1], cfg, l_mean=x.mean(0), l_scale=x.std(0))
    v, loss = jax.jit(lambda k: pretrain.fit(k, v0, jnp.asarray(x), jnp.asarray(y), fit_params, cfg))(k_fit)
    return v, np.asarray(loss), cfg


@functools.partial(jax.jit, static_argnames=("cfg", "shared"))
def _predict(v, x, cfg, shared):
    return jax.vmap(lambda vv, xx: network.predict(vv, xx, cfg), in_axes=(None if shared else 0, 0))(v, x)


@jax.jit
def _kernel_predict(states, x, params):
    return jax.vmap(lambda s, z: kernel.predict(s, z, params))(states, x)


def _sliced(f, x, batch=8192):
    return np.concatenate([np.asarray(f(jnp.asarray(x[:, i : i + batch]))) for i in range(0, x.shape[1], batch)], 1)


def predict_arms(v, x, cfg, shared=False):
    """p for x (A, T, m) with per-arm (or one shared) variables, in slices of T."""
    return _sliced(lambda xx: _predict(v, xx, cfg, shared), x)


def ceilings(args, rec, labels, over, key):
    S = args.segments
    train, val, test = list(range(S - 2)), S - 2, S - 1
    rng = np.random.default_rng(args.seed)
    fp = FitParams(batch_size=args.batch, epochs=args.epochs)
    rows = {}
    runs = [(i, lab, (64, 64)) for i in INPUTS for lab in LABELS] + [
        ("l", "paper", (256, 256)),
        ("l", "tension", (256, 256)),
    ]
    feats = {}
    for i, lab, hidden in runs:
        t0 = time.perf_counter()
        if i not in feats:
            feats[i] = (features(rec, i, train), features(rec, i, [val])[:, 0], features(rec, i, [test])[:, 0])
        xtr, xva, xte = feats[i]
        xs, ys = _rows_per_arm(xtr, labels[lab][:, train], args.stride, rng)
        key, k = jax.random.split(key)
        v, loss, cfg = fit_per_arm(k, xs, ys, hidden, fp)
        pv, pt = predict_arms(v, xva, cfg), predict_arms(v, xte, cfg)
        name = f"per_arm/{i}/{lab}/{'x'.join(map(str, hidden))}"
        thr = best_thresholds(pv, labels[lab][:, val])
        rows[name] = {
            **score(pt, labels[lab][:, test], thresholds=thr),
            "onset_recall@0.1": onset_recall(pt, labels[lab][:, test], 0.1),
            "onset_recall@best": onset_recall(pt, labels[lab][:, test], thr),
            "train_loss_first_last": [float(np.mean(loss[:, 0])), float(np.mean(loss[:, -1]))],
            "train_loss_half": float(np.mean(loss[:, loss.shape[1] // 2])),
            "wall_s": time.perf_counter() - t0,
        }
        if (i, lab, hidden) == ("l", "paper", (64, 64)):
            causes = cause_table(rec, labels["paper"], over, pt, rows[name]["best_threshold_median"], test)
        print(
            f"  {name:28s} ROC-AUC {_fmt(rows[name]['roc_auc'])}  balanced@0.1 {_fmt(rows[name]['balanced_accuracy@0.1'])}"
            f"  agreement@0.1 {_fmt(rows[name]['agreement@0.1'])}  ({rows[name]['wall_s']:.0f} s)",
            flush=True,
        )
    # pooled over all arms, and the fleet prior alone (other half of the arms only)
    xtr, xva, xte = feats["l"]
    for lab in ("paper", "tension"):
        t0 = time.perf_counter()
        xs, ys = _rows_per_arm(xtr, labels[lab][:, train], args.stride * args.pool_stride, rng)
        key, k = jax.random.split(key)
        fpp = FitParams(
            batch_size=4 * args.batch, epochs=_epochs_for(xs.shape[0] * xs.shape[1], 4 * args.batch, args.epochs)
        )
        v, loss, cfg = fit_pooled(k, xs.reshape(-1, xs.shape[-1]), ys.reshape(-1), (64, 64), fpp)
        pv, pt = predict_arms(v, xva, cfg, shared=True), predict_arms(v, xte, cfg, shared=True)
        thr = best_thresholds(pv, labels[lab][:, val])
        rows[f"pooled/l/{lab}/64x64"] = {
            **score(pt, labels[lab][:, test], thresholds=thr),
            "onset_recall@0.1": onset_recall(pt, labels[lab][:, test], 0.1),
            "onset_recall@best": onset_recall(pt, labels[lab][:, test], thr),
            "wall_s": time.perf_counter() - t0,
        }
        print(f"  pooled/l/{lab}: ROC-AUC {_fmt(rows[f'pooled/l/{lab}/64x64']['roc_auc'])}", flush=True)
    return rows, causes


def onset_recall(p_test, y_test, threshold) -> float | None:
    """Share of the test episodes (runs of label 1) whose first step is flagged: predicting the
    command that *starts* a danger, not its continuation (which a tension input sees for free)."""
    y = np.nan_to_num(y_test) > 0.5
    prev = np.concatenate([np.zeros((y.shape[0], 1), bool), y[:, :-1]], 1)
    onset = y & ~prev
    thr = np.broadcast_to(np.asarray(threshold, np.float32), (p_test.shape[0],))[:, None]
    n = int(onset.sum())
    return float(((p_test > thr) & onset).sum() / n) if n else None


def cause_table(rec, label, over, p_test, thr_best, test):
    """Per cause: test episodes, and how often the ceiling flags the command that starts one."""
    y = label[:, test] > 0.5
    cause = rec["cause"][:, test]
    ov = over[:, test]
    out = {
        c: {"episodes": 0, "onset_caught@0.1": 0, "onset_caught@best": 0, "steps": 0, "steps_caught@0.1": 0}
        for c in CAUSES
    }
    for a in range(y.shape[0]):
        d = np.concatenate([[False], y[a], [False]])
        edges = np.flatnonzero(d[1:] != d[:-1])
        for s, e in zip(edges[0::2], edges[1::2]):
            pick = ov[a, s:e] if ov[a, s:e].any() else np.ones(e - s, bool)
            bits = np.bitwise_or.reduce(cause[a, s:e][pick])
            c = next((n for n, b in zip(CAUSES[:4], (1, 2, 4, 8)) if bits & b), "antagonist")
            r = out[c]
            r["episodes"] += 1
            r["onset_caught@0.1"] += int(p_test[a, s] > 0.1)
            r["onset_caught@best"] += int(p_test[a, s] > thr_best)
            r["steps"] += e - s
            r["steps_caught@0.1"] += int(np.sum(p_test[a, s:e] > 0.1))
    for r in out.values():
        n, k = max(r["episodes"], 1), max(r["steps"], 1)
        r["onset_recall@0.1"] = r["onset_caught@0.1"] / n if r["episodes"] else None
        r["onset_recall@best"] = r["onset_caught@best"] / n if r["episodes"] else None
        r["step_recall@0.1"] = r["steps_caught@0.1"] / k if r["steps"] else None
    return out


def tail_share(labels, over) -> dict:
    """Share of the paper's positive labels where no tension is above f_thre (the relaxation's tail)."""
    pos = labels["paper"] > 0.5
    tail = pos & ~over
    per_arm = tail.reshape(tail.shape[0], -1).sum(1) / np.maximum(pos.reshape(pos.shape[0], -1).sum(1), 1)
    return {
        "overall": float(tail.sum() / max(pos.sum(), 1)),
        "per_arm": experiments.spread(per_arm[pos.reshape(pos.shape[0], -1).any(1)]),
    }


# ---------------------------------------------------------------------------------------------
# 3-4. online learners replayed on the stream


def snapshot_fractions(n_segments: int) -> tuple[float, ...]:
    """Snapshot times in segments: 0, 0.2, 0.4, 1, 2, ..., S-1 (0..1800 s for 7 x 300 s); the
    second to last (S-2) is the end of the training part, before the validation motion."""
    return (0.0, 0.2, 0.4) + tuple(float(k) for k in range(1, n_segments))


def stream(rec, labels, S):
    """The online learners' stream: segments 0..S-2 in order; x (A, T, m) and p per label (A, T)."""
    A = rec["l"].shape[0]
    x = rec["l"][:, : S - 1].reshape(A, -1, rec["l"].shape[-1])
    return x, {lab: labels[lab][:, : S - 1].reshape(A, -1) for lab in LABELS}


def replay_dan(variants, x, window):
    """variants: [(name, OnlineParams, variables (A, ...), p (A, T_stream)[, (seed_x (A, k, d), seed_p (A, k))])]
    of one n_max; the optional rows prefill each arm's buffer (:func:`dan_jax.online.prefill`)."""
    n_max = variants[0][1].n_max
    if any(v[1].n_max != n_max for v in variants):
        raise ValueError("one replay group shares one n_max (a static buffer size)")
    params = jax.tree.map(lambda *a: jnp.stack([jnp.asarray(v, jnp.float32) for v in a]), *[v[1] for v in variants])
    A = x.shape[0]
    keys = jax.random.split(jax.random.key(7), A)  # the same learner keys for every variant: paired runs
    init = jax.jit(jax.vmap(lambda k, vv, pr: online.init(k, vv, pr), in_axes=(0, 0, None)))
    fill = jax.jit(jax.vmap(online.prefill))
    per_variant = []
    for vi, variant in enumerate(variants):
        st = init(keys, variant[2], jax.tree.map(lambda a: a[vi], params))
        per_variant.append(fill(st, *variant[4]) if len(variant) > 4 else st)
    states = jax.tree.map(lambda *a: jnp.stack(a), *per_variant)
    p = jnp.asarray(np.stack([vv[3] for vv in variants]))
    return states, params, p


def _seed_rows(rng, x_rows, p_rows, n_arms, k):
    """``k`` rows per arm from another fold's labelled rows, half of them dangerous (drawn
    with replacement where a class has fewer): rehearsal rows for a fleet prior."""
    danger, safe = np.flatnonzero(p_rows > 0.5), np.flatnonzero(p_rows <= 0.5)
    n_d = k // 2 if len(danger) else 0
    idx = np.concatenate(
        [
            rng.choice(danger, (n_arms, n_d), replace=len(danger) < n_d * n_arms)
            if n_d
            else np.zeros((n_arms, 0), int),
            rng.choice(safe, (n_arms, k - n_d), replace=len(safe) < (k - n_d) * n_arms),
        ],
        axis=1,
    )
    idx = np.take_along_axis(idx, rng.permuted(np.tile(np.arange(k), (n_arms, 1)), axis=1), axis=1)
    return x_rows[idx].astype(np.float32), p_rows[idx].astype(np.float32)


def run_replay(learner, states, x, p, params, snaps, window):
    one = lambda s, xx, pp, pr: replay.replay(learner, s, xx, pp, snaps, pr, window=window)  # noqa: E731
    fn = jax.jit(jax.vmap(jax.vmap(one, in_axes=(0, 0, 0, None)), in_axes=(0, None, 0, 0)))
    t0 = time.perf_counter()
    res = jax.block_until_ready(fn(states, jnp.asarray(x), p, params))
    return res, time.perf_counter() - t0


def online_curves(args, rec, labels, dan0, arm, key, which=("dan", "peer"), on_group=None):
    """Curves of the DAN learners (``"dan"`` in ``which``) and of the kernel peer (``"peer"``);
    ``on_group(curves, timing, times)`` after each replay (impure callers write partial results)."""
    S, T = args.segments, rec["l"].shape[2]
    val, test = S - 2, S - 1
    x, ps = stream(rec, labels, S)
    fracs = snapshot_fractions(S)
    snaps = tuple(int(round(f * T)) for f in fracs)
    times = [s * arm.plant.dt for s in snaps]
    A = x.shape[0]
    xva, xte = rec["l"][:, val], rec["l"][:, test]
    base = jax.tree.map(lambda a: np.broadcast_to(np.asarray(a), (A,) + np.shape(a)), dan0)
    curves, timing, peer = {}, {}, {}
    if "dan" in which:
        dan_curves(args, rec, labels, arm, key, x, ps, xva, xte, base, snaps, times, curves, timing, on_group)
    if "peer" in which:
        peer = peer_curves(args, labels, x, ps, xva, xte, base, snaps, times, fracs, curves, timing)
    return curves, peer, timing, times


def dan_curves(args, rec, labels, arm, key, x, ps, xva, xte, base, snaps, times, curves, timing, on_group):
    """The DAN learners' curves into ``curves`` (one replay per group of one buffer size and input)."""
    S, A = args.segments, x.shape[0]
    val, test = S - 2, S - 1
    inputs = {
        "l": (x, xva, xte),
        "l+f": (
            features(rec, "l+f", list(range(S - 1))).reshape(A, -1, 2 * x.shape[-1]),
            features(rec, "l+f", [val])[:, 0],
            features(rec, "l+f", [test])[:, 0],
        ),
    }
    wide = jax.tree.map(lambda a: np.asarray(a), network.with_tension(base))
    # fleet prior: 2 folds; each arm starts from the prior of the other fold's streams (training part)
    t0 = time.perf_counter()
    prior = jax.tree.map(lambda a: np.array(a), base)
    # rehearsal rows [ours]: each arm's buffer prefilled with rows of the other fold (its prior's data)
    rng, k_seed = np.random.default_rng(args.seed + 4), 500
    seeds = {"l": [np.zeros((A, k_seed, x.shape[-1]), np.float32), np.zeros((A, k_seed), np.float32)]}
    seeds["l+f"] = [np.zeros((A, k_seed, 2 * x.shape[-1]), np.float32), seeds["l"][1].copy()]
    t_idx = np.arange(0, rec["l"].shape[2], args.prior_stride)
    l_train = rec["l"][:, : S - 2, t_idx]  # the prior's rows only: (A, S - 2, T / stride, m)
    f_prev = rec["f"][:, : S - 2, np.maximum(t_idx - 1, 0)]  # the tension before each (as features())
    p_train = labels["paper"][:, : S - 2, t_idx]
    x_train = {"l": l_train, "l+f": np.concatenate([l_train, f_prev], -1)}
    prior_lf = None
    for prior_arms, eval_arms in experiments.fleet_folds(A, 2):
        rows = {kind: experiments.stream_rows(xx, p_train, prior_arms, range(S - 2)) for kind, xx in x_train.items()}
        for kind, (rx, rp) in rows.items():
            seeds[kind][0][eval_arms], seeds[kind][1][eval_arms] = _seed_rows(rng, rx, rp, len(eval_arms), k_seed)
        lx, lp = rows["l"]  # the l prior's rows: the training part of the other fold, every prior_stride-th step
        key, k = jax.random.split(key)
        v, _ = jax.jit(
            lambda kk: pretrain.fleet_prior(
                kk,
                arm.geometric,
                lx,
                lp,
                PretrainParams(),
                FitParams(batch_size=4 * args.batch, epochs=_epochs_for(len(lp) + 12000, 4 * args.batch, args.epochs)),
            )
        )(k)
        for leaf_p, leaf_v in zip(jax.tree.leaves(prior), jax.tree.leaves(v)):
            leaf_p[eval_arms] = np.asarray(leaf_v)
        # [ours] a fleet prior on l + tension: the widened l prior fitted on the same arms' [l, f] rows
        key, k = jax.random.split(key)
        fx, fp = (jnp.asarray(a) for a in rows["l+f"])
        m = x.shape[-1]
        v_lf, _ = jax.jit(
            lambda kk: pretrain.fleet_prior_tension(
                kk,
                v,
                fx[:, :m],
                fx[:, m:],
                fp,
                FitParams(batch_size=4 * args.batch, epochs=_epochs_for(len(fp), 4 * args.batch, args.epochs)),
            )
        )(k)
        if prior_lf is None:
            prior_lf = jax.tree.map(lambda a: np.zeros((A,) + a.shape, a.dtype), v_lf)
        for leaf_p, leaf_v in zip(jax.tree.leaves(prior_lf), jax.tree.leaves(v_lf)):
            leaf_p[eval_arms] = np.asarray(leaf_v)
    t_prior = time.perf_counter() - t0
    print(f"  fleet priors (l; l + f): 2 folds, {len(lp)} rows each ({t_prior:.0f} s)", flush=True)

    paper, balanced = OnlineParams(), OnlineParams(balance=1.0)
    wide_prior = jax.tree.map(lambda a: np.asarray(a), network.with_tension(prior))

    def seeded(kind, k):
        return seeds[kind][0][:, :k], seeds[kind][1][:, :k]

    # (input, variants): one replay per group (one buffer size, one input width)
    groups = [
        (
            "l",
            [
                ("paper", paper, base, ps["paper"]),
                ("balanced", balanced, base, ps["paper"]),
                ("fleet_prior", paper, prior, ps["paper"]),
                ("fleet_prior+balanced", balanced, prior, ps["paper"]),
                ("label=tension", paper, base, ps["tension"]),
                ("label=within", paper, base, ps["within"]),
                # keeping the prior: the paper's rule unlearns it within ~100 own rows, so
                # never update (n_thre >= n_max), or update at a lower rate
                ("fleet_prior,frozen", OnlineParams(n_thre=paper.n_max), prior, ps["paper"]),
                ("fleet_prior,lr=0.003", OnlineParams(learning_rate=0.003), prior, ps["paper"]),
                ("fleet_prior,lr=0.001", OnlineParams(learning_rate=0.001), prior, ps["paper"]),
                ("fleet_prior,balanced,lr=0.001", OnlineParams(balance=1.0, learning_rate=0.001), prior, ps["paper"]),
                # or rehearse it: the buffer starts with other arms' rows (online.prefill)
                ("fleet_prior,rehearsal=50", paper, prior, ps["paper"], seeded("l", 50)),
                ("fleet_prior,balanced,rehearsal=50", balanced, prior, ps["paper"], seeded("l", 50)),
            ],
        ),
        # [ours] the DAN on [l, f before the command] (LoopConfig(dan_input="length+tension")),
        # from the same pretrained DAN with zero tension weights
        (
            "l+f",
            [
                ("input=l+f", paper, wide, ps["paper"]),
                ("input=l+f,balanced", balanced, wide, ps["paper"]),
                ("input=l+f,label=tension", paper, wide, ps["tension"]),
                ("input=l+f,fleet_prior,balanced", balanced, wide_prior, ps["paper"]),
                (
                    "input=l+f,fleet_prior,balanced,lr=0.003",
                    OnlineParams(balance=1.0, learning_rate=0.003),
                    wide_prior,
                    ps["paper"],
                ),
                ("input=l+f,fleet_prior=l+f,frozen", OnlineParams(n_thre=paper.n_max), prior_lf, ps["paper"]),
                ("input=l+f,fleet_prior=l+f,balanced", balanced, prior_lf, ps["paper"]),
                (
                    "input=l+f,fleet_prior,balanced,rehearsal=50",
                    balanced,
                    wide_prior,
                    ps["paper"],
                    seeded("l+f", 50),
                ),
            ],
        ),
        ("l", [("n_max=300", OnlineParams(n_max=300), base, ps["paper"])]),
        (
            "l",
            [
                ("n_max=1000", OnlineParams(n_max=1000), base, ps["paper"]),
                (
                    "fleet_prior,n_max=1000,rehearsal=500",
                    OnlineParams(n_max=1000),
                    prior,
                    ps["paper"],
                    seeded("l", 500),
                ),
                (
                    "fleet_prior,balanced,n_max=1000,rehearsal=500",
                    OnlineParams(n_max=1000, balance=1.0),
                    prior,
                    ps["paper"],
                    seeded("l", 500),
                ),
            ],
        ),
    ]
    if [name for _, g in groups for name, *_ in g] != list(DAN_LEARNERS):
        raise AssertionError("DAN_LEARNERS lists the replay groups' learners in order")
    if args.only:  # a subset (e.g. new options beside a run of record); a group left empty is skipped
        groups = [(kind, [v for v in g if v[0] in args.only]) for kind, g in groups]
        groups = [(kind, g) for kind, g in groups if g]
    timing["fleet_prior_s"] = t_prior
    learner = replay.dan()
    for kind, group in groups:
        xs, xva_g, xte_g = inputs[kind]
        states, params, p = replay_dan(group, xs, args.window)
        res, wall = run_replay(learner, states, xs, p, params, snaps, args.window)
        timing["+".join(g[0] for g in group)] = {"wall_s": wall, "iterations_max": int(np.max(res.iterations))}
        print(f"  replay {[g[0] for g in group]}: {wall:.0f} s, {int(np.max(res.iterations))} iterations", flush=True)
        for vi, (name, *_) in enumerate(group):
            lab = dict(kv.split("=") for kv in name.split(",") if "=" in kv).get("label", "paper")
            kept = np.asarray(res.kept[vi]).reshape(A, -1)
            curves[name] = curve(
                res.snapshots,
                vi,
                xva_g,
                xte_g,
                labels[lab][:, val],
                labels[lab][:, test],
                times,
                kept,
                snaps,
                predict=lambda v, xx: predict_arms(v, xx, DANConfig()),
                threshold=0.1,
            )
            curves[name]["label"] = lab
        if on_group is not None:
            on_group(curves, timing, times)


def peer_curves(args, labels, x, ps, xva, xte, base, snaps, times, fracs, curves, timing):
    """The kernel peer on the same stream: a small grid, chosen on the validation motion."""
    S, A = args.segments, x.shape[0]
    val, test = S - 2, S - 1
    grid = [(g, c) for g in args.kernel_gamma for c in (0.0, 20.0)]
    kp = kernel.KernelParams(
        gamma=jnp.asarray([g for g, _ in grid]),
        c_diff=jnp.asarray([c for _, c in grid]),
        beta=jnp.ones(len(grid)),
        l_max=jnp.full(len(grid), 1e4),
    )
    ks = jax.vmap(lambda mu, sd: kernel.init(mu, sd, support_size=100))(
        jnp.asarray(base["norm"]["mean"]), jnp.asarray(base["norm"]["scale"])
    )
    ks = jax.tree.map(lambda a: jnp.broadcast_to(a, (len(grid),) + a.shape), ks)
    p_ker = jnp.broadcast_to(jnp.asarray(ps["paper"]), (len(grid),) + ps["paper"].shape)
    res, wall = run_replay(kernel.learner(), ks, x, p_ker, kp, snaps, args.window)
    timing["kernel"] = {"wall_s": wall, "iterations_max": int(np.max(res.iterations))}
    print(f"  replay kernel peer x{len(grid)}: {wall:.0f} s", flush=True)
    peer = {}
    for vi, (g, c) in enumerate(grid):
        pr = jax.tree.map(lambda a: a[vi], kp)
        pred = lambda st, xx, pr=pr: _sliced(lambda z: _kernel_predict(st, z, pr), xx)  # noqa: E731
        peer[f"gamma={g:g},c_diff={c:g}"] = curve(
            res.snapshots,
            vi,
            xva,
            xte,
            labels["paper"][:, val],
            labels["paper"][:, test],
            times,
            np.asarray(res.kept[vi]).reshape(A, -1),
            snaps,
            predict=pred,
            threshold=0.5,
        )
    i_sel = fracs.index(float(S - 2))
    best = max(peer, key=lambda n: peer[n]["val_balanced@own"][i_sel] or 0.0)
    curves["kernel_peer"] = {**peer[best], "chosen": best, "label": "paper"}
    return peer


def curve(snapshots, vi, xva, xte, yva, yte, times, kept, snaps, predict, threshold):
    """Scores on the test motion of every snapshot of variant vi."""
    S_val = len(times) - 2  # the snapshot at the end of the training part (before the validation motion)
    rows = {
        k: []
        for k in (
            "agreement@t",
            "balanced@t",
            "precision@t",
            "recall@t",
            "roc_auc",
            "pr_auc",
            "agreement@best",
            "balanced@best",
            "val_balanced@own",
        )
    }
    thr_last = None
    for j in range(len(times)):
        snap = jax.tree.map(lambda a: a[vi][:, j], snapshots)
        pt, pv = predict(snap, xte), predict(snap, xva)
        thr = best_thresholds(pv, yva) if j <= S_val else thr_last
        if j == S_val:
            thr_last = thr
        sc = score(pt, yte, threshold=threshold, thresholds=thr)
        vs = _per_arm_scores(pv, yva, threshold)
        rows["agreement@t"].append(sc[f"agreement@{threshold:g}"])
        rows["balanced@t"].append(sc[f"balanced_accuracy@{threshold:g}"])
        rows["precision@t"].append(sc[f"precision@{threshold:g}"])
        rows["recall@t"].append(sc[f"recall@{threshold:g}"])
        rows["roc_auc"].append(sc["roc_auc"])
        rows["pr_auc"].append(sc["pr_auc"])
        rows["agreement@best"].append(sc["agreement@best"])
        rows["balanced@best"].append(sc["balanced_accuracy@best"])
        rows["val_balanced@own"].append(_mean(vs.balanced_accuracy))
    cum = np.cumsum(kept, 1)
    rows["kept_mean"] = [float(np.mean(cum[:, s - 1])) if s else 0.0 for s in snaps]
    rows["threshold"] = threshold
    rows["t_s"] = list(times)
    return rows


# ---------------------------------------------------------------------------------------------


def _fmt(x):
    return "  -  " if x is None else f"{x:.3f}"


def table(result) -> str:
    """The docs table: paper | ours (paper rule) | best option | ceiling | kernel peer; then the
    ceilings by input and label, the causes, and the online curves (each part where it was run)."""
    c = result.get("online", {})
    t = result.get("online_times_s", [])
    ceil = result.get("ceilings", {})
    base = result["baseline_test"]["paper"]
    cfg = result["config"]
    lines = [
        f"Test motion: {cfg['segment_seconds']:g} s per arm, {cfg['arms']} arms, "
        f"label `dl > 0` (the paper's), input `l` unless named (`l+f`: with the tension measured before the command); "
        f"device {result['device']}" + ("." if "devices_by_phase" in result else f", {result.get('date', '')[:10]}."),
        "",
        "| | agreement @0.1 | balanced acc. @0.1 | recall @0.1 | precision @0.1 | ROC-AUC | PR-AUC |",
        "|---|---:|---:|---:|---:|---:|---:|",
        "| paper (Musashi, 300 s) | 0.72 | - | - | - | - | - |",
        f"| never-danger | {_fmt(base['never_danger_agreement'])} | 0.500 | 0.000 | - | 0.500 | {_fmt(base['danger_fraction'])} |",
    ]

    def row(label, r, i=None):  # one learner's scores at p > 0.1: a snapshot i of a curve, or an offline score
        at = (lambda k: r[f"{k}@t"][i]) if i is not None else (lambda k: r[f"{k}@0.1"])
        auc, pr = (r["roc_auc"][i], r["pr_auc"][i]) if i is not None else (r["roc_auc"], r["pr_auc"])
        ba = at("balanced") if i is not None else r["balanced_accuracy@0.1"]
        lines.append(
            f"| {label} | {_fmt(at('agreement'))} | {_fmt(ba)} | {_fmt(at('recall'))} | {_fmt(at('precision'))} | "
            f"{_fmt(auc)} | {_fmt(pr)} |"
        )

    if result.get("initial_dan") is not None:
        row("the geometric model's DAN (0 s)", result["initial_dan"])
    rows = []
    i300 = t.index(min(t, key=lambda v: abs(v - 300.0))) if t else None  # the paper's 300 s (or the nearest)
    last = len(t) - 1
    if t and "paper" in c:
        names = [n for n in c if c[n]["label"] == "paper" and n != "kernel_peer"]
        # chosen on the validation motion, so the test motion's row is not a selection on it
        best = max(names, key=lambda n: c[n].get("val_balanced@own", c[n]["balanced@t"])[i300] or 0.0)
        rows += [
            (f"ours, paper rule, {t[i300]:g} s", "paper", i300),
            (f"ours, paper rule, {t[last]:g} s", "paper", last),
            (f"ours, best option ({best}), {t[i300]:g} s", best, i300),
            (f"ours, best option ({best}), {t[last]:g} s", best, last),
        ]
    if t and "kernel_peer" in c:
        rows += [
            (f"kernel peer ({c['kernel_peer']['chosen']}; @ f > 0), {t[i300]:g} s", "kernel_peer", i300),
            (f"kernel peer, {t[last]:g} s", "kernel_peer", last),
        ]
    for label, n, i in rows:
        row(label, c[n], i)
    for what, name in (("input `l`", "per_arm/l/paper/64x64"), ("input `l+f` [ours]", "per_arm/l+f/paper/64x64")):
        if name in ceil:
            row(f"ceiling: offline per arm, {what} (64-64, {cfg['train_seconds']:g} s)", ceil[name])
    if ceil:
        lines += [
            "",
            "Ceilings by input and label (offline per arm unless named; best threshold chosen on the validation motion):",
            "",
            "| model | ROC-AUC | PR-AUC | agreement @0.1 | balanced @0.1 | agreement @best | balanced @best "
            "| onset recall @best | danger frac. |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for n, r in ceil.items():
            lab = n.split("/")[2]
            lines.append(
                f"| {n} | {_fmt(r['roc_auc'])} | {_fmt(r['pr_auc'])} | {_fmt(r['agreement@0.1'])} | "
                f"{_fmt(r['balanced_accuracy@0.1'])} | {_fmt(r.get('agreement@best'))} | "
                f"{_fmt(r.get('balanced_accuracy@best'))} | {_fmt(r.get('onset_recall@best'))} | "
                f"{_fmt(result['baseline_test'][lab]['danger_fraction'])} |"
            )
    causes = result.get("causes")
    if causes:
        tail = result.get("tail_share", {}).get("overall")
        lines += [
            "",
            "Danger episodes of the test motion by cause (the l-only 64-64 ceiling; onset = the episode's first "
            "step flagged)"
            + (
                f"; {100 * tail:.0f} % of the paper's positive labels lie where no tension is above `f_thre` any more:"
                if tail is not None
                else ":"
            ),
            "",
            "| cause | episodes | onset caught @0.1 | onset caught @best | steps caught @0.1 |",
            "|---|---:|---:|---:|---:|",
        ]
        for n, r in causes.items():
            lines.append(
                f"| {n} | {r['episodes']} | {_fmt(r['onset_recall@0.1'])} | {_fmt(r['onset_recall@best'])} | "
                f"{_fmt(r['step_recall@0.1'])} |"
            )
    if t and c:
        lines += [
            "",
            "Online learning curves (test motion; balanced accuracy at the learner's threshold / ROC-AUC):",
            "",
            "| learner | label | " + " | ".join(f"{x:g} s" for x in t) + " |",
            "|---|---|" + "---:|" * len(t),
        ]
        for n, r in c.items():
            lines.append(
                f"| {n} | {r['label']} | "
                + " | ".join(f"{_fmt(b)} / {_fmt(a)}" for b, a in zip(r["balanced@t"], r["roc_auc"]))
                + " |"
            )
    return "\n".join(lines) + "\n"


def build_parser() -> argparse.ArgumentParser:
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--arms", type=cli.count(2), default=256, help="randomized arms (>= 2: the fleet prior needs others)"
    )
    p.add_argument(
        "--segments", type=cli.count(3, 1000), default=7, help="motions per arm: training..., validation, test"
    )
    p.add_argument("--segment-seconds", type=cli.seconds, default=300.0, help="robot time of each motion [s]")
    p.add_argument("--seed", type=cli.integer(0), default=0)
    p.add_argument("--f-thre", type=cli.positive(1e5), default=SafetyParams().f_thre, help="[N]")
    p.add_argument(
        "--horizon", type=cli.count(1, 10**5), default=25, help="steps of the 'within' label (25 x 8 ms = 0.2 s)"
    )
    p.add_argument(
        "--stride",
        type=cli.count(1, 10**5),
        default=5,
        help="offline fits use every stride-th step of the training part",
    )
    p.add_argument(
        "--pool-stride", type=cli.count(1, 10**5), default=4, help="the pooled fit thins its rows by this much more"
    )
    p.add_argument(
        "--prior-stride",
        type=cli.count(1, 10**5),
        default=25,
        help="the fleet prior uses every this-th step of the other arms",
    )
    p.add_argument("--epochs", type=cli.count(1, 10**5), default=30, help="offline fit epochs")
    p.add_argument("--batch", type=cli.count(1, 10**6), default=256, help="offline fit batch size")
    p.add_argument("--window", type=cli.count(1, 10**6), default=256, help="replay: steps scored per iteration")
    p.add_argument(
        "--kernel-gamma",
        type=cli.positive(1e6),
        nargs="+",
        default=[1.0, 10.0, 100.0],
        help="kernel peer RBF widths tried [1 / normalised unit^2]",
    )
    p.add_argument("--chunk", type=cli.count(1, 10**6), default=250, help="control steps per compiled call")
    p.add_argument("--quick", action="store_true", help="CPU check: 6 arms, 7 x 20 s, 8 epochs")
    p.add_argument(
        "--phases",
        type=cli.choice("all", "ceilings", "online", "peer", "learners"),
        default="all",
        help="after recording: the offline ceilings, the online DAN learners, the kernel peer, both learners "
        "(online and peer), or all",
    )
    p.add_argument(
        "--only",
        type=cli.choice(*DAN_LEARNERS),
        nargs="+",
        default=None,
        metavar="LEARNER",
        help="online phase: run only these DAN learners (names as in the results; default: all of "
        "DAN_LEARNERS), e.g. new options beside a run of record, merged into it with --merge",
    )
    p.add_argument(
        "--merge",
        type=cli.json_file(),
        nargs="+",
        default=None,
        metavar="JSON",
        help="no run: merge learnability.json files of one recording (e.g. --phases ceilings, online and "
        "peer run one by one) into OUT",
    )
    p.add_argument(
        "--recording",
        type=cli.out_file(),
        default=None,
        metavar="NPZ",
        help="streams file: read if it exists (recorded with the same arms, motions and seed), else "
        "recorded and written there, so --phases ceilings and online can run one after the other on one recording",
    )
    p.add_argument("--out", type=cli.out_dir(), default="out/learnability", help="output folder")
    p.add_argument("--no-progress", action="store_true")
    return p


RECORDING_KEYS = ("arms", "segments", "segment_seconds", "seed", "f_thre")


def load_or_record(p, args, record_fn):
    """The streams from ``--recording`` when it holds this config's, else recorded (impure: file I/O).

    A recording of another config is an error, never replaced: the file is the user's.
    """
    want = {k: getattr(args, k) for k in RECORDING_KEYS}
    path = None if args.recording is None else Path(args.recording)
    if path is not None and path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                have = json.loads(str(z["config"]))
                rec = {k: z[k] for k in z.files if k != "config"}
        except (OSError, ValueError, KeyError) as e:
            p.error(f"--recording: cannot read {path}: {e}")
        if have != want:
            p.error(f"--recording: {path} holds {have}, not this run's {want}")
        print(f"streams read from {path}", flush=True)
        return rec, True
    rec = record_fn()
    if path is not None:
        tmp = path.with_name(path.name + ".part.npz")
        np.savez(tmp, config=np.asarray(json.dumps(want)), **rec)
        tmp.replace(path)  # whole or absent, never half a file under the name
    return rec, False


def parse_args(argv=None):
    """Flags checked and the motion fitted to whole chunks, before anything is built."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.quick:
        args.arms, args.segment_seconds, args.epochs = 6, 20.0, 8
    n = args.segment_seconds / CONTROL_DT
    if abs(n - round(n)) > 1e-6 or round(n) % args.chunk:
        p.error(
            f"--segment-seconds {args.segment_seconds:g} is not whole chunks of --chunk {args.chunk} steps "
            f"of {CONTROL_DT * 1e3:g} ms"
        )
    if args.only is not None and args.phases not in ("all", "online", "learners"):
        p.error(f"--only picks online DAN learners: not with --phases {args.phases}")
    if args.merge is None and args.horizon > n:
        p.error(f"--horizon {args.horizon} is longer than one motion ({round(n)} steps)")
    return args


def main(argv=None):
    args = parse_args(argv)
    p = build_parser()  # for the usage errors found while merging
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.merge:
        return merge(p, args.merge, out)

    import mujoco

    from sims import arm as arm_lib
    from sims import randomize as rnd

    facts = runner.environment(mujoco=mujoco.__version__)
    arm = arm_lib.make_arm()
    dt = arm.plant.dt
    assert abs(dt - CONTROL_DT) < 1e-12, dt
    print(
        f"device {facts['device']}: {args.arms} arms x {args.segments} motions x {args.segment_seconds:g} s", flush=True
    )
    models, axes = rnd.randomize(arm.nominal, jax.random.split(jax.random.key(args.seed), args.arms))
    key = jax.random.key(args.seed + 1000)
    t0 = time.perf_counter()
    dan0, _ = jax.jit(lambda k: pretrain.pretrain(k, arm.geometric))(key)
    timing = {"pretrain_s": time.perf_counter() - t0}

    t0 = time.perf_counter()
    rec, was_read = load_or_record(p, args, lambda: record(args, arm, models, axes, dan0))
    timing["read_recording_s" if was_read else "record_s"] = time.perf_counter() - t0
    print(
        f"streams {rec['l'].shape[0]} x {rec['l'].shape[1]} x {rec['l'].shape[2]} steps "
        f"({time.perf_counter() - t0:.0f} s)",
        flush=True,
    )
    labels, over = derived_labels(rec, args.f_thre, args.horizon)
    S = args.segments
    result = {
        "config": {
            **vars(args),
            "train_seconds": (S - 2) * args.segment_seconds,
            "stream_seconds": (S - 1) * args.segment_seconds,
        },
        "baseline_test": {lab: baseline(labels[lab][:, S - 1]) for lab in LABELS},
        "tail_share": tail_share(labels, over),
        "nonfinite_or_fault_steps": int((~rec["valid"]).sum()),
        **facts,
    }
    # the initial (geometric) DAN, before any learning
    p0 = predict_arms(
        jax.tree.map(lambda a: np.broadcast_to(a, (args.arms,) + a.shape), dan0), rec["l"][:, S - 1], DANConfig()
    )
    result["initial_dan"] = score(p0, labels["paper"][:, S - 1])

    if args.phases in ("all", "ceilings"):
        t0 = time.perf_counter()
        result["ceilings"], result["causes"] = ceilings(args, rec, labels, over, jax.random.key(args.seed + 2))
        timing["ceilings_s"] = time.perf_counter() - t0
        _write(out, result, timing)
    if args.phases in ("all", "online", "peer", "learners"):
        which = {"all": ("dan", "peer"), "learners": ("dan", "peer"), "online": ("dan",), "peer": ("peer",)}[
            args.phases
        ]

        def partial(curves, rtiming, times):  # impure: a timed-out run keeps its finished learners
            _write(out, {**result, "online": curves, "online_times_s": times, "replay_timing": rtiming}, timing)

        t0 = time.perf_counter()
        curves, peer, rtiming, times = online_curves(
            args, rec, labels, dan0, arm, jax.random.key(args.seed + 3), which=which, on_group=partial
        )
        timing["online_s" if "dan" in which else "peer_s"] = time.perf_counter() - t0
        result.update(online=curves, online_times_s=times, replay_timing=rtiming)
        if peer:
            result["kernel_grid"] = peer
    result["timing"] = timing
    _write(out, result, timing)
    (out / "learnability.md").write_text(table(result))
    if "ceilings" in result and "online" in result:
        print(table(result))
    print(f"wrote {out / 'learnability.json'}")


def merge(p, paths, out):
    """One result from the files of one recording (same config but --phases, same streams)."""
    parts = []
    for path in paths:
        try:
            parts.append(json.loads(Path(path).read_text()))
        except (OSError, ValueError) as e:
            p.error(f"--merge: cannot read {path}: {e}")
    ignored = ("phases", "out", "merge", "no_progress", "recording", "only")

    def phase(r):  # a phase run for some learners only says how many (learners_by_phase names them)
        only = r["config"].get("only")
        return r["config"]["phases"] + (f"[{len(only)} learners]" if only else "")

    def same(r):
        return {k: v for k, v in r["config"].items() if k not in ignored}

    if any(same(r) != same(parts[0]) for r in parts[1:]):
        p.error("--merge: the files come from runs of different configs")
    result, runs, commands, learners = {}, {}, {}, {}
    for r in parts:
        # a part that is itself a merge keeps its phases' names, devices, dates, commands and learners
        inner = r.get("commands_by_phase")
        learners.update(r.get("learners_by_phase", {}))
        if r["config"].get("only"):
            learners[phase(r)] = list(r["config"]["only"])
        prefix = "" if inner else f"{phase(r)}/"
        timing = {**result.get("timing", {}), **{prefix + k: v for k, v in r.get("timing", {}).items()}}
        own = (r.get("device", "?"), r.get("date", "")[:10])
        if "devices_by_phase" in r:
            runs.update({ph: (d["device"], d["date"]) for ph, d in r["devices_by_phase"].items()})
        else:
            runs.update({ph: own for ph in inner or [phase(r)]})
        commands.update(inner or {phase(r): r.get("command", "?")})
        merged = {k: {**result.get(k, {}), **r[k]} for k in ("online", "replay_timing") if k in r}
        result.update(r)
        result.update(merged, timing=timing)
    if "ceilings" not in result and "online" not in result:
        p.error("--merge: need the ceilings or the online learners")
    # phases recorded on different machines: each one's device and date stay named (the same
    # config is recorded again there, so its streams agree only to floating-point order)
    result.pop("devices_by_phase", None)
    if len(set(runs.values())) > 1:
        result["device"] = "; ".join(f"{d} ({ph}, {day})" for ph, (d, day) in runs.items())
        result["devices_by_phase"] = {ph: {"device": d, "date": day} for ph, (d, day) in runs.items()}
    result["commands_by_phase"] = commands
    result.pop("learners_by_phase", None)
    if learners:
        result["learners_by_phase"] = learners
    result["config"]["phases"] = "all" if "ceilings" in result and "online" in result else result["config"]["phases"]
    result["config"]["only"] = None  # the parts' learners are named in learners_by_phase
    _write(out, result, result["timing"])
    (out / "learnability.md").write_text(table(result))
    print(table(result))
    print(f"wrote {out / 'learnability.json'}")


def _write(out, result, timing):
    write_json(out / "learnability.json", {**result, "timing": timing})


if __name__ == "__main__":
    main()
