"""The paper's DAN loop, :func:`solve_avoiding`: solve, predict the danger of the
posture through ``geometric.muscle_length`` [mm] and the DAN, store dangerous postures
as avoidance postures and re-solve, all with fixed shapes; and its outcome
(:class:`AvoidStatus`, :class:`AvoidInfo`).
"""

from __future__ import annotations

import enum
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from dan_jax.ik.gauss_newton import Status, solve
from dan_jax.ik.params import IKParams
from dan_jax.ik.tasks import _check_shape
from dan_jax.plant import GeometricModel

Array = jax.Array


class AvoidStatus(enum.IntEnum):
    """Outcome of :func:`solve_avoiding` (an int32 scalar in :class:`AvoidInfo`)."""

    SAFE = 0  # target reached and p_pred <= p_threshold
    UNSAFE = 1  # target reached but every one of max_tries solutions predicted dangerous
    LEVEL1_INFEASIBLE = 2  # target not reached (returned the best level-1 posture found)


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


def posture_danger(danger_fn: Callable[[Array], Array], geometric: GeometricModel, f_target: Array, dtype):
    """``theta -> danger_fn(g(theta, f_target))`` as a scalar of ``dtype`` (differentiable)."""
    return lambda theta: jnp.reshape(danger_fn(geometric.muscle_length(theta, f_target)), ()).astype(dtype)


def judged(p: Array) -> Array:
    """A prediction as a judgement: an undefined (non-finite) one counts as danger (1)."""
    return jnp.where(jnp.isfinite(p), p, 1.0)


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

    danger_theta = posture_danger(danger_fn, geometric, f_target, dtype)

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
        p = judged(danger_theta(theta))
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
