"""Prediction quality: the paper's agreement rate and the numbers it hides.

The paper scores DAN by how often ``p_pred > 0.1`` agrees with the measured label
(Sec. IV-B, 72 % after 300 s). When danger is rare, the never-danger predictor
agrees almost always, so we report balanced accuracy, precision and recall too,
and the same numbers for that baseline.

All functions reduce over the last axis, so a (arms, T) array gives per-arm scores;
``mask`` drops steps (e.g. warm-up) from the counts.

Example::

    >>> import jax.numpy as jnp
    >>> from dan_jax import metrics
    >>> s = metrics.scores(jnp.array([0.9, 0.05, 0.2, 0.0]), jnp.array([1.0, 0.0, 0.0, 0.0]))
    >>> float(s.agreement), float(s.recall)
    (0.75, 1.0)
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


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


def never_danger(label, mask=None) -> Scores:
    """Scores of the predictor that always says "safe" (the trivial baseline)."""
    return scores(jnp.zeros(jnp.shape(label)), label, mask)
