"""Test doubles: a tiny quasi-static tendon arm in pure JAX, and helpers to compare runs.

Used by the tests and by benchmarks that run without MuJoCo (``--plant toy``); it lives in
the package so both import it the same way. Not part of the library's API.

The toy arm tests the closed loop without MuJoCo.

Muscle path lengths are linear in the joint angles, ``L(theta) = 300 + W theta``
[mm]; each muscle is a spring of stiffness ``K`` in series with its wire, so
``f = K relu(L_true(theta) - l)``. The arm settles to the minimum of the elastic
energy plus a stiff wall at the *actual* joint limits. An actual arm differs from
the geometric model by per-muscle path offsets (antagonists fight) and narrower
joint limits (commands past them press the arm into the wall: tension rises).
An optional ``model["torque"]`` (n,) [N mm] is an external load on the joints (the
stand-in for a payload in fault-injection tests; see :func:`payload`).
"""

import functools
import importlib.util
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import CommandParams, OnlineParams, loop, network
from dan_jax.loop import LoopConfig, LoopParams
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
    forward_kinematics=lambda th: jnp.stack(
        [jnp.cos(th[0]) + jnp.cos(th[0] + th[1]), jnp.sin(th[0]) + jnp.sin(th[0] + th[1]), 0.0]
    ),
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


# --- comparing runs -------------------------------------------------------------------------------


def host_leaves(tree) -> list[np.ndarray]:
    """Every leaf as NumPy, PRNG keys as their raw key data (so they can be compared)."""
    is_key = lambda x: hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)  # noqa: E731
    return [np.asarray(jax.random.key_data(x) if is_key(x) else x) for x in jax.tree.leaves(tree)]


def assert_trees_equal(a, b, msg: str = "") -> None:
    """Bit-identical pytrees (same structure, same bytes; NaN equals NaN)."""
    la, lb = host_leaves(a), host_leaves(b)
    assert len(la) == len(lb), msg
    for i, (x, y) in enumerate(zip(la, lb)):
        np.testing.assert_array_equal(x, y, err_msg=f"{msg} leaf {i}")


def untrained_dan(geo=GEOMETRIC, seed: int = 0):
    """A DAN with input normalisation from the geometric model's range, not trained
    (p_pred near 0.5 everywhere, so the online learner keeps data often)."""
    m = geo.n_muscles
    ls = jax.vmap(lambda th: geo.muscle_length(th, jnp.full(m, 25.0)))(jnp.stack([geo.joint_lower, geo.joint_upper]))
    return network.init(jax.random.key(seed), m, l_mean=ls.mean(0), l_scale=jnp.abs(ls[1] - ls[0]) + 1.0)


# --- one small learning loop on the toy plant, compiled once per test session ---------------------------


TOY_PARAMS = LoopParams(
    online=OnlineParams(c_diff=2.0, n_thre=5, n_max=20, batch_size=5, epochs=1), commands=CommandParams(period=0.3)
)
TOY_ARMS, TOY_CHUNK = 4, 40


@functools.lru_cache(maxsize=None)
def toy_loop():
    """``(fn, models)``: the compiled batched learning rollout and 4 randomized toy arms."""
    return loop.batched_rollout(PLANT, GEOMETRIC, LoopConfig()), models(jax.random.key(1), TOY_ARMS)


@functools.lru_cache(maxsize=None)
def _init_fn():
    v = untrained_dan()
    return jax.jit(jax.vmap(lambda k, m: loop.init(k, PLANT, GEOMETRIC, v, m, TOY_PARAMS)))


def toy_states(seed: int, keys=None):
    """Initial loop states of the toy arms; every randomness of the run derives from
    ``seed`` (or from the per-arm ``keys`` if given)."""
    _, models = toy_loop()
    keys = jax.random.split(jax.random.key(seed), TOY_ARMS) if keys is None else keys
    return _init_fn()(keys, models)


def load_script(path, name: str | None = None):
    """Import a script (``examples/*.py``, ``benchmarks/*.py``) as a module by its file path,
    without touching ``sys.path`` (impure: executes the file's top level, not ``main``)."""
    path = Path(path)
    name = name or f"_script_{path.stem}"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # dataclasses and pickling look the module up by name
    spec.loader.exec_module(mod)
    return mod
