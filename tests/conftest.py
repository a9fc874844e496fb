"""Shared test setup: CPU only, small sizes, compiled functions shared per module."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import pytest  # noqa: E402

from dan_jax.plant import GeometricModel  # noqa: E402


def toy_geometric(n_joints: int = 3, n_muscles: int = 6, gain: float = 60.0, seed: int = 0) -> GeometricModel:
    """Linear antagonistic toy mapping: l = 300 mm + W theta - f / 10."""
    W = gain * jax.random.normal(jax.random.key(seed), (n_muscles, n_joints))
    return GeometricModel(
        joint_lower=jnp.full((n_joints,), -1.0),
        joint_upper=jnp.full((n_joints,), 1.0),
        muscle_length=lambda th, f: 300.0 + W @ th - f / 10.0,
        n_muscles=n_muscles,
        n_joints=n_joints,
        forward_kinematics=lambda th: jnp.stack([jnp.cos(th[0]), jnp.sin(th[0]), th[1]]),
    )


@pytest.fixture(scope="session")
def geo():
    return toy_geometric()
