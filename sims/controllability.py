"""Can positive muscle tensions produce any joint torque? (a check on a muscle layout)

Tension ``f >= 0`` on muscles with moment-arm matrix ``J = dL/dtheta`` (m, n) gives joint
torque ``tau = -J^T f``. The layout is fully controllable at a posture iff the columns of
``-J^T`` positively span R^n, i.e. iff every ``+-e_i`` is a non-negative combination of
them; we test that with a small non-negative least squares (Lawson-Hanson) per direction.
Moment arms are taken by central differences of MuJoCo's tendon lengths (C side: no
compilation, exact same geometry as MJX).
"""

from __future__ import annotations

import mujoco
import numpy as np

from sims.mjcf import ArmInfo


def nnls(a: np.ndarray, b: np.ndarray, max_iter: int = 200) -> tuple[np.ndarray, float]:
    """Lawson-Hanson active-set NNLS: ``argmin_{x >= 0} ||a x - b||``; returns (x, residual)."""
    m, n = a.shape
    x = np.zeros(n)
    passive = np.zeros(n, bool)
    w = a.T @ (b - a @ x)
    for _ in range(max_iter):
        if passive.all() or w[~passive].max(initial=-np.inf) <= 1e-10:
            break
        j = np.argmax(np.where(passive, -np.inf, w))
        passive[j] = True
        while True:
            z = np.zeros(n)
            z[passive] = np.linalg.lstsq(a[:, passive], b, rcond=None)[0]
            if z[passive].min() > 0:
                x = z
                break
            neg = passive & (z <= 0)
            alpha = np.min(x[neg] / (x[neg] - z[neg] + 1e-300))
            x = x + alpha * (z - x)
            passive &= x > 1e-12
        w = a.T @ (b - a @ x)
    return x, float(np.linalg.norm(a @ x - b))


def moment_arms(mj_model: mujoco.MjModel, info: ArmInfo, theta: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    """dL/dtheta (m, n) [mm/rad] of the muscle paths at ``theta`` (central differences)."""
    d = mujoco.MjData(mj_model)
    adr = np.asarray(info.qpos_adr)
    mt = np.asarray(info.muscle_tendon)

    def lengths(q):
        d.qpos[adr] = q
        mujoco.mj_fwdPosition(mj_model, d)
        return d.ten_length[mt].copy()

    theta = np.asarray(theta, np.float64)
    cols = [(lengths(theta + eps * e) - lengths(theta - eps * e)) / (2 * eps) for e in np.eye(len(adr))]
    return np.stack(cols, axis=1) * 1e3


def uncontrollable_directions(jac: np.ndarray, tol: float = 1e-3) -> list[tuple[int, int]]:
    """The ``(joint, sign)`` torque directions that no positive tensions produce."""
    a = -jac.T / max(np.abs(jac).max(), 1e-12)  # (n, m), scaled
    bad = []
    for i in range(a.shape[0]):
        for s in (1, -1):
            b = np.zeros(a.shape[0])
            b[i] = s
            if nnls(a, b)[1] > tol:
                bad.append((i, s))
    return bad


def controllable_fraction(mj_model: mujoco.MjModel, info: ArmInfo, lower, upper, n: int = 200, seed: int = 0) -> float:
    """Fraction of uniform random postures in [lower, upper] where the layout is controllable."""
    rng = np.random.default_rng(seed)
    ok = 0
    for _ in range(n):
        theta = rng.uniform(lower, upper)
        ok += not uncontrollable_directions(moment_arms(mj_model, info, theta))
    return ok / n
