"""One strictly prioritized linear step, :func:`solve_hierarchy`: Kanoun's cascade of
QPs over the levels, highest first, with the frozen equality rows eliminated by an SVD
null-space projector and what remains solved by :func:`dan_jax.qp.solve_qp` (the
formulation is in the :mod:`dan_jax.ik` docstring).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp

from dan_jax import qp
from dan_jax.ik.tasks import LinearTask, _check_shape

Array = jax.Array


class HierarchyInfo(NamedTuple):
    residuals: tuple  # per level (m_k,): signed violation w_k* of each row (0 = satisfied)
    steps: Array  # (L, n) the step after levels 1..k (the last row is the returned dx)
    qp_primal_residual: Array  # () worst interior-point primal residual over levels


def _null_projector(E: Array, rank_tol) -> Array:
    """Orthogonal projector onto null(E), E (M, n); sigma < rank_tol counts as null."""
    n = E.shape[1]
    _, sv, vt = jnp.linalg.svd(E, full_matrices=False)
    keep = (sv > rank_tol).astype(E.dtype)
    return jnp.eye(n, dtype=E.dtype) - (vt.T * keep) @ vt


def solve_hierarchy(
    tasks: Sequence[LinearTask],
    dx_lower: Array,
    dx_upper: Array,
    *,
    damping=1e-4,
    rank_tol=1e-5,
    qp_iterations: int = 20,
) -> tuple[Array, HierarchyInfo]:
    """One strictly prioritized linear step (Kanoun's cascade of QPs).

    Args:
      tasks: levels, highest priority first; each a :class:`LinearTask` with ``n``
        columns (row counts may differ).
      dx_lower, dx_upper: (n,) hard bounds on the step, kept at every level; must
        contain 0 (the step "stay" is always feasible).
      damping: ridge ``1/2 damping |dx - dx_{k-1}|^2`` per level.
      rank_tol: singular value below which a frozen equality direction is free.
      qp_iterations: interior-point iterations per level (static).

    Returns:
      ``(dx, info)``: the step (n,), within the bounds, and each level's residuals.

    Example::

        >>> import jax.numpy as jnp
        >>> from dan_jax import ik
        >>> t1 = ik.equality_task(jnp.array([[1.0, 1.0]]), jnp.array([1.0]))   # x0 + x1 = 1
        >>> t2 = ik.inequality_task(jnp.array([[1.0, 0.0]]), lower=0.8)         # x0 >= 0.8
        >>> dx, info = ik.solve_hierarchy([t1, t2], jnp.full(2, -2.0), jnp.full(2, 2.0))
        >>> [round(float(v), 3) for v in dx]
        [0.8, 0.2]
    """
    dx_lower = jnp.asarray(dx_lower)
    if dx_lower.ndim != 1:
        raise ValueError(f"solve_hierarchy dx_lower: expected shape (n,), got {dx_lower.shape}")
    n = dx_lower.shape[0]
    dtype = jnp.result_type(dx_lower, jnp.float32)
    _check_shape("solve_hierarchy dx_upper", dx_upper, (n,))
    for k, t in enumerate(tasks):
        m = jnp.shape(t.A)[0]
        _check_shape(f"solve_hierarchy tasks[{k}].A", t.A, (m, n))
        for f in ("lower", "upper", "mask"):
            _check_shape(f"solve_hierarchy tasks[{k}].{f}", getattr(t, f), (m,))
        if t.kind not in ("eq", "lower", "upper", "range"):
            raise ValueError(f"solve_hierarchy tasks[{k}].kind: unknown {t.kind!r}")
    lo_b = jnp.asarray(dx_lower, dtype)
    hi_b = jnp.asarray(dx_upper, dtype)
    eye_n = jnp.eye(n, dtype=dtype)

    x = jnp.zeros(n, dtype)
    N = eye_n
    eq_rows: list[Array] = []  # frozen equality rows (masked to zero), for the projector
    G_prev = jnp.zeros((0, n), dtype)  # frozen inequality rows, in dx: G_prev dx <= h_prev
    h_prev = jnp.zeros((0,), dtype)
    residuals, steps = [], []
    worst_rp = jnp.zeros((), dtype)

    for k, t in enumerate(tasks):
        A = jnp.asarray(t.A, dtype)
        lo = jnp.asarray(t.lower, dtype)
        up = jnp.asarray(t.upper, dtype)
        mask = jnp.asarray(t.mask, bool)
        m = A.shape[0]
        if t.kind == "eq":
            is_eq = mask
        elif t.kind == "range":
            is_eq = mask & (lo == up) & jnp.isfinite(lo)
        else:
            is_eq = jnp.zeros(m, bool)
        is_in = mask & ~is_eq
        sides = {"eq": (), "lower": ("lo",), "upper": ("up",), "range": ("up", "lo")}[t.kind]
        has = {"up": is_in & jnp.isfinite(up), "lo": is_in & jnp.isfinite(lo)}
        m_w = m if sides else 0  # slack variables only where there are inequality rows

        # Variables v = (z, w); dx = x + N z. Equality rows go in the objective; an
        # inequality row r gets a slack w_r with lower <= A dx - w <= upper.
        Ax = A @ x
        AN = A @ N
        AeN = jnp.where(is_eq[:, None], AN, 0.0)
        r = jnp.where(is_eq, lo - Ax, 0.0)
        Hz = AeN.T @ AeN + damping * eye_n
        H = jnp.zeros((n + m_w, n + m_w), dtype).at[:n, :n].set(Hz)
        H = H.at[n:, n:].set(jnp.eye(m_w, dtype=dtype))
        g = jnp.concatenate([-AeN.T @ r, jnp.zeros(m_w, dtype)])
        pad = lambda M: jnp.concatenate([M, jnp.zeros((M.shape[0], m_w), dtype)], 1)  # noqa: E731
        Gs, hs, ons = [], [], []
        eye_w = jnp.eye(m_w, dtype=dtype)
        if "up" in sides:  # A(x + Nz) - w <= up
            Gs.append(jnp.concatenate([AN, -eye_w], 1))
            hs.append(up - Ax)
            ons.append(has["up"])
        if "lo" in sides:  # -(A(x + Nz) - w) <= -lo
            Gs.append(jnp.concatenate([-AN, eye_w], 1))
            hs.append(Ax - lo)
            ons.append(has["lo"])
        Gs += [pad(N), pad(-N), pad(G_prev @ N)]
        hs += [hi_b - x, x - lo_b, h_prev - G_prev @ x]
        ons.append(jnp.ones(2 * n + G_prev.shape[0], bool))
        G, h, on = jnp.concatenate(Gs), jnp.concatenate(hs), jnp.concatenate(ons)
        # Ignored rows become 0 <= 1; this also removes the inf bounds of absent sides.
        G = jnp.where(on[:, None], G, 0.0)
        h = jnp.where(on, h, 1.0)
        # Start at "no further move", with slacks that make the own rows feasible.
        w0 = jnp.where(is_in, Ax - jnp.clip(Ax, lo, up), 0.0)[:m_w]
        v0 = jnp.concatenate([jnp.zeros(n, dtype), w0])
        sol = qp.solve_qp(H, g, G, h, v0, iterations=qp_iterations)
        worst_rp = jnp.maximum(worst_rp, sol.primal_residual)

        x = x + N @ sol.x[:n]
        Ax = A @ x
        # The optimal slack, recomputed from dx so the frozen rows hold exactly here.
        w = jnp.where(is_in, Ax - jnp.clip(Ax, lo, up), jnp.where(is_eq, Ax - lo, 0.0))
        residuals.append(w)
        steps.append(jnp.clip(x, lo_b, hi_b))
        if k == len(tasks) - 1:
            break  # nothing below to freeze for
        # Freeze this level for the ones below: equalities through the projector,
        # inequalities as rows shifted by their optimal slack.
        for side in sides:
            sign = 1.0 if side == "up" else -1.0
            bound = up + w if side == "up" else -(lo + w)
            G_prev = jnp.concatenate([G_prev, jnp.where(has[side][:, None], sign * A, 0.0)])
            h_prev = jnp.concatenate([h_prev, jnp.where(has[side], bound, 1.0)])
        if t.kind in ("eq", "range"):
            eq_rows.append(jnp.where(is_eq[:, None], A, 0.0))
            N = _null_projector(jnp.concatenate(eq_rows), rank_tol)

    # Interior-point round-off must not cross a hard bound: steps are clipped.
    steps = jnp.stack(steps) if steps else jnp.zeros((0, n), dtype)
    x = steps[-1] if len(tasks) else jnp.zeros(n, dtype)
    return x, HierarchyInfo(tuple(residuals), steps, worst_rp)
