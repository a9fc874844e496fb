"""The paper's experiments as reusable host-side functions (impure: they drive compiled rollouts).

* :func:`learn` — online learning with snapshots of every arm's DAN at chosen times
  (the paper: 0/100/200/300 s);
* :func:`evaluate` — run fixed networks on *other* random motions and score them
  (agreement of ``p_pred > 0.1`` with the label, balanced accuracy, ...);
  :func:`evaluate_snapshots` does it for several snapshots in one batch;
* :func:`summarize` — mean and spread over arms, JSON-ready.

Per-step records are reduced on the host chunk by chunk (:class:`Tally`), so memory
stays bounded however long the run; the full per-step record of the first arm is
kept for timelines.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import loop, metrics, runner


class Tally(NamedTuple):
    """Per-arm sums over steps (NumPy, on the host)."""

    steps: np.ndarray
    danger: np.ndarray
    tp: np.ndarray
    fp: np.ndarray
    tn: np.ndarray
    fn: np.ndarray
    added: np.ndarray
    updated: np.ndarray
    modified: np.ndarray
    episodes: np.ndarray  # rising edges of the label
    peak_tension: np.ndarray  # [N]
    nonfinite_steps: np.ndarray
    mod_dist_safe: np.ndarray  # [mm] sum of ||l_target - l_ref|| on unmodified steps
    mod_dist_mod: np.ndarray  # [mm] sum on modified steps
    mod_dist_max: np.ndarray  # [mm]
    hist_pos: np.ndarray  # (arms, bins) dangerous steps per p_pred bin (metrics.histogram)
    hist_neg: np.ndarray  # (arms, bins) safe steps per p_pred bin

    @staticmethod
    def zeros(n_arms: int, n_bins: int = 1024) -> "Tally":
        z = np.zeros(n_arms)
        h = np.zeros((n_arms, n_bins))
        return Tally(*([z.copy() for _ in range(len(Tally._fields) - 2)]), h.copy(), h.copy())

    def add(self, rec, prev_label: np.ndarray) -> tuple["Tally", np.ndarray]:
        label = np.asarray(rec.label) > 0.5
        c = metrics.counts(rec.p_pred, rec.label)
        prev = np.concatenate([prev_label[:, None], label[:, :-1]], axis=1)
        mod = np.asarray(rec.modified)
        dist = np.nan_to_num(np.asarray(rec.mod_dist))
        h_pos, h_neg = metrics.histogram(rec.p_pred, rec.label, n_bins=self.hist_pos.shape[-1])
        new = Tally(
            steps=self.steps + label.shape[1],
            danger=self.danger + label.sum(1),
            tp=self.tp + np.asarray(c.tp),
            fp=self.fp + np.asarray(c.fp),
            tn=self.tn + np.asarray(c.tn),
            fn=self.fn + np.asarray(c.fn),
            added=self.added + np.asarray(rec.added).sum(1),
            updated=self.updated + np.asarray(rec.updated).sum(1),
            modified=self.modified + mod.sum(1),
            episodes=self.episodes + (label & ~prev).sum(1),
            peak_tension=np.maximum(self.peak_tension, np.nan_to_num(np.asarray(rec.tension_max), nan=np.inf).max(1)),
            nonfinite_steps=self.nonfinite_steps + (~np.asarray(rec.finite)).sum(1),
            mod_dist_safe=self.mod_dist_safe + (dist * ~mod).sum(1),
            mod_dist_mod=self.mod_dist_mod + (dist * mod).sum(1),
            mod_dist_max=np.maximum(self.mod_dist_max, dist.max(1)),
            hist_pos=self.hist_pos + np.asarray(h_pos),
            hist_neg=self.hist_neg + np.asarray(h_neg),
        )
        return new, label[:, -1]

    def scores(self) -> metrics.Scores:
        return metrics.from_counts(metrics.Counts(tp=self.tp, fp=self.fp, tn=self.tn, fn=self.fn))

    def roc_auc(self) -> np.ndarray:
        """Per-arm ROC-AUC of ``p_pred`` (from the binned counts; NaN where a class is absent)."""
        return np.asarray(metrics.auc_from_histogram(self.hist_pos, self.hist_neg))

    def pr_auc(self) -> np.ndarray:
        """Per-arm average precision of ``p_pred`` (NaN where no step was dangerous)."""
        return np.asarray(metrics.ap_from_histogram(self.hist_pos, self.hist_neg))


class Tallier:
    """A ``reduce`` for :func:`dan_jax.runner.run` that accumulates a :class:`Tally`
    and keeps the first ``keep_arms`` arms' full records."""

    def __init__(self, n_arms: int, keep_arms: int = 1):
        self.tally = Tally.zeros(n_arms)
        self.prev = np.zeros(n_arms, bool)
        self.keep_arms = keep_arms
        self.kept = []

    def __call__(self, rec):
        rec = runner.to_host(rec)
        self.tally, self.prev = self.tally.add(rec, self.prev)
        if self.keep_arms:
            self.kept.append(jax.tree.map(lambda x: x[: self.keep_arms], rec))
        return None

    def timeline(self):
        return runner.concat(self.kept) if self.kept else None


