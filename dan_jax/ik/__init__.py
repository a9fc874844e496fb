"""Prioritized inverse kinematics that avoids postures the DAN predicts dangerous.

Paper Sec. III-E (second half) and SPEC item 7, after Kanoun, Lamiraux & Wieber,
"Kinematic control of redundant manipulators: generalizing the task-priority
framework to inequality tasks" (IEEE T-RO 2011; ICRA 2009).

The package, one job a module (every name below is importable from ``dan_jax.ik``):
:mod:`dan_jax.ik.params` (:class:`IKParams`), :mod:`dan_jax.ik.tasks` (priority levels
as linear rows, :class:`LinearTask` and its builders, and the level-2 rows),
:mod:`dan_jax.ik.hierarchy` (:func:`solve_hierarchy`, one prioritized linear step),
:mod:`dan_jax.ik.gauss_newton` (:func:`solve`) and :mod:`dan_jax.ik.avoid`
(:func:`solve_avoiding`, the DAN loop); :mod:`dan_jax.ik.multistart`
(:func:`solve_multistart` [ours]: many starts at once, the judge picks);
:mod:`dan_jax.ik.tension` [ours] (each muscle's tension at a posture, learned from the
postures an arm has executed: a judge for the tries among the candidates).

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

# The `name as name` imports are names dan_jax/ik.py defined before it became this
# package, kept as attributes of dan_jax.ik so that code reaching for them still works.
from dan_jax.ik import tension
from dan_jax.ik.avoid import AvoidInfo, AvoidStatus, solve_avoiding
from dan_jax.ik.avoid import _Tries as _Tries
from dan_jax.ik.gauss_newton import IKInfo, Status, solve
from dan_jax.ik.hierarchy import HierarchyInfo, solve_hierarchy
from dan_jax.ik.hierarchy import _null_projector as _null_projector
from dan_jax.ik.multistart import MultiStartInfo, solve_multistart, try_order
from dan_jax.ik.params import IKParams
from dan_jax.ik.params import static as static
from dan_jax.ik.tasks import Array as Array
from dan_jax.ik.tasks import LinearTask, equality_task, inequality_task, stack_tasks
from dan_jax.ik.tasks import _avoid_rows as _avoid_rows
from dan_jax.ik.tasks import _check_shape as _check_shape
from dan_jax.ik.tasks import _logit as _logit
from dan_jax.ik.tasks import _logit_row as _logit_row
from dan_jax.ik.tasks import _row_mask as _row_mask

__all__ = [
    "AvoidInfo",
    "AvoidStatus",
    "HierarchyInfo",
    "IKInfo",
    "IKParams",
    "LinearTask",
    "MultiStartInfo",
    "Status",
    "equality_task",
    "inequality_task",
    "solve",
    "solve_avoiding",
    "solve_hierarchy",
    "solve_multistart",
    "stack_tasks",
    "tension",
    "try_order",
]
