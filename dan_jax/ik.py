"""Prioritized inverse kinematics that avoids postures the DAN predicts dangerous.

Paper Sec. III-E (second half) and SPEC item 7, after Kanoun, Lamiraux & Wieber,
"Kinematic control of redundant manipulators: generalizing the task-priority
framework to inequality tasks" (IEEE T-RO 2011; ICRA 2009).

The hierarchy
-------------
Every Gauss-Newton iteration linearises the tasks around the current angles
``theta`` [rad] and solves for a step ``dtheta`` [rad] with a strict priority:

* hard (every level):  ``lower <= theta + dtheta <= upper`` and
  ``|dtheta_j| <= radius <= max_step`` (the trust region of the loop below);
* level 1:  ``J dtheta = x_ref - fk(theta)``  (``J = dfk/dtheta``, task units, m);
  with ``level1="box"`` [ours] the inequality ``|x_ref - fk(theta) - J dtheta|_i <= s``
  per task axis, ``s = target_slack / sqrt(k)`` (so the hand ends within
  ``target_slack`` [m] of ``x_ref``, Euclidean): the lower levels may use what that
  slack frees (on an arm whose hand lies on the forearm axis, the elbow flexion);
* level 2, ``level2="posture"`` (the paper): for every stored avoidance posture
  ``theta_a,i`` (fixed capacity ``K`` + mask), ``|theta - theta_a,i| > d`` linearised as
  ``n_i . (theta + dtheta - theta_a,i) >= d`` with ``n_i = (theta - theta_a,i) / |.|``,
  i.e. ``n_i . dtheta >= d - |theta - theta_a,i|``;
* level 2, ``level2="gradient"`` [ours]: additionally the DAN's danger itself through
  the differentiable chain ``theta -> l(theta, f_target) -> p``, linearised in logit
  space (a sigmoid is nearly linear there):
  ``logit p + grad(logit p) . dtheta <= logit p_target``.

A level is any stack of rows ``lower <= A dtheta <= upper`` (:class:`LinearTask`):
``lower == upper`` is an equality, ``-inf``/``+inf`` a missing side, so equality and
inequality tasks mix at any level. Level ``k`` solves (Kanoun's cascade)::

    min_{dtheta, w}  1/2 |w|^2 + 1/2 damping |dtheta - dtheta_{k-1}|^2
    s.t.  lower_k <= A_k dtheta - w <= upper_k                (own rows, slack w)
          lower_j + w_j* <= A_j dtheta <= upper_j + w_j*, j<k  (higher levels, frozen)
          hard bounds

where ``w_j*`` is level ``j``'s optimal slack (its signed violation). Since ``w*`` is
unique, this is exactly "a lower level never degrades a higher one". Frozen
*equality* rows are eliminated rather than passed to the QP: ``dtheta =
dtheta_{k-1} + N z`` with ``N`` the orthogonal projector onto their null space
(SVD; singular values below ``rank_tol`` count as null, which only lets a lower
level move a higher one along directions it barely sees). What remains is an
inequality-only QP in ``(z, w)``, solved by :func:`dan_jax.qp.solve_qp`.

The Gauss-Newton loop (:func:`solve`)
------------------------------------
A ``lax.while_loop`` of at most ``iterations`` linearised hierarchical steps with a
trust region ``max_step`` [rad] (a hard bound at every level). Each step gets a
second-order correction (one damped Newton step that puts the end effector back
where the linear model predicted), then is accepted only if the nonlinear level-1
error does not grow (beyond ``tolerance / 2`` of drift once the target is reached),
which is strict priority for the nonlinear problem. If the full step is refused,
level 1's own step is tried before the trust region halves, so lower levels can
never stall level 1. It stops when an accepted step moves less than ``step_tol``
or the region shrinks below it. Joint limits are clipped exactly after every step.
An unreachable target therefore ends at a (local) least-squares posture within
the limits, with ``Status.LEVEL1_INFEASIBLE``.

Why our own QP (``dan_jax.qp``) and not a package
-------------------------------------------------
The problems are tiny (5-30 variables, a few dozen rows) and must nest inside the
Gauss-Newton loop inside the DAN re-solve loop, under ``vmap`` over targets and
arms. A fixed-iteration dense primal-dual interior point is ~100 lines, has no
data-dependent control flow, takes masked rows as ``0 <= 1`` and never returns NaN
(refused steps keep the last iterate). ``qpax`` (PyPI, 0.1.x) is the same method
family (primal-dual IPM, jit/vmap-able) plus implicit differentiation we do not
need; its KKT reduction follows cvxopt, whose documented condition is a full-row-
rank equality matrix, which frozen priority levels violate as soon as a Jacobian is
singular or two levels share a direction (we did not test qpax on such stacks; we
remove equalities with an SVD null-space projector instead, and the IPM then sees
inequalities only). Getting float32 right also needed choices a generic solver
does not make for us (augmented KKT with LU, no absolute stopping test, see
:mod:`dan_jax.qp`). So the dependency would not remove the parts that are hard
here. An active-set method, the other candidate, has a data-dependent number of
iterations (bad under vmap). ``qp.solve_qp`` is public if you want it.

The DAN loop (:func:`solve_avoiding`)
-------------------------------------
solve -> ``l = geometric.muscle_length(theta, f_target)`` [mm] -> ``p = danger_fn(l)``;
if ``p > p_threshold`` (0.1) add ``theta`` to the avoidance set and re-solve from the
same ``theta0``; stop when safe or after ``max_tries`` solves. Everything has fixed
shapes (``lax.while_loop`` over tries; avoidance set of capacity ``max_tries``).

The paper's avoidance row says only "be ``d`` away from there", not in which
direction the danger falls, so with a small null space a re-solve can land on
another dangerous posture (seen on a planar 3-link arm). ``level2="gradient"``
pushes down the predicted danger itself and usually needs no re-solve; pass the
DAN's logit (``logit_fn``) so that saturated predictions keep a gradient.
``retry_starts`` [ours] starts each re-solve elsewhere instead, so it may reach
another branch of the target's solutions: on the randomized arms of
``examples/prioritized_ik.py`` a safe reaching posture existed for most dangerous
first solutions, but seldom within the local reach of the avoidance rows.

Units: angles [rad], positions in the task's units ([m] for ``fk``), lengths [mm].

Example (a planar 3-link arm; the DAN stand-in calls the first solution dangerous)::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import ik
    >>> from dan_jax.plant import GeometricModel
    >>> def fk(q):                                   # theta [rad] -> x [m]
    ...     a = jnp.cumsum(q)
    ...     return jnp.array([jnp.sum(0.3 * jnp.cos(a)), jnp.sum(0.3 * jnp.sin(a)), 0.0])
    >>> lo, hi = jnp.full(3, -2.5), jnp.full(3, 2.5)
    >>> geo = GeometricModel(lo, hi, lambda q, f: 100.0 + 10.0 * q, 3, 3, fk)  # l [mm]
    >>> q0, x_ref, f = jnp.array([0.2, 0.6, 0.3]), jnp.array([0.6, 0.3, 0.0]), jnp.full(3, 10.0)
    >>> theta1, info1 = ik.solve(q0, x_ref, fk, lo, hi, jnp.zeros((1, 3)), jnp.zeros(1, bool))
    >>> int(info1.status) == ik.Status.CONVERGED, bool(info1.ee_error < 1e-3)
    (True, True)
    >>> l1 = geo.muscle_length(theta1, f)
    >>> danger = lambda l: jax.nn.sigmoid(4.0 * (1.0 - jnp.linalg.norm(l - l1)))  # within ~1 mm of l1
    >>> theta, info = ik.solve_avoiding(q0, x_ref, geo, danger, f, ik.IKParams())
    >>> int(info.status) == ik.AvoidStatus.SAFE, int(info.n_resolves), bool(info.ee_error < 1e-3)
    (True, 1, True)
    >>> bool(info.p_history[0] > 0.9), bool(info.p_history[1] < 0.1)   # dangerous, then safe
    (True, True)
"""