def learn(
    fn, state, model, params, seconds: float, snapshot_times, dt: float, chunk: int, checkpoint_dir=None, progress=True
):
    """Online learning; returns ``(state, snapshots, tally, timeline)``.

    ``snapshots[t]`` holds every arm's DAN variables after ``t`` seconds (host
    copies). Snapshot times must fall on chunk boundaries.
    """
    n_total = int(round(seconds / dt))
    marks = sorted({int(round(t / dt)) for t in snapshot_times})
    for m in marks:
        if m % chunk or m > n_total:
            raise ValueError(f"snapshot at step {m} is not a multiple of chunk={chunk} within {n_total} steps")
    n_arms = jax.tree.leaves(state.t)[0].shape[0]
    tallier = Tallier(n_arms)
    snapshots = {}
    done = 0
    for m in marks + [n_total]:
        if m > done:
            sub = None if checkpoint_dir is None else f"{checkpoint_dir}/until_{m}"
            state, _ = runner.run(
                fn,
                state,
                model,
                params,
                m - done,
                chunk=chunk,
                reduce=tallier,
                checkpoint_dir=sub,
                progress=progress,
                desc=f"learn {done * dt:.0f}-{m * dt:.0f} s",
            )
            done = m
        if m in marks:
            snapshots[m * dt] = runner.to_host(state.learner.variables)
    return state, snapshots, tallier.tally, tallier.timeline()


def evaluate(fn, state0, model, params, variables, seconds: float, dt: float, chunk: int, progress=True):
    """Run fixed ``variables`` (per arm) from ``state0``; returns ``(tally, timeline)``."""
    n = int(round(seconds / dt))
    state = loop.set_variables(state0, jax.tree.map(jnp.asarray, variables))
    n_arms = jax.tree.leaves(state.t)[0].shape[0]
    tallier = Tallier(n_arms)
    runner.run(fn, state, model, params, n, chunk=chunk, reduce=tallier, progress=progress, desc="evaluate")
    return tallier.tally, tallier.timeline()


def _tile(tree, k: int, axes=0):
    """``k`` copies stacked along the arm axis of the leaves whose ``axes`` entry is 0."""
    return loop.map_arm_leaves(lambda x: jnp.concatenate([x] * k), tree, axes)


state_axes = loop.state_axes


def tile_state(state, k: int):
    """``k`` copies of a batched loop state along the arm axis (arm ``i`` of copy ``j`` is
    arm ``j * N + i``); shared leaves (`state_axes`) are kept once."""
    return _tile(state, k, state_axes(state))


def _slice_tally(tally: Tally, sl: slice) -> Tally:
    return Tally(*(np.asarray(f)[sl] for f in tally))


def evaluate_snapshots(
    fn, state0, model, params, snapshots: dict, seconds: float, dt: float, chunk: int, model_axes=0, progress=True
) -> dict:
    """Evaluate every snapshot in **one** batch; returns ``{t: tally}``.

    The ``K`` snapshots of ``N`` arms run as ``K * N`` arms of one program (arm ``i`` of
    snapshot ``j`` is arm ``j * N + i``, with arm ``i``'s model and start state), so the
    evaluation costs one compile and fills an accelerator that ``N`` arms leave idle.
    Results equal :func:`evaluate` per snapshot (same keys, same models).
    """
    ts = list(snapshots)
    k = len(ts)
    if k == 0:
        return {}
    n_arms = jax.tree.leaves(state0.t)[0].shape[0]
    state = tile_state(state0, k)
    variables = jax.tree.map(lambda *v: jnp.concatenate([jnp.asarray(x) for x in v]), *[snapshots[t] for t in ts])
    state = loop.set_variables(state, variables)
    tiled_model = _tile(model, k, model_axes)
    tallier = Tallier(n_arms * k, keep_arms=0)
    runner.run(
        fn,
        state,
        tiled_model,
        params,
        int(round(seconds / dt)),
        chunk=chunk,
        reduce=tallier,
        progress=progress,
        desc=f"evaluate {k} snapshots",
    )
    return {t: _slice_tally(tallier.tally, slice(j * n_arms, (j + 1) * n_arms)) for j, t in enumerate(ts)}


def spread(x) -> dict:
    """Mean and spread over arms, ignoring NaN (e.g. precision of an arm that never alarmed)."""
    x = np.asarray(x, np.float64)
    ok = x[np.isfinite(x)]
    if ok.size == 0:
        return {"mean": None, "median": None, "p10": None, "p90": None, "min": None, "max": None, "n": 0}
    q = np.percentile(ok, [10, 50, 90])
    return {
        "mean": float(ok.mean()),
        "median": float(q[1]),
        "p10": float(q[0]),
        "p90": float(q[2]),
        "min": float(ok.min()),
        "max": float(ok.max()),
        "n": int(ok.size),
    }


def masked_mean(x, mask) -> np.ndarray:
    """Per row (arm), the mean of ``x`` over the last axis where ``mask``; NaN for a row with
    no such step. Values outside the mask are ignored, NaN ones too."""
    x, mask = np.asarray(x), np.asarray(mask, bool)
    n = mask.sum(-1)
    total = np.where(mask, x, 0.0).sum(-1)
    return np.where(n > 0, total / np.maximum(n, 1), np.nan)


