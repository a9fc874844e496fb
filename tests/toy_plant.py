"""A tiny quasi-static tendon arm in pure JAX, for testing the closed loop without MuJoCo.

Muscle path lengths are linear in the joint angles, ``L(theta) = 300 + W theta``
[mm]; each muscle is a spring of stiffness ``K`` in series with its wire, so
``f = K relu(L_true(theta) - l)``. The arm settles to the minimum of the elastic
energy plus a stiff wall at the *actual* joint limits. An actual arm differs from
the geometric model by per-muscle path offsets (antagonists fight) and narrower
joint limits (commands past them press the arm into the wall: tension rises).
An optional ``model["torque"]`` (n,) [N mm] is an external load on the joints (the
stand-in for a payload in fault-injection tests; see :func:`payload`).
"""

import jax
import jax.numpy as jnp

from dan_jax.plant import GeometricModel, Measurement, Plant

N, M = 2, 4
K = 20.0  # [N/mm]
W = jnp.array([[30.0, 0.0], [-30.0, 0.0], [0.0, 30.0], [0.0, -30.0]])  # [mm/rad]
K_WALL = 2e5  # [N mm / rad^2]


def nominal_length(theta):
    return 300.0 + W @ theta


GEOMETRIC = GeometricModel(
    joint_lower=jnp.full((N,), -1.0),
    joint_upper=jnp.full((N,), 1.0),
    muscle_length=lambda th, f: nominal_length(th) - f / K,
    n_muscles=M,
    n_joints=N,
    forward_kinematics=lambda th: jnp.stack([jnp.cos(th[0]) + jnp.cos(th[0] + th[1]), jnp.sin(th[0]) + jnp.sin(th[0] + th[1]), 0.0]),
)


def _energy(theta, l, model):
    stretch = jax.nn.relu(nominal_length(theta) + model["offset"] - l)
    wall = jax.nn.relu(jnp.abs(theta) - model["limit"])
    energy = 0.5 * K * jnp.sum(stretch**2) + 0.5 * K_WALL * jnp.sum(wall**2)
    if "torque" in model:  # external load: potential -tau . theta
        energy = energy - jnp.sum(model["torque"] * theta)
    return energy


def init(key, model):
    return jnp.zeros((N,))


def step(key, command, theta, model):
    grad = jax.grad(_energy)
    def body(th, _):
        return th - 2e-5 * grad(th, command, model), None
    theta, _ = jax.lax.scan(body, theta, None, length=20)
    f = K * jax.nn.relu(nominal_length(theta) + model["offset"] - command)
    f = f + model["noise"] * jax.random.normal(key, f.shape)
    return theta, Measurement(length=command, tension=f, theta=theta)


PLANT = Plant(init=init, step=step, n_muscles=M, n_joints=N, dt=0.008)


def models(key, n_arms, offset_mm=3.0, limit=0.8, noise=0.0):
    """Randomized actual arms: path offsets [mm] and narrower joint limits [rad]."""
    k1, k2 = jax.random.split(key)
    return dict(
        offset=offset_mm * jax.random.normal(k1, (n_arms, M)),
        limit=limit + 0.1 * jax.random.uniform(k2, (n_arms, N)),
        noise=jnp.full((n_arms,), noise),
    )


def payload(model, load):
    """``faults.with_faults`` payload hook: ``load`` [N mm] of torque on joint 0."""
    return {**model, "torque": jnp.zeros((N,)).at[0].set(load)}