from __future__ import annotations

import enum
from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dan_jax import qp
from dan_jax.plant import GeometricModel

Array = jax.Array

__all__ = [
    "AvoidInfo",
    "AvoidStatus",
    "HierarchyInfo",
    "IKInfo",
    "IKParams",
    "LinearTask",
    "Status",
    "equality_task",
    "inequality_task",
    "solve",
    "solve_avoiding",
    "solve_hierarchy",
    "stack_tasks",
]

static = lambda default: struct.field(pytree_node=False, default=default)  # noqa: E731


# --------------------------------------------------------------------------- params


@struct.dataclass
class IKParams:
    """Hyperparameters of the prioritized IK (traced leaves unless marked static).

    Attributes:
      tolerance: [m] level-1 error at which the target counts as reached (status).
      damping: ridge on every level's step, ``1/2 damping |dtheta|^2`` [m^2/rad^2];
        the Levenberg-Marquardt damping of level 1 and the tie-breaker below.
      max_step: [rad] trust region per Gauss-Newton step (hard, every level).
      d: [rad] distance to keep from each avoidance posture (paper: 0.2).
      p_threshold: danger above which a posture is stored and re-solved (paper: 0.1).
      p_target: ``level2="gradient"`` only: the linearised danger bound, below
        ``p_threshold`` for margin [ours].
      avoid_tol: [rad] slack when judging ``|theta - theta_a| >= d`` satisfied.
      step_tol: [rad] Gauss-Newton stops once ``max |dtheta|`` is below this.
      rank_tol: singular value [task units / rad] below which a frozen equality
        direction counts as null (free for lower levels).
      iterations: static, maximum Gauss-Newton iterations per solve.
      qp_iterations: static, interior-point iterations per level QP.
      max_tries: static, solves in :func:`solve_avoiding` (1 + re-solves); also the
        avoidance-set capacity.
      level2: static, ``"posture"`` (the paper) or ``"gradient"`` (posture rows plus
        the linearised DAN danger) [ours].
      level1: static, ``"exact"`` (the paper: reach ``x_ref``) or ``"box"`` [ours]:
        reach within ``target_slack`` of it, so lower levels get that freedom.
      target_slack: [m] ``level1="box"`` only (``>= 0``): reached means inside the box
        of half-width ``target_slack / sqrt(k)`` per axis around ``x_ref`` (so within
        ``target_slack`` of it, Euclidean), up to ``tolerance`` [m] outside the box.
    """

    tolerance: float = 1e-3
    damping: float = 1e-4
    max_step: float = 0.2
    d: float = 0.2
    p_threshold: float = 0.1
    p_target: float = 0.05
    avoid_tol: float = 1e-3
    step_tol: float = 1e-4
    rank_tol: float = 1e-5
    iterations: int = static(100)
    qp_iterations: int = static(20)
    max_tries: int = static(4)
    level2: str = static("posture")
    target_slack: float = 0.0
    level1: str = static("exact")

    def __post_init__(self):
        for name in ("iterations", "qp_iterations", "max_tries"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise ValueError(f"IKParams.{name} must be an int >= 1, got {v!r}")
        if self.level2 not in ("posture", "gradient"):
            raise ValueError(f"IKParams.level2 must be 'posture' or 'gradient', got {self.level2!r}")
        if self.level1 not in ("exact", "box"):
            raise ValueError(f"IKParams.level1 must be 'exact' or 'box', got {self.level1!r}")
        if not isinstance(self.target_slack, jax.core.Tracer):
            try:
                slack = np.asarray(self.target_slack, np.float64)
            except (TypeError, ValueError):
                slack = None  # sentinels placed by jax tree utilities
            if slack is not None:
                if not (np.all(np.isfinite(slack)) and np.all(slack >= 0)):
                    raise ValueError(f"IKParams.target_slack must be a finite [m] >= 0, got {self.target_slack!r}")
                if self.level1 == "exact" and np.any(slack != 0):
                    raise ValueError("IKParams.target_slack > 0 needs level1='box' (exact reaching ignores it)")
        for name in ("tolerance", "damping", "max_step", "d", "step_tol", "rank_tol", "avoid_tol"):
            v = getattr(self, name)
            if not isinstance(v, jax.core.Tracer):
                try:
                    a = np.asarray(v, np.float64)
                except (TypeError, ValueError):
                    continue  # e.g. sentinels placed by jax tree utilities
                if not (np.all(np.isfinite(a)) and np.all(a > 0)):
                    raise ValueError(f"IKParams.{name} must be > 0, got {v!r}")


class Status(enum.IntEnum):
    """Outcome of :func:`solve` (an int32 scalar in :class:`IKInfo`)."""

    CONVERGED = 0  # level 1 within tolerance, every level-2 row satisfied
    LEVEL2_INFEASIBLE = 1  # level 1 within tolerance; some level-2 row violated (best effort)
    LEVEL1_INFEASIBLE = 2  # target not reached: the best (least-squares) level-1 posture


class AvoidStatus(enum.IntEnum):
    """Outcome of :func:`solve_avoiding` (an int32 scalar in :class:`AvoidInfo`)."""

    SAFE = 0  # target reached and p_pred <= p_threshold
    UNSAFE = 1  # target reached but every one of max_tries solutions predicted dangerous
    LEVEL1_INFEASIBLE = 2  # target not reached (returned the best level-1 posture found)


# --------------------------------------------------------------------------- tasks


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


# --------------------------------------------------------------------------- hierarchy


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


# --------------------------------------------------------------------------- IK solve


class IKInfo(NamedTuple):
    status: Array  # () int32, a :class:`Status`
    ee_error: Array  # () [task units, m] |x_ref - fk(theta)|
    avoid_margin: Array  # () [rad] min_i |theta - theta_a,i| - d over stored postures (inf if none)
    iterations: Array  # () int32 Gauss-Newton iterations run
    level_residuals: tuple  # per level, the last linearised step's signed row violations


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


def solve(
    theta0: Array,
    x_ref: Array,
    fk: Callable[[Array], Array],
    lower: Array,
    upper: Array,
    avoid: Array,
    avoid_mask: Array,
    params: IKParams = IKParams(),
    danger: Callable[[Array], Array] | None = None,
    danger_logit: Callable[[Array], Array] | None = None,
) -> tuple[Array, IKInfo]:
    """Prioritized IK: reach ``x_ref``, then keep away from the avoidance postures.

    Args:
      theta0: (n,) [rad] initial angles (clipped into the limits first).
      x_ref: (k,) target of ``fk`` [m].
      fk: ``theta (n,) -> x (k,)``, differentiable (``jax.jacfwd`` gives ``J``).
      lower, upper: (n,) [rad] joint limits, hard at every level.
      avoid: (K, n) [rad] avoidance postures; ``avoid_mask`` (K,) bool says which
        are stored (K may be 0).
      params: :class:`IKParams`.
      danger: ``theta (n,) -> p ()`` in [0, 1]; ``level2="gradient"`` needs it or
        ``danger_logit``.
      danger_logit: optional ``theta (n,) -> logit p ()``; preferred by the gradient
        variant because a float32 sigmoid saturates (p rounds to 1) beyond logit ~17.

    Returns:
      ``(theta, info)``: ``theta`` within ``[lower, upper]``, never NaN for finite
      inputs; ``info.status`` a :class:`Status`. An unreachable target returns the
      best least-squares posture with ``Status.LEVEL1_INFEASIBLE``.

    Jit/vmap: close over ``fk``/``danger`` (callables are static), e.g.
    ``jax.jit(jax.vmap(lambda x: ik.solve(q0, x, fk, lo, hi, A, M, params)))``.
    """
    theta0 = jnp.asarray(theta0)
    if theta0.ndim != 1:
        raise ValueError(f"solve theta0: expected shape (n,), got {theta0.shape}")
    n = theta0.shape[0]
    dtype = jnp.result_type(theta0, jnp.float32)
    _check_shape("solve lower", lower, (n,))
    _check_shape("solve upper", upper, (n,))
    x_ref = jnp.asarray(x_ref, dtype)
    out = jax.eval_shape(fk, jax.ShapeDtypeStruct((n,), dtype))
    if len(out.shape) != 1:
        raise ValueError(f"solve fk: must return a vector (k,), got shape {out.shape}")
    _check_shape("solve x_ref (must match fk(theta))", x_ref, out.shape)
    avoid = jnp.asarray(avoid, dtype)
    if avoid.ndim != 2 or avoid.shape[1] != n:
        raise ValueError(f"solve avoid: expected shape (K, {n}), got {avoid.shape}")
    _check_shape("solve avoid_mask", avoid_mask, (avoid.shape[0],))
    if params.level2 == "gradient" and danger is None and danger_logit is None:
        raise ValueError("solve: params.level2='gradient' needs danger(theta) -> p or danger_logit")
    if danger_logit is None and danger is not None:
        danger_logit = lambda q: _logit(jnp.reshape(danger(q), ()))  # noqa: E731
    if danger is None and danger_logit is not None:
        danger = lambda q: jax.nn.sigmoid(jnp.reshape(danger_logit(q), ()))  # noqa: E731
    avoid_mask = jnp.asarray(avoid_mask, bool)
    lower = jnp.asarray(lower, dtype)
    upper = jnp.asarray(upper, dtype)
    # fk and its Jacobian from one trace (half the program of calling both).
    fk_jac = jax.jacfwd(lambda q: (fk(q), fk(q)), has_aux=True)

    def kin(theta):
        J, x = fk_jac(theta)
        return jnp.asarray(x, dtype), jnp.asarray(J, dtype)

    norm = lambda v: jnp.sqrt(jnp.sum(v**2))  # noqa: E731
    # level1="box": half-width per task axis of a box inside the target_slack ball
    half = jnp.asarray(params.target_slack, dtype) / jnp.sqrt(jnp.asarray(x_ref.shape[0], dtype))

    def level1_violation(x):
        """[m] how far fk(theta) = x is from counting as reached (the level-1 error)."""
        if params.level1 == "exact":
            return norm(x_ref - x)
        return norm(jnp.maximum(jnp.abs(x_ref - x) - half, 0.0))

    def tasks_at(theta, x, J):
        e = x_ref - x
        level1 = equality_task(J, e) if params.level1 == "exact" else inequality_task(J, upper=e + half, lower=e - half)
        level2 = []
        if avoid.shape[0] > 0:
            level2.append(_avoid_rows(theta, J, avoid, avoid_mask, params.d)[0])
        if params.level2 == "gradient":
            level2.insert(0, _logit_row(danger_logit, theta, params.p_target))
        return [level1, stack_tasks(*level2)] if level2 else [level1]

    def step(theta, x, J, radius):
        dlo = jnp.maximum(lower - theta, -radius)
        dhi = jnp.minimum(upper - theta, radius)
        dx, hinfo = solve_hierarchy(
            tasks_at(theta, x, J),
            jnp.minimum(dlo, 0.0),
            jnp.maximum(dhi, 0.0),
            damping=params.damping,
            rank_tol=params.rank_tol,
            qp_iterations=params.qp_iterations,
        )
        # Two candidates: the full step and the step of level 1 alone (the fallback
        # when lower levels' motion costs level 1 more than the trust region allows).
        steps = jnp.stack([dx, hinfo.steps[0]])
        steps = jnp.where(jnp.all(jnp.isfinite(steps), axis=-1, keepdims=True), steps, 0.0)  # no NaN in
        return jnp.clip(theta + steps, lower, upper), hinfo

    # fk is evaluated on both candidates at once (vmap): one copy of a possibly
    # large kinematics program (MJX) in the compiled loop instead of two.
    fk_pair = jax.vmap(lambda q: jnp.asarray(fk(q), dtype))
    kin_pair = jax.vmap(kin)

    def correct(theta, x, J, radius, cand):
        """Second-order correction of both candidates (2, n).

        One damped Newton step (chord: the Jacobian at the step's start) pulls the
        end effector back to where the linear model put it, so lower-level motion
        along the curved solution manifold is not mistaken for a level-1 loss and
        refused. Aiming at the prediction, not at x_ref, keeps it small when the
        target is out of reach.
        """
        JJt = J @ J.T + params.damping * jnp.eye(J.shape[0], dtype=dtype)
        e = x[None, :] + (cand - theta[None, :]) @ J.T - fk_pair(cand)  # (2, k)
        corr = jnp.clip(jnp.linalg.solve(JJt, e.T).T @ J, -radius, radius)
        corr = jnp.where(jnp.all(jnp.isfinite(corr), axis=-1, keepdims=True), corr, 0.0)
        return jnp.clip(cand + corr, lower, upper)

    theta_init = jnp.clip(theta0.astype(dtype), lower, upper)
    x_init, J_init = kin(theta_init)
    _, hinfo0 = jax.eval_shape(step, theta_init, x_init, J_init, jnp.asarray(params.max_step, dtype))
    zeros_res = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), hinfo0.residuals)

    class Carry(NamedTuple):
        theta: Array
        x: Array  # fk(theta)
        J: Array  # dfk/dtheta at theta
        radius: Array  # trust region [rad]
        it: Array
        moved: Array  # max |dtheta| of the last accepted step
        res: tuple

    def cond(c):
        return (c.it < params.iterations) & (c.moved >= params.step_tol) & (c.radius >= params.step_tol)

    def body(c):
        cand, hinfo = step(c.theta, c.x, c.J, c.radius)
        cand = correct(c.theta, c.x, c.J, c.radius, cand)
        x_c, J_c = kin_pair(cand)
        err = level1_violation(c.x)
        err_c = jax.vmap(level1_violation)(x_c)  # (2,)
        # Trust-region acceptance on the level-1 error (the nonlinear face of strict
        # priority): a step may not make level 1 worse, except for second-order drift
        # below half the tolerance, which lets level 2 move once the target is reached.
        # If the full step fails that test, level 1's own step is tried before the
        # region shrinks, so lower levels can never stall level 1.
        slack = jnp.maximum(0.5 * params.tolerance - err, 0.0)
        ok = err_c <= err + slack
        ok_full = ok[0]
        pick = jnp.where(ok_full, 0, 1)
        theta_n, x_n, J_n = cand[pick], x_c[pick], J_c[pick]
        accept = ok[pick]
        keep = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        return Carry(
            theta=keep(theta_n, c.theta),
            x=keep(x_n, c.x),
            J=keep(J_n, c.J),
            radius=jnp.where(ok_full, jnp.minimum(2.0 * c.radius, params.max_step), 0.5 * c.radius),
            it=c.it + 1,
            moved=keep(jnp.max(jnp.abs(theta_n - c.theta)), c.moved),
            res=jax.tree.map(keep, hinfo.residuals, c.res),
        )

    init = Carry(
        theta=theta_init,
        x=x_init,
        J=J_init,
        radius=jnp.asarray(params.max_step, dtype),
        it=jnp.zeros((), jnp.int32),
        moved=jnp.array(jnp.inf, dtype),
        res=zeros_res,
    )
    c = jax.lax.while_loop(cond, body, init)
    theta, it, res = c.theta, c.it, c.res
    ee = norm(x_ref - c.x)
    dist = jnp.sqrt(jnp.sum((theta[None, :] - avoid) ** 2, axis=-1))
    margin = jnp.min(jnp.where(avoid_mask, dist - params.d, jnp.inf), initial=jnp.inf)
    l2_ok = margin >= -params.avoid_tol
    if params.level2 == "gradient":
        l2_ok = l2_ok & (jnp.reshape(danger(theta), ()) <= params.p_target + 1e-3)
    status = jnp.where(
        level1_violation(c.x) > params.tolerance,
        Status.LEVEL1_INFEASIBLE,
        jnp.where(l2_ok, Status.CONVERGED, Status.LEVEL2_INFEASIBLE),
    ).astype(jnp.int32)
    return theta, IKInfo(status, ee, margin.astype(dtype), it, res)