def summarize(tally: Tally, seconds: float) -> dict[str, Any]:
    """Per-arm scores reduced to mean/spread, plus the never-danger baseline."""
    s = tally.scores()
    base = metrics.from_counts(
        metrics.Counts(tp=0 * tally.tp, fp=0 * tally.fp, tn=tally.tn + tally.fp, fn=tally.fn + tally.tp)
    )
    return {
        "agreement": spread(s.agreement),
        "balanced_accuracy": spread(s.balanced_accuracy),
        "precision": spread(s.precision),
        "recall": spread(s.recall),
        "roc_auc": spread(tally.roc_auc()),
        "pr_auc": spread(tally.pr_auc()),
        "predicted_fraction": spread(s.predicted_fraction),
        "danger_fraction": spread(tally.danger / np.maximum(tally.steps, 1)),
        "episodes_per_300s": spread(tally.episodes * 300.0 / seconds),
        "peak_tension": spread(tally.peak_tension),
        "nonfinite_steps": int(tally.nonfinite_steps.sum()),
        "never_danger": {"agreement": spread(base.agreement), "balanced_accuracy": spread(base.balanced_accuracy)},
    }


def learning_metrics(learn_tally: Tally, seconds: float) -> dict[str, Any]:
    """The learning run's keys of ``metrics.json`` (known before any evaluation)."""
    learn = summarize(learn_tally, seconds)
    return {
        "danger_fraction": learn["danger_fraction"],
        "episodes_per_300s": learn["episodes_per_300s"],
        "data_kept": spread(learn_tally.added),
        "updates": spread(learn_tally.updated),
        "peak_tension": learn["peak_tension"],
        "nonfinite_steps": learn["nonfinite_steps"],
    }


def online_learning_metrics(results: dict, learn_tally: Tally, seconds: float) -> dict[str, Any]:
    """The keys of the online-learning experiment's ``metrics.json``.

    Args:
      results: ``{snapshot_time [s]: summarize(eval_tally)}``.
      learn_tally: the tally of the learning run.
      seconds: length of the learning run [s].
    """
    key = lambda t: f"{t:g}"  # noqa: E731
    per = lambda name: {key(t): r[name] for t, r in results.items()}  # noqa: E731
    return {
        "agreement": per("agreement"),
        "balanced_accuracy": per("balanced_accuracy"),
        "precision": per("precision"),
        "recall": per("recall"),
        "roc_auc": per("roc_auc"),
        "pr_auc": per("pr_auc"),
        "never_danger": per("never_danger"),
        "eval_danger_fraction": per("danger_fraction"),
        **learning_metrics(learn_tally, seconds),
    }


def record(fn, state, model, params, seconds: float, dt: float, chunk: int, select, progress=True) -> dict:
    """Run ``fn`` and keep, per step, what ``select(records) -> {name: (arms, T, ...)}`` picks.

    ``select`` runs on the device (jitted) before the copy to the host, so only the
    fields asked for cross; the chunks are joined on the time axis. For streams a
    replay or an offline fit will read (:mod:`dan_jax.replay`, :func:`dan_jax.pretrain.fit`).
    """
    pick = jax.jit(select)
    _, kept = runner.run(
        fn,
        state,
        model,
        params,
        int(round(seconds / dt)),
        chunk=chunk,
        reduce=lambda rec: runner.to_host(pick(rec)),
        progress=progress,
        desc="record",
    )
    return runner.concat(kept)


def fleet_folds(n_arms: int, n_folds: int = 2) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(prior_arms, eval_arms)]``: disjoint folds of arm indices [ours].

    Every arm is evaluated in exactly one fold, with a fleet prior trained only on the
    arms of the *other* folds, so no arm's own motion (learning or evaluation) is in
    the prior it starts from.
    """
    if not (isinstance(n_folds, int) and 2 <= n_folds <= n_arms):
        raise ValueError(f"n_folds must be an int in [2, n_arms={n_arms}], got {n_folds!r}")
    fold = np.arange(n_arms) % n_folds
    return [(np.flatnonzero(fold != k), np.flatnonzero(fold == k)) for k in range(n_folds)]


def stream_rows(x, p, arms, segments, stride: int = 1):
    """Rows ``(x, p)`` of the chosen arms and segments, every ``stride``-th step, labelled only.

    ``x``: (A, S, T, m), ``p``: (A, S, T) with NaN where no label was given. Returns
    ``(rows_x (N, m), rows_p (N,))`` as NumPy.
    """
    x, p = np.asarray(x), np.asarray(p)
    if x.ndim != 4 or p.shape != x.shape[:3]:
        raise ValueError(f"x must be (arms, segments, T, m) and p (arms, segments, T), got {x.shape}, {p.shape}")
    sub_x = x[np.asarray(arms)][:, np.asarray(segments), ::stride]
    sub_p = p[np.asarray(arms)][:, np.asarray(segments), ::stride]
    ok = np.isfinite(sub_p)
    return sub_x[ok], sub_p[ok]
