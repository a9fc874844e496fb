"""Priority levels as linear rows ``lower <= A dtheta <= upper`` (:class:`LinearTask`)
and their builders, plus the two kinds of level-2 rows that the IK linearises at the
current angles: keep ``d`` [rad] from each avoidance posture, and keep the DAN's danger
below ``p_target`` in logit space; also the shape check every module of the package uses.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from dan_jax.ik.params import static

Array = jax.Array


@struct.dataclass
class LinearTask:
    """One priority level: rows ``lower <= A @ dtheta <= upper`` where ``mask``.

    ``kind`` (static) tells which sides exist, so the level's QP carries only the
    rows it needs: ``"eq"`` (``A dtheta = lower = upper``), ``"lower"``,
    ``"upper"`` or ``"range"`` (both sides; a row with ``lower == upper`` is then an
    equality and ``-inf``/``+inf`` drops a side, decided from the data). Masked-out
    rows are ignored (fixed shapes for variable row counts). Build one with
    :func:`equality_task` or :func:`inequality_task`.
    """

    A: Array  # (m, n)
    lower: Array  # (m,)
    upper: Array  # (m,)
    mask: Array  # (m,) bool
    kind: str = static("range")


def _row_mask(mask, m):
    return jnp.ones(m, bool) if mask is None else jnp.asarray(mask, bool)


def equality_task(A: Array, b: Array, mask: Array | None = None) -> LinearTask:
    """Rows ``A @ dtheta = b``; ``A`` (m, n), ``b`` (m,)."""
    A = jnp.atleast_2d(jnp.asarray(A))
    b = jnp.asarray(b, A.dtype)
    _check_shape("equality_task b", b, (A.shape[0],))
    return LinearTask(A, b, b, _row_mask(mask, A.shape[0]), "eq")


def inequality_task(
    A: Array, upper: Array | None = None, lower: Array | None = None, mask: Array | None = None
) -> LinearTask:
    """Rows ``lower <= A @ dtheta <= upper`` (a side left None is unbounded)."""
    if upper is None and lower is None:
        raise ValueError("inequality_task: give upper, lower or both")
    A = jnp.atleast_2d(jnp.asarray(A))
    m = A.shape[0]
    up = jnp.full(m, jnp.inf, A.dtype) if upper is None else jnp.broadcast_to(jnp.asarray(upper, A.dtype), (m,))
    lo = jnp.full(m, -jnp.inf, A.dtype) if lower is None else jnp.broadcast_to(jnp.asarray(lower, A.dtype), (m,))
    kind = "range" if (upper is not None and lower is not None) else ("upper" if lower is None else "lower")
    return LinearTask(A, lo, up, _row_mask(mask, m), kind)


def stack_tasks(*tasks: LinearTask) -> LinearTask:
    """Concatenate the rows of several tasks into one level."""
    kinds = {t.kind for t in tasks}
    kind = kinds.pop() if len(kinds) == 1 else "range"
    cat = lambda f: jnp.concatenate([getattr(t, f) for t in tasks])  # noqa: E731
    return LinearTask(cat("A"), cat("lower"), cat("upper"), cat("mask"), kind)


def _check_shape(name: str, x, shape: tuple) -> None:
    got = tuple(jnp.shape(x))
    if got != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {got}")


def _avoid_rows(theta, J, avoid, avoid_mask, d):
    """Level-2 posture rows ``n_i . dtheta >= d - |theta - theta_a,i|``."""
    delta = theta[None, :] - avoid
    dist = jnp.sqrt(jnp.sum(delta**2, axis=-1))
    # At theta == theta_a the direction is undefined: push along the part of a fixed
    # direction that level 1 leaves free, (I - J^+ J) u, so the row is achievable.
    n = theta.shape[0]
    u = jnp.where(jnp.arange(n) % 2 == 0, 1.0, -1.0).astype(theta.dtype) / jnp.sqrt(n)
    JJt = J @ J.T + 1e-6 * jnp.eye(J.shape[0], dtype=J.dtype)
    free = u - J.T @ jnp.linalg.solve(JJt, J @ u)
    free_n = jnp.sqrt(jnp.sum(free**2))
    fallback = jnp.where(free_n > 1e-3, free / jnp.maximum(free_n, 1e-3), u)
    tiny = 1e-6
    nvec = jnp.where(dist[:, None] > tiny, delta / jnp.maximum(dist, tiny)[:, None], fallback[None, :])
    return inequality_task(nvec, lower=d - dist, mask=avoid_mask), dist


def _logit(p):
    return jnp.log(p) - jnp.log1p(-p)


def _logit_row(logit_theta: Callable, theta, p_target):
    """Level-2 danger row ``z + grad z . dtheta <= logit p_target`` with ``z = logit p``.

    Written as the lower-bound row ``-grad z . dtheta >= z - logit p_target`` so it
    stacks with the posture rows into one one-sided level. A saturated sigmoid
    (``p`` rounds to 0 or 1) has no usable gradient: the row is then inert.
    """
    z, gz = jax.value_and_grad(lambda q: jnp.reshape(logit_theta(q), ()))(theta)
    ok = jnp.isfinite(z) & jnp.all(jnp.isfinite(gz))
    gz = jnp.where(ok, gz, 0.0)
    rhs = jnp.where(ok, z - _logit(p_target), 0.0)
    return inequality_task(-gz[None, :], lower=rhs)
