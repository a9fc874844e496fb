"""Prediction quality: the paper's agreement rate and the numbers it hides.

The paper scores DAN by how often ``p_pred > 0.1`` agrees with the measured label
(Sec. IV-B, 72 % after 300 s). When danger is rare, the never-danger predictor
agrees almost always, so we report balanced accuracy, precision and recall too,
and the same numbers for that baseline. A threshold hides how well the scores rank
danger at all, so :func:`roc_auc` and :func:`pr_auc` (average precision) score the
ranking itself; :func:`histogram` with :func:`auc_from_histogram` /
:func:`ap_from_histogram` give both for streams too long to keep (per-chunk counts
that add up).

All functions reduce over the last axis, so a (arms, T) array gives per-arm scores;
``mask`` drops steps (e.g. warm-up) from the counts.

Example::

    >>> import jax.numpy as jnp
    >>> from dan_jax import metrics
    >>> s = metrics.scores(jnp.array([0.9, 0.05, 0.2, 0.0]), jnp.array([1.0, 0.0, 0.0, 0.0]))
    >>> float(s.agreement), float(s.recall)
    (0.75, 1.0)
    >>> float(metrics.roc_auc(jnp.array([0.9, 0.05, 0.2, 0.0]), jnp.array([1.0, 0.0, 0.0, 0.0])))
    1.0
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Counts(NamedTuple):
    tp: jax.Array
    fp: jax.Array
    tn: jax.Array
    fn: jax.Array


class Scores(NamedTuple):
    agreement: jax.Array  # (TP + TN) / N, the paper's number
    balanced_accuracy: jax.Array  # (TPR + TNR) / 2; a class absent counts as 1
    precision: jax.Array  # TP / (TP + FP); nan if nothing predicted dangerous
    recall: jax.Array  # TP / (TP + FN); nan if no danger occurred
    danger_fraction: jax.Array  # fraction of steps labelled dangerous
    predicted_fraction: jax.Array  # fraction of steps predicted dangerous


def counts(p_pred, label, mask=None, threshold: float = 0.1) -> Counts:
    """Confusion counts of ``p_pred > threshold`` against ``label > 0.5``.

    ``p_pred``, ``label`` and ``mask`` must have one shape (no silent broadcast);
    a NaN prediction counts as "safe", a NaN label as "not dangerous".
    """
    shapes = {"p_pred": jnp.shape(p_pred), "label": jnp.shape(label)}
    if mask is not None:
        shapes["mask"] = jnp.shape(mask)
    if len(set(shapes.values())) > 1:
        raise ValueError(f"p_pred, label (and mask) must have the same shape, got {shapes}")
    pred = jnp.asarray(p_pred) > threshold
    true = jnp.asarray(label) > 0.5
    w = jnp.ones(pred.shape, jnp.float32) if mask is None else jnp.asarray(mask, jnp.float32)
    s = lambda x: jnp.sum(x.astype(jnp.float32) * w, axis=-1)  # noqa: E731
    return Counts(tp=s(pred & true), fp=s(pred & ~true), tn=s(~pred & ~true), fn=s(~pred & true))


def from_counts(c: Counts) -> Scores:
    n = c.tp + c.fp + c.tn + c.fn
    pos, neg = c.tp + c.fn, c.tn + c.fp
    div = lambda a, b: jnp.where(b > 0, a / jnp.where(b > 0, b, 1.0), jnp.nan)  # noqa: E731
    tpr = jnp.where(pos > 0, div(c.tp, pos), 1.0)
    tnr = jnp.where(neg > 0, div(c.tn, neg), 1.0)
    return Scores(
        agreement=div(c.tp + c.tn, n),
        balanced_accuracy=0.5 * (tpr + tnr),
        precision=div(c.tp, c.tp + c.fp),
        recall=div(c.tp, pos),
        danger_fraction=div(pos, n),
        predicted_fraction=div(c.tp + c.fp, n),
    )


def scores(p_pred, label, mask=None, threshold: float = 0.1) -> Scores:
    """All scores of a predictor, reduced over the last axis."""
    return from_counts(counts(p_pred, label, mask, threshold))


def best_threshold(p_pred, label, thresholds, mask=None) -> jax.Array:
    """The threshold of ``thresholds`` whose ``p_pred > threshold`` has the best balanced
    accuracy against ``label`` over the last axis (one per leading index; ties: the lowest).

    Choose it on held-out data (another motion), never on the data it is scored on.

    >>> import jax.numpy as jnp
    >>> p = jnp.array([[0.05, 0.2, 0.4, 0.9], [0.3, 0.2, 0.02, 0.03]])
    >>> y = jnp.array([[0.0, 0.0, 1.0, 1.0], [1.0, 1.0, 0.0, 0.0]])
    >>> best_threshold(p, y, jnp.array([0.125, 0.25, 0.5])).tolist()
    [0.25, 0.125]
    """
    t = jnp.asarray(thresholds, jnp.float32)
    if t.ndim != 1 or t.shape[0] == 0:
        raise ValueError(f"thresholds must be a non-empty 1-D grid, got shape {t.shape}")
    ba = jax.vmap(lambda th: scores(p_pred, label, mask, th).balanced_accuracy)(t)  # (K, ...)
    return t[jnp.argmax(jnp.nan_to_num(ba, nan=-1.0), axis=0)]


def never_danger(label, mask=None) -> Scores:
    """Scores of the predictor that always says "safe" (the trivial baseline)."""
    return scores(jnp.zeros(jnp.shape(label)), label, mask)


def _prepare(score, label, mask):
    shapes = {"score": jnp.shape(score), "label": jnp.shape(label)}
    if mask is not None:
        shapes["mask"] = jnp.shape(mask)
    if len(set(shapes.values())) > 1:
        raise ValueError(f"score, label (and mask) must have the same shape, got {shapes}")
    s = jnp.asarray(score, jnp.float32)
    s = jnp.where(jnp.isnan(s), -jnp.inf, s)  # a NaN prediction ranks as the safest, as in counts()
    y = jnp.asarray(label) > 0.5  # NaN label: not dangerous
    w = jnp.ones(s.shape, jnp.float32) if mask is None else jnp.asarray(mask, jnp.float32)
    return s, y, w


def _last_axis(fn):
    def reduced(s, y, w):
        if s.ndim == 0:
            raise ValueError("roc_auc / pr_auc need at least one axis of steps")
        lead = s.shape[:-1]
        out = jax.vmap(fn)(s.reshape(-1, s.shape[-1]), y.reshape(-1, s.shape[-1]), w.reshape(-1, s.shape[-1]))
        return out.reshape(lead)

    return reduced


@_last_axis
def _roc_auc_1d(s, y, w):
    order = jnp.argsort(s)
    ss = s[order]
    neg_cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum((w * ~y)[order])])
    below = neg_cum[jnp.searchsorted(ss, s, side="left")]
    upto = neg_cum[jnp.searchsorted(ss, s, side="right")]
    pos_w = w * y
    n_pos, n_neg = jnp.sum(pos_w), jnp.sum(w * ~y)
    u = jnp.sum(pos_w * (below + 0.5 * (upto - below)))
    return jnp.where((n_pos > 0) & (n_neg > 0), u / jnp.maximum(n_pos * n_neg, 1.0), jnp.nan)


@_last_axis
def _pr_auc_1d(s, y, w):
    order = jnp.argsort(-s)
    ss = -s[order]  # ascending in -score: the highest scores first
    pos_w = w * y
    tp_cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(pos_w[order])])
    all_cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(w[order])])
    k = jnp.searchsorted(ss, -s, side="right")  # steps scored >= this one: its threshold's predicted set
    precision = tp_cum[k] / jnp.maximum(all_cum[k], 1e-30)
    n_pos = jnp.sum(pos_w)
    return jnp.where(n_pos > 0, jnp.sum(pos_w * precision) / jnp.maximum(n_pos, 1.0), jnp.nan)


def roc_auc(score, label, mask=None) -> jax.Array:
    """Area under the ROC curve of ``score`` for ``label > 0.5``, reduced over the last axis.

    The probability that a dangerous step scores above a safe one, ties counting
    half (the Mann-Whitney U statistic over ``P * N`` pairs): 0.5 is a guess, 1 a
    perfect ranking, whatever the threshold. NaN where a class is absent (among
    the steps ``mask`` keeps); a NaN score ranks lowest.
    """
    return _roc_auc_1d(*_prepare(score, label, mask))


def pr_auc(score, label, mask=None) -> jax.Array:
    """Average precision (area under the precision-recall curve), over the last axis.

    ``AP = sum_n (R_n - R_{n-1}) P_n`` over the distinct thresholds from the highest
    score down (tied scores form one threshold), i.e. the mean, over dangerous steps,
    of the precision of the predicted set that first includes them. A random ranking
    scores the danger fraction, so read it beside :attr:`Scores.danger_fraction`.
    NaN if no step is dangerous.
    """
    return _pr_auc_1d(*_prepare(score, label, mask))


#: Default histogram bin edges: 1024 bins of the logit of ``p`` over [-16, 16] (beyond
#: that float32 sigmoid outputs are 0 or 1 to a few ulps).
LOGIT_EDGES = 16.0


def histogram(p, label, mask=None, n_bins: int = 1024) -> tuple[jax.Array, jax.Array]:
    """Per-bin counts ``(dangerous, safe)`` of predictions ``p`` in [0, 1], over the last axis.

    Bins are uniform in ``logit(p)`` over [-16, 16] (the end bins take the rest), so
    probabilities near 0 and 1 stay apart. Counts of successive chunks add up; feed
    their sums to :func:`auc_from_histogram` / :func:`ap_from_histogram`, which equal
    :func:`roc_auc` / :func:`pr_auc` up to ties within a bin. A NaN ``p`` goes to the
    lowest bin.
    """
    s, y, w = _prepare(p, label, mask)
    z = jnp.log(s) - jnp.log1p(-s)  # logit; -inf for 0 and NaN (mapped to -inf), +inf for 1
    b = jnp.clip(jnp.floor((z + LOGIT_EDGES) / (2 * LOGIT_EDGES) * n_bins), 0, n_bins - 1).astype(jnp.int32)
    b = jnp.where(jnp.isnan(z), 0, b)
    lead = b.shape[:-1]
    rows = int(np.prod(lead)) if lead else 1
    flat = (jnp.arange(rows)[:, None] * n_bins + b.reshape(rows, -1)).ravel()  # scatter-add: no (T, bins) one-hot

    def count(weight):
        return jnp.zeros(rows * n_bins, jnp.float32).at[flat].add(weight.ravel()).reshape(lead + (n_bins,))

    return count(w * y), count(w * ~y)


def auc_from_histogram(pos, neg) -> jax.Array:
    """ROC-AUC from :func:`histogram` counts (ties within a bin count half)."""
    pos, neg = jnp.asarray(pos, jnp.float32), jnp.asarray(neg, jnp.float32)
    below = jnp.cumsum(neg, axis=-1) - neg
    n_pos, n_neg = jnp.sum(pos, -1), jnp.sum(neg, -1)
    u = jnp.sum(pos * (below + 0.5 * neg), axis=-1)
    return jnp.where((n_pos > 0) & (n_neg > 0), u / jnp.maximum(n_pos * n_neg, 1.0), jnp.nan)


def ap_from_histogram(pos, neg) -> jax.Array:
    """Average precision from :func:`histogram` counts (one threshold per bin)."""
    pos, neg = jnp.asarray(pos, jnp.float32), jnp.asarray(neg, jnp.float32)
    tp = jnp.flip(jnp.cumsum(jnp.flip(pos, -1), -1), -1)  # dangerous steps in this bin or above
    allc = tp + jnp.flip(jnp.cumsum(jnp.flip(neg, -1), -1), -1)
    precision = tp / jnp.maximum(allc, 1e-30)
    n_pos = jnp.sum(pos, -1)
    return jnp.where(n_pos > 0, jnp.sum(pos * precision, -1) / jnp.maximum(n_pos, 1.0), jnp.nan)
