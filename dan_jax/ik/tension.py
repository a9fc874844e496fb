"""Each muscle's tension at a posture, learned from the postures an arm has executed [ours].

A robot that executes a posture and reads its tension sensors learns more than a
label: which muscles pulled too hard, and by how much. :func:`fit` is a ridge
regression of each muscle's peak hold tension ``t`` [N] on posture features ``x``
(e.g. the posture's muscle lengths [mm] and joint angles), over the rows an arm has
executed (``mask``)::

    t_hat(x) = b + W^T (x - mu),
    (W, b) = argmin_{W, b}  sum_r mask_r |t_r - b - W^T (x_r - mu)|^2 + ridge |W|_F^2

with ``mu`` the masked mean of the rows' features (the intercept ``b`` is not
penalised, so with few rows the model falls back to the arm's mean tension).
:func:`corrected` evaluates it at candidate postures and adds the residual
``t_s - t_hat(x_s)`` of the nearest executed posture ``s`` of the same target: the
arm-wide model says how tension changes across postures, the target's own execution
says where this target sits. :func:`score` turns a predicted tension into a danger
rank, ``max_i t_hat_i / f_thre`` (1: the safety threshold).

Rows whose tension is not finite (an execution that diverged) are left out of the fit
and are never a nearest posture: a NaN reading cannot poison the prediction.

Pure functions: ``jax.vmap`` over arms (and over targets for :func:`corrected`).
``examples/prioritized_ik.py --tension-judge`` ranks the multistart tries with it.

Example::

    >>> import jax.numpy as jnp
    >>> from dan_jax.ik import tension
    >>> x = jnp.array([[0.0], [1.0], [2.0], [3.0]])              # one feature [mm]
    >>> t = 10.0 + 5.0 * x                                         # one muscle [N]
    >>> model = tension.fit(x, t, jnp.ones(4, bool), ridge=0.0)
    >>> round(float(tension.predict(model, jnp.array([4.0]))[0]), 3)
    30.0
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

Array = jax.Array


class TensionModel(NamedTuple):
    """A linear model of each muscle's tension: ``t_hat(x) = bias + (x - mean) @ coef``."""

    mean: Array  # (q,) masked mean of the fitted rows' features
    coef: Array  # (q, m) [N per feature unit]
    bias: Array  # (m,) [N]


def _finite_rows(tension: Array, mask: Array) -> Array:
    return mask & jnp.all(jnp.isfinite(tension), axis=-1)


def fit(x: Array, tension: Array, mask: Array, ridge: float = 100.0) -> TensionModel:
    """Ridge regression of ``tension`` (N, m) [N] on features ``x`` (N, q) over ``mask`` (N,).

    ``ridge`` [feature unit^2, per row]: the penalty on ``coef``; the intercept is free.
    With no usable row the model predicts 0 N everywhere.
    """
    x = jnp.asarray(x, jnp.float32)
    tension = jnp.asarray(tension, jnp.float32)
    if x.ndim != 2 or tension.ndim != 2 or x.shape[0] != tension.shape[0]:
        raise ValueError(f"x must be (N, q) and tension (N, m), got {x.shape} and {tension.shape}")
    if jnp.shape(mask) != x.shape[:1]:
        raise ValueError(f"mask must be ({x.shape[0]},), got {jnp.shape(mask)}")
    w = _finite_rows(tension, jnp.asarray(mask, bool)).astype(jnp.float32)
    t = jnp.where(w[:, None] > 0, tension, 0.0)
    n = jnp.maximum(w.sum(), 1.0)
    mean = (w[:, None] * x).sum(0) / n
    xc = (x - mean) * w[:, None]
    bias = (w[:, None] * t).sum(0) / n
    q = x.shape[1]
    # a tiny floor keeps the system solvable with ridge = 0 and rank-deficient rows
    gram = xc.T @ xc + (jnp.asarray(ridge, jnp.float32) + 1e-6) * jnp.eye(q)
    coef = jnp.linalg.solve(gram, xc.T @ (t - bias))
    return TensionModel(mean=mean, coef=coef, bias=bias)


def predict(model: TensionModel, x: Array) -> Array:
    """Each muscle's predicted tension (..., m) [N] at features ``x`` (..., q)."""
    return model.bias + (jnp.asarray(x, jnp.float32) - model.mean) @ model.coef


def corrected(model: TensionModel, x: Array, x_seen: Array, t_seen: Array, mask: Array) -> Array:
    """``predict`` at ``x`` (K, q) plus the residual of the nearest executed posture.

    ``x_seen`` (R, q), ``t_seen`` (R, m) [N], ``mask`` (R,): the postures of the same
    target executed so far and their tensions. Without a usable one, the plain prediction.
    Returns (K, m) [N].
    """
    ok = _finite_rows(t_seen, jnp.asarray(mask, bool))
    res = jnp.where(ok[:, None], t_seen - predict(model, x_seen), 0.0)  # (R, m)
    d = jnp.linalg.norm(x[:, None, :] - x_seen[None, :, :], axis=-1)  # (K, R)
    near = jnp.argmin(jnp.where(ok[None, :], d, jnp.inf), axis=-1)
    return predict(model, x) + jnp.where(ok.any(), res[near], 0.0)


def score(t_hat: Array, f_thre: float) -> Array:
    """Danger rank of predicted tensions (..., m) [N]: ``max_i t_hat_i / f_thre`` (lower is safer)."""
    return jnp.max(t_hat, axis=-1) / f_thre
