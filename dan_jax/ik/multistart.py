"""Many starts solved at once, the reaching posture of lowest predicted danger kept [ours].

The paper's loop (:func:`dan_jax.ik.solve_avoiding`) re-solves from the same start with
the dangerous postures as avoidance postures: the avoidance rows are linearised where the
solve starts, so it moves the posture along the target's solution set only locally.
The safe postures of a dangerous target are often on another branch of that set (elbow
up instead of down, another swivel angle). GPU IK libraries find branches by solving
from many seeds at once; here every row of ``starts`` is one :func:`dan_jax.ik.solve`
(``vmap``-ed, so ``K`` starts cost one batched solve, not ``K`` sequential ones), and
the judge — any ``danger_fn(l) -> p``: the DAN, a look-ahead, a user's model — picks
among the postures that reach the target.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from dan_jax.ik.avoid import AvoidStatus, judged, posture_danger
from dan_jax.ik.gauss_newton import Status, solve
from dan_jax.ik.params import IKParams
from dan_jax.ik.tasks import Array, _check_shape
from dan_jax.plant import GeometricModel


class MultiStartInfo(NamedTuple):
    status: Array  # () int32 AvoidStatus of the chosen posture (SAFE: reached and p <= p_threshold)
    p_pred: Array  # () danger predicted for the chosen posture
    ee_error: Array  # () [m] end-effector error of the chosen posture
    chosen: Array  # () int32 row of ``starts`` whose solution was chosen
    n_reached: Array  # () int32 solutions that reach the target
    p_all: Array  # (K,) danger predicted for each start's solution
    ee_all: Array  # (K,) [m] end-effector error of each start's solution
    thetas: Array  # (K, n) [rad] each start's solution
    ik_status: Array  # (K,) int32 Status of each solve
    order: Array  # (K,) int32 rows from least to most dangerous, reaching ones first (``order[0] == chosen``)


def solve_multistart(
    starts: Array,
    x_ref: Array,
    geometric: GeometricModel,
    danger_fn: Callable[[Array], Array],
    f_target: Array,
    params: IKParams = IKParams(),
) -> tuple[Array, MultiStartInfo]:
    """Prioritized IK from every row of ``starts`` at once; the reaching posture the judge
    finds least dangerous.

    Each start runs :func:`dan_jax.ik.solve` (level 1 the target, no avoidance postures).
    The returned posture is, among the solutions that reach the target (status not
    ``LEVEL1_INFEASIBLE``), the one of lowest ``danger_fn(g(theta, f_target))``; if
    none reaches, the one of lowest end-effector error. A non-finite prediction counts
    as danger (1). Ties go to the lower row, so put the start you would use alone first.
    ``info.order`` ranks every row the same way: where executing a posture shows whether
    it is dangerous, try the rows in that order.

    Args:
      starts: (K, n) [rad] start postures (clipped to the limits; a non-finite row is
        replaced by the first row).
      x_ref: (k,) [m] end-effector target.
      geometric: ``joint_lower/upper`` [rad], ``muscle_length(theta, f) -> l`` [mm],
        ``forward_kinematics``.
      danger_fn: ``l (m,) [mm] -> p`` in [0, 1].
      f_target: (m,) [N] target tensions passed to ``muscle_length``.
      params: :class:`IKParams` (``level2`` and ``max_tries`` are not used).

    Returns:
      ``(theta, info)`` with :class:`MultiStartInfo`.
    """
    if geometric.forward_kinematics is None:
        raise ValueError("solve_multistart: geometric.forward_kinematics is None")
    n = geometric.n_joints
    starts = jnp.asarray(starts)
    if starts.ndim != 2 or starts.shape[1] != n or starts.shape[0] < 1:
        raise ValueError(f"solve_multistart starts: expected shape (K >= 1, {n}), got {starts.shape}")
    _check_shape("solve_multistart f_target", f_target, (geometric.n_muscles,))
    dtype = jnp.result_type(starts, jnp.float32)
    lower = jnp.broadcast_to(jnp.asarray(geometric.joint_lower, dtype), (n,))
    upper = jnp.broadcast_to(jnp.asarray(geometric.joint_upper, dtype), (n,))
    f_target = jnp.asarray(f_target, dtype)
    ok = jnp.all(jnp.isfinite(starts), axis=-1, keepdims=True)
    starts = jnp.clip(jnp.where(ok, starts, starts[:1]).astype(dtype), lower, upper)
    no_avoid, no_mask = jnp.zeros((1, n), dtype), jnp.zeros((1,), bool)
    fk = geometric.forward_kinematics
    danger = posture_danger(danger_fn, geometric, f_target, dtype)

    def one(theta0):
        theta, info = solve(theta0, x_ref, fk, lower, upper, no_avoid, no_mask, params)
        return theta, judged(danger(theta)), info.ee_error, info.status

    thetas, ps, ees, status = jax.vmap(one)(starts)
    reached = status != Status.LEVEL1_INFEASIBLE
    order = try_order(ps, ees, reached)
    chosen = order[0]
    p_c = ps[chosen]
    out_status = jnp.where(
        ~reached[chosen],
        AvoidStatus.LEVEL1_INFEASIBLE,
        jnp.where(p_c <= params.p_threshold, AvoidStatus.SAFE, AvoidStatus.UNSAFE),
    ).astype(jnp.int32)
    return thetas[chosen], MultiStartInfo(
        status=out_status,
        p_pred=p_c,
        ee_error=ees[chosen],
        chosen=chosen,
        n_reached=jnp.sum(reached).astype(jnp.int32),
        p_all=ps,
        ee_all=ees,
        thetas=thetas,
        ik_status=status,
        order=order,
    )


def try_order(p: Array, ee_error: Array, reached: Array) -> Array:
    """(..., K) int32: the rows of ``p`` (..., K) from least to most predicted danger, the
    reaching ones first, the others after them by end-effector error [m].

    A robot that can try a posture and check it (the safety mechanism relaxes on danger)
    tries the rows in this order (:attr:`MultiStartInfo.order`); stable, so ties keep the
    lower row as ``chosen`` does; a non-finite ``p`` counts as danger (1).
    """
    score = jnp.where(reached, judged(p), 2.0 + jnp.where(jnp.isfinite(ee_error), ee_error, jnp.inf))
    return jnp.argsort(score, axis=-1, stable=True).astype(jnp.int32)