# --------------------------------------------------------------------------- DAN loop


class AvoidInfo(NamedTuple):
    status: Array  # () int32, an :class:`AvoidStatus`
    p_pred: Array  # () danger predicted for the returned posture
    ee_error: Array  # () [m] end-effector error of the returned posture
    n_solves: Array  # () int32 solves run (1 + re-solves)
    n_resolves: Array  # () int32 re-solves run (n_solves - 1)
    chosen: Array  # () int32 index of the returned posture in ``thetas``
    p_history: Array  # (max_tries,) p_pred of each solve; -1 where not run
    ee_history: Array  # (max_tries,) [m] end-effector error of each solve; -1 where not run
    thetas: Array  # (max_tries, n) [rad] each solve's posture (the avoidance set); theta0 where not run
    ik_status: Array  # (max_tries,) int32 :class:`Status` of each solve; -1 where not run


class _Tries(NamedTuple):
    k: Array
    thetas: Array
    mask: Array
    p_hist: Array
    ee_hist: Array
    status_hist: Array
    safe: Array


def solve_avoiding(
    theta0: Array,
    x_ref: Array,
    geometric: GeometricModel,
    danger_fn: Callable[[Array], Array],
    f_target: Array,
    params: IKParams = IKParams(),
    logit_fn: Callable[[Array], Array] | None = None,
    known_avoid: Array | None = None,
    known_mask: Array | None = None,
    retry_starts: Array | None = None,
) -> tuple[Array, AvoidInfo]:
    """The paper's loop: solve, predict danger, store dangerous postures, re-solve.

    Each try runs :func:`solve` from the same ``theta0`` with every posture found
    dangerous so far (``p > p_threshold``) as an avoidance posture, and stops at the
    first safe one or after ``params.max_tries`` solves. The returned posture is
    the safe one, else the least dangerous among those that reach the target, else
    the best level-1 one.

    ``known_avoid`` adds postures already known to be dangerous, whatever the DAN
    says — e.g. ones that made the safety mechanism relax when executed on the
    robot [ours]. They are avoidance postures in every try, beside the DAN's.
    With ``max_tries=1`` this is IK that backs off from executed danger only
    (``examples/prioritized_ik.py``'s ``executed`` variant).

    Args:
      theta0: (n,) [rad] initial angles.
      x_ref: (k,) [m] end-effector target.
      geometric: the nominal model: ``joint_lower/upper`` [rad],
        ``muscle_length(theta, f_target) -> l`` [mm], ``forward_kinematics``.
      danger_fn: ``l (m,) [mm] -> p`` in [0, 1] (a closure over the DAN, e.g.
        ``lambda l: network.predict(variables, l)``).
      f_target: (m,) [N] target tensions passed to ``muscle_length``.
      params: :class:`IKParams`.
      logit_fn: optional ``l (m,) -> logit p`` (e.g. ``network.logit``) for the
        gradient variant, which linearises the logit; without it the logit is taken
        from ``danger_fn``'s p, exact until p rounds to 1 in float32.
      known_avoid: optional (K0, n) [rad] postures known to be dangerous.
      known_mask: optional (K0,) bool, which rows of ``known_avoid`` are stored
        (default: all).
      retry_starts: optional (max_tries - 1, n) [rad] start posture of each re-solve
        [ours]; default ``theta0`` every time (the paper). The avoidance rows are
        linearised where the solve starts, so they push the posture along the
        target's solution set only locally; a re-solve from elsewhere can land on
        another branch of it (elbow up instead of down, another swivel), which is where
        the safe postures of a dangerous target often are. Clipped to the limits;
        non-finite rows fall back to ``theta0``.

    Returns:
      ``(theta, info)`` with :class:`AvoidInfo` (``thetas`` holds this call's tries
      only, not ``known_avoid``).
    """
    if geometric.forward_kinematics is None:
        raise ValueError("solve_avoiding: geometric.forward_kinematics is None")
    theta0 = jnp.asarray(theta0)
    n = geometric.n_joints
    _check_shape("solve_avoiding theta0", theta0, (n,))
    _check_shape("solve_avoiding f_target", f_target, (geometric.n_muscles,))
    dtype = jnp.result_type(theta0, jnp.float32)
    fk = geometric.forward_kinematics
    lower = jnp.broadcast_to(jnp.asarray(geometric.joint_lower, dtype), (n,))
    upper = jnp.broadcast_to(jnp.asarray(geometric.joint_upper, dtype), (n,))
    f_target = jnp.asarray(f_target, dtype)
    K = params.max_tries
    if known_avoid is None:
        if known_mask is not None:
            raise ValueError("solve_avoiding: known_mask given without known_avoid")
        known_avoid = jnp.zeros((0, n), dtype)
    known_avoid = jnp.asarray(known_avoid, dtype)
    if known_avoid.ndim != 2 or known_avoid.shape[1] != n:
        raise ValueError(f"solve_avoiding known_avoid: expected shape (K0, {n}), got {known_avoid.shape}")
    if known_mask is None:
        known_mask = jnp.ones(known_avoid.shape[0], bool)
    _check_shape("solve_avoiding known_mask", known_mask, (known_avoid.shape[0],))
    known_mask = jnp.asarray(known_mask, bool) & jnp.all(jnp.isfinite(known_avoid), axis=-1)

    if retry_starts is None:
        retry_starts = jnp.broadcast_to(theta0, (K - 1, n))  # the paper: every re-solve from theta0
    retry_starts = jnp.asarray(retry_starts, dtype)
    _check_shape("solve_avoiding retry_starts", retry_starts, (K - 1, n))

    def danger_theta(theta):
        return jnp.reshape(danger_fn(geometric.muscle_length(theta, f_target)), ()).astype(dtype)

    grad_danger = danger_theta if params.level2 == "gradient" else None
    grad_logit = None
    if params.level2 == "gradient" and logit_fn is not None:
        grad_logit = lambda q: jnp.reshape(logit_fn(geometric.muscle_length(q, f_target)), ())  # noqa: E731
    theta0 = jnp.clip(theta0.astype(dtype), lower, upper)
    retry_ok = jnp.all(jnp.isfinite(retry_starts), axis=-1, keepdims=True)
    starts = jnp.concatenate([theta0[None], jnp.where(retry_ok, jnp.clip(retry_starts, lower, upper), theta0)])

    def cond(c):
        return (c.k < K) & ~c.safe

    def body(c):
        avoid = jnp.concatenate([known_avoid, c.thetas])
        mask = jnp.concatenate([known_mask, c.mask])
        theta, info = solve(starts[c.k], x_ref, fk, lower, upper, avoid, mask, params, grad_danger, grad_logit)
        p = danger_theta(theta)
        p = jnp.where(jnp.isfinite(p), p, 1.0)  # an undefined prediction counts as danger
        dangerous = p > params.p_threshold
        return _Tries(
            k=c.k + 1,
            thetas=c.thetas.at[c.k].set(theta),
            mask=c.mask.at[c.k].set(dangerous),  # a dangerous posture becomes an avoidance posture
            p_hist=c.p_hist.at[c.k].set(p),
            ee_hist=c.ee_hist.at[c.k].set(info.ee_error),
            status_hist=c.status_hist.at[c.k].set(info.status),
            safe=~dangerous,
        )

    init = _Tries(
        k=jnp.zeros((), jnp.int32),
        thetas=jnp.broadcast_to(theta0, (K, n)),
        mask=jnp.zeros(K, bool),
        p_hist=jnp.full(K, -1.0, dtype),
        ee_hist=jnp.full(K, -1.0, dtype),
        status_hist=jnp.full(K, -1, jnp.int32),
        safe=jnp.zeros((), bool),
    )
    c = jax.lax.while_loop(cond, body, init)
    k, thetas, p_hist, ee_hist, safe = c.k, c.thetas, c.p_hist, c.ee_hist, c.safe
    tried = jnp.arange(K) < k
    # Reached means what solve's status says (level 1 within tolerance; with level1="box",
    # of the box), so a try and the loop never disagree about it.
    reached = tried & (c.status_hist != Status.LEVEL1_INFEASIBLE)
    # Prefer: reached target, then lowest p; among unreached, the lowest ee error.
    score = jnp.where(reached, p_hist, jnp.where(tried, 2.0 + ee_hist, jnp.inf))
    chosen = jnp.where(safe, k - 1, jnp.argmin(score)).astype(jnp.int32)
    theta = thetas[chosen]
    p_c, ee_c = p_hist[chosen], ee_hist[chosen]
    status = jnp.where(
        ~reached[chosen],
        AvoidStatus.LEVEL1_INFEASIBLE,
        jnp.where(p_c <= params.p_threshold, AvoidStatus.SAFE, AvoidStatus.UNSAFE),
    ).astype(jnp.int32)
    return theta, AvoidInfo(
        status=status,
        p_pred=p_c,
        ee_error=ee_c,
        n_solves=k,
        n_resolves=k - 1,
        chosen=chosen,
        p_history=p_hist,
        ee_history=ee_hist,
        thetas=thetas,
        ik_status=c.status_hist,
    )
