"""The nonlinear prioritized IK, :func:`solve`: a trust-region Gauss-Newton
``lax.while_loop`` of :func:`~dan_jax.ik.solve_hierarchy` steps, each corrected to
second order and accepted only if the level-1 error does not grow, and its outcome
(:class:`Status`, :class:`IKInfo`).
"""

from __future__ import annotations

import enum
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from dan_jax.ik.hierarchy import solve_hierarchy
from dan_jax.ik.params import IKParams
from dan_jax.ik.tasks import _avoid_rows, _check_shape, _logit, _logit_row, equality_task, inequality_task, stack_tasks

Array = jax.Array


class Status(enum.IntEnum):
    """Outcome of :func:`solve` (an int32 scalar in :class:`IKInfo`)."""

    CONVERGED = 0  # level 1 within tolerance, every level-2 row satisfied
    LEVEL2_INFEASIBLE = 1  # level 1 within tolerance; some level-2 row violated (best effort)
    LEVEL1_INFEASIBLE = 2  # target not reached: the best (least-squares) level-1 posture


class IKInfo(NamedTuple):
    status: Array  # () int32, a :class:`Status`
    ee_error: Array  # () [task units, m] |x_ref - fk(theta)|
    avoid_margin: Array  # () [rad] min_i |theta - theta_a,i| - d over stored postures (inf if none)
    iterations: Array  # () int32 Gauss-Newton iterations run
    level_residuals: tuple  # per level, the last linearised step's signed row violations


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
