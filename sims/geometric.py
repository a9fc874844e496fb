"""The geometric model: what the controller believes about the arm (nominal MJX model).

``g(theta, f_target) -> l`` (the paper's joint -> muscle mapping) is built from

1. the nominal path lengths ``L(theta)`` [mm] and moment arms ``dL/dtheta`` [mm/rad] of the
   muscle tendons (MJX kinematics + tendon, differentiable);
2. static equilibrium against gravity: the tensions ``f`` must satisfy
   ``-J(theta)^T f = tau_g(theta)`` (``J`` = dL/dq [m/rad], ``tau_g`` = MuJoCo bias force at
   zero velocity). We take the smallest change from the target tensions that achieves it,
   ``f = f_t + A^T (A A^T + eps I)^-1 (tau_g - A f_t)`` with ``A = -J^T``, then floor it
   smoothly at ``f_min`` (wires cannot push);
3. the inverse elastic law: ``l = L(theta) - s(f)``.

Without step 2 the arm sags under gravity until the stretch pays for the load, i.e. it
tracks poorly (8-16 deg in a prototype). Joint friction, contacts and payload are not
modelled: they are the actual arm's business.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from dan_jax.plant import GeometricModel
from sims import muscle as muscle_lib
from sims.config import ArmConfig
from sims.mjcf import ArmInfo

Array = jax.Array


class GeometricFns(NamedTuple):
    """The geometric model's building blocks (all pure, jittable, differentiable).

    path_length: ``theta[n] -> L[m]`` [mm] nominal muscle path lengths.
    moment_arms: ``theta[n] -> dL/dtheta[m, n]`` [mm/rad].
    holding_tension: ``(theta[n], f_target[m]) -> f[m]`` [N] tensions that hold theta against
      gravity (equals f_target, floored, when gravity compensation is off).
    muscle_length: ``(theta[n], f_target[m]) -> l[m]`` [mm]; the paper's g.
    forward_kinematics: ``theta[n] -> x[3]`` [m] end-effector position.
    """

    path_length: Callable[[Array], Array]
    moment_arms: Callable[[Array], Array]
    holding_tension: Callable[[Array, Array], Array]
    muscle_length: Callable[[Array, Array], Array]
    forward_kinematics: Callable[[Array], Array]


def joint_limits(mj_model: mujoco.MjModel, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Geometric-model limits [rad]: MJCF ranges shrunk by ``margin`` (unlimited: +-pi)."""
    lo = np.where(mj_model.jnt_limited, mj_model.jnt_range[:, 0] + margin, -np.pi)
    hi = np.where(mj_model.jnt_limited, mj_model.jnt_range[:, 1] - margin, np.pi)
    if np.any(lo >= hi):
        raise ValueError(f"limit_margin {margin} leaves an empty joint range")
    return lo.astype(np.float32), hi.astype(np.float32)


def make_geometric(
    mx: mjx.Model, data0: mjx.Data, info: ArmInfo, nominal: muscle_lib.MuscleParams, config: ArmConfig
) -> GeometricFns:
    """Geometric-model functions over the NOMINAL model ``mx`` (closed over, not traced)."""
    mt = np.asarray(info.muscle_tendon)
    adr = np.asarray(info.qpos_adr)
    f_min = config.f_min

    def _kin(theta):
        d = data0.replace(qpos=data0.qpos.at[adr].set(theta), qvel=jnp.zeros_like(data0.qvel))
        d = mjx.kinematics(mx, d)
        d = mjx.com_pos(mx, d)
        return mjx.tendon(mx, d)

    def path_length(theta):
        return _kin(theta).ten_length[mt] * 1e3

    def _lengths_jac_grav(theta):
        d = _kin(theta)
        jac = d._impl.ten_J[mt][:, adr]  # (m, n) [m/rad] (dof = joint for hinge/slide)
        d = mjx.com_vel(mx, d)
        d = mjx.rne(mx, d)
        return d.ten_length[mt] * 1e3, jac, d.qfrc_bias[adr]

    def moment_arms(theta):
        return _lengths_jac_grav(theta)[1] * 1e3

    def _holding(jac, tau_g, f_target):
        f_t = jnp.broadcast_to(jnp.asarray(f_target, jnp.float32), (info.n_muscles,))
        if config.gravity_comp:
            a = -jac.T  # (n, m) joint torque per unit tension [N m / N]
            r = tau_g - a @ f_t
            aat = a @ a.T + 1e-6 * jnp.eye(a.shape[0])
            f_t = f_t + a.T @ jnp.linalg.solve(aat, r)
        # smooth floor at f_min: a wire cannot push
        return f_min + jax.nn.softplus(2.0 * (f_t - f_min)) / 2.0

    def holding_tension(theta, f_target):
        _, jac, tau_g = _lengths_jac_grav(theta)
        return _holding(jac, tau_g, f_target)

    def muscle_length(theta, f_target):
        length, jac, tau_g = _lengths_jac_grav(theta)
        f = _holding(jac, tau_g, f_target)
        return length - muscle_lib.stretch_for_tension(f, nominal)

    def forward_kinematics(theta):
        d = _kin(theta)
        if info.ee_site >= 0:
            return d.site_xpos[info.ee_site]
        return d.xpos[info.ee_body]

    return GeometricFns(path_length, moment_arms, holding_tension, muscle_length, forward_kinematics)


def geometric_model(fns: GeometricFns, lower, upper, info: ArmInfo) -> GeometricModel:
    """Wrap the functions into the library's `dan_jax.plant.GeometricModel` contract."""
    return GeometricModel(
        joint_lower=jnp.asarray(lower),
        joint_upper=jnp.asarray(upper),
        muscle_length=fns.muscle_length,
        n_muscles=info.n_muscles,
        n_joints=info.n_joints,
        forward_kinematics=fns.forward_kinematics,
    )
