"""A small dense convex QP solver for fixed-shape, vmapped robotics problems.

Solves::

    minimise   1/2 x' H x + g' x          x (n,), H (n, n) symmetric positive definite
    subject to G x <= h                    G (p, n), h (p,)

with a primal-dual interior-point method (Mehrotra predictor-corrector,
infeasible start) run for a *fixed* number of iterations, so one problem or a
vmapped batch of thousands compiles to the same straight-line program: no
Python branching, no data-dependent loop length. Each iteration factors the
KKT matrix once and uses it for both the predictor and the corrector.

Rows to ignore are expressed by the caller as ``0' x <= 1`` (trivially true):
their slack goes to 1 and their multiplier to 0, which keeps every shape fixed
for masks such as a fixed-capacity set of avoidance postures.

Design notes (why):

* the Newton system is the *augmented* KKT matrix ``[H G'; G -S/Lambda]``,
  factored by LU with partial pivoting, not the reduced ``H + G' (Lambda/S) G``
  by Cholesky: hierarchical IK levels have a tiny ridge on most directions
  (1e-4) and huge ``lambda/s`` on active rows, and in float32 the reduced
  matrix loses positive definiteness long before the IPM has converged;
* no absolute stopping test: with a 1e-4 ridge the multipliers are ~1e-5, so
  "duality gap < tol" would stop 0.04 away from the optimum; the fixed
  iterations simply run on;
* a step is refused (the previous iterate kept) if it is not finite, leaves the
  positive orthant, or multiplies the KKT residual by more than 2 — late in float32
  the factorisation can return a finite but wrong direction. So the output is
  never NaN and never worse than the last good iterate.

Written for 5-30 variables and tens of rows; cost per iteration is ``O((n + p)^3)``.

Example::

    >>> import jax.numpy as jnp
    >>> from dan_jax import qp
    >>> # min (x0-2)^2 + (x1-2)^2  s.t.  x0 + x1 <= 1
    >>> sol = qp.solve_qp(2 * jnp.eye(2), jnp.array([-4.0, -4.0]),
    ...                   jnp.array([[1.0, 1.0]]), jnp.array([1.0]))
    >>> [round(float(v), 3) for v in sol.x]
    [0.5, 0.5]
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import lu_factor, lu_solve

Array = jax.Array


class QPSolution(NamedTuple):
    x: Array  # (n,) primal solution
    slack: Array  # (p,) s = h - G x >= 0 at convergence
    dual: Array  # (p,) Lagrange multipliers lambda >= 0
    primal_residual: Array  # () max(G x + s - h) in absolute value
    gap: Array  # () mean complementarity s . lambda / p


# A step may raise the KKT residual max(|r_dual|, |r_primal|, mu) at most this much;
# early Mehrotra steps legitimately do a little, garbage float32 directions do a lot.
_MERIT_GROWTH = 2.0


def _step_to_boundary(v: Array, dv: Array) -> Array:
    """Largest alpha in [0, 1] with v + alpha dv >= 0 (v > 0)."""
    ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))


def solve_qp(
    H: Array,
    g: Array,
    G: Array,
    h: Array,
    x0: Array | None = None,
    *,
    iterations: int = 20,
) -> QPSolution:
    """Solve ``min 1/2 x'Hx + g'x  s.t.  Gx <= h`` (see module docstring).

    Args:
      H: (n, n) symmetric positive definite Hessian (add a small ridge if it
        is only semidefinite).
      g: (n,) linear term.
      G: (p, n) inequality rows; a row of zeros with ``h = 1`` is ignored.
      h: (p,) right-hand side.
      x0: (n,) optional start (need not be feasible).
      iterations: fixed number of interior-point iterations (static).

    Returns:
      :class:`QPSolution`; ``x`` is finite for finite inputs.
    """
    n = H.shape[-1]
    p = G.shape[0]
    if H.shape != (n, n) or g.shape != (n,) or G.shape != (p, n) or h.shape != (p,):
        raise ValueError(
            f"solve_qp: expected H (n, n), g (n,), G (p, n), h (p,); got H {H.shape}, "
            f"g {g.shape}, G {G.shape}, h {h.shape}"
        )
    dtype = jnp.result_type(H, g, G, h, jnp.float32)
    H, g, G, h = (jnp.asarray(a, dtype) for a in (H, g, G, h))
    x = jnp.zeros(n, dtype) if x0 is None else jnp.asarray(x0, dtype)
    if p == 0:  # unconstrained: one Newton step is exact
        x = jnp.linalg.solve(H, -g)
        zero = jnp.zeros((), dtype)
        return QPSolution(x, jnp.zeros(0, dtype), jnp.zeros(0, dtype), zero, zero)
    # Infeasible start: positive slacks at least 1 (scale of the problems we build:
    # radians and metres), unit multipliers.
    s = jnp.maximum(h - G @ x, 1.0)
    lam = jnp.ones(p, dtype)

    def newton(lu, rd, rp, s, lam, rc):
        # Augmented KKT  [H  G'; G  -S/Lam] [dx; dlam] = [-rd; -rp + rc/lam].
        sol = lu_solve(lu, jnp.concatenate([-rd, -rp + rc / lam]))
        dx, dlam = sol[:n], sol[n:]
        ds = -(rc + s * dlam) / lam
        return dx, ds, dlam

    def residuals(x, s, lam):
        rd = H @ x + g + G.T @ lam
        rp = G @ x + s - h
        mu = jnp.dot(s, lam) / p
        return rd, rp, mu

    def merit(rd, rp, mu):
        return jnp.maximum(jnp.maximum(jnp.max(jnp.abs(rd)), jnp.max(jnp.abs(rp))), mu)

    def body(_, state):
        x, s, lam = state
        rd, rp, mu = residuals(x, s, lam)
        K = jnp.block([[H, G.T], [G, -jnp.diag(s / lam)]])
        cf = lu_factor(K)
        # Predictor (affine scaling) direction.
        dx_a, ds_a, dl_a = newton(cf, rd, rp, s, lam, s * lam)
        a_aff = jnp.minimum(_step_to_boundary(s, ds_a), _step_to_boundary(lam, dl_a))
        mu_aff = jnp.dot(s + a_aff * ds_a, lam + a_aff * dl_a) / p
        sigma = jnp.clip((mu_aff / jnp.maximum(mu, jnp.finfo(dtype).tiny)) ** 3, 0.0, 1.0)
        # Corrector: second-order term and centring.
        rc = s * lam + ds_a * dl_a - sigma * mu
        dx, ds, dl = newton(cf, rd, rp, s, lam, rc)
        alpha = 0.99 * jnp.minimum(_step_to_boundary(s, ds), _step_to_boundary(lam, dl))
        alpha = jnp.minimum(alpha, 1.0)
        x_n, s_n, l_n = x + alpha * dx, s + alpha * ds, lam + alpha * dl
        ok = (
            jnp.all(jnp.isfinite(x_n))
            & jnp.all(jnp.isfinite(s_n))
            & jnp.all(jnp.isfinite(l_n))
            & jnp.all(s_n > 0)
            & jnp.all(l_n > 0)
            # Late in float32 the factorisation can return a finite but wrong
            # direction; a step that makes the KKT residual much worse is refused.
            & (merit(*residuals(x_n, s_n, l_n)) <= _MERIT_GROWTH * merit(rd, rp, mu))
        )
        return (
            jnp.where(ok, x_n, x),
            jnp.where(ok, s_n, s),
            jnp.where(ok, l_n, lam),
        )

    x, s, lam = jax.lax.fori_loop(0, iterations, body, (x, s, lam))
    rp = G @ x + s - h
    return QPSolution(
        x=x,
        slack=s,
        dual=lam,
        primal_residual=jnp.max(jnp.abs(rp), initial=0.0),
        gap=jnp.dot(s, lam) / max(p, 1),
    )
