"""What the closed loop needs from a robot: a plant and a geometric model.

`dan_jax` knows no simulator. A *plant* is anything that turns a muscle-length
command into the next measurement; a simulated MJX arm (`sims/`) and a real robot
driver are both plants. The *geometric model* is what the controller knows about the
body: joint limits, the joint -> muscle-length mapping and forward kinematics.

Units throughout the library: muscle lengths in [mm], tensions in [N], joint angles
in [rad], positions in [m], time in [s].

Plant contract (pure functions, jittable, vmappable over arms)::

    state = plant.init(key, model)                       # one arm
    state, meas = plant.step(key, command, state, model) # one 8 ms control period

``model`` is the per-arm pytree of physical parameters (for MJX arms, an
``mjx.Model`` with randomized fields); batch arms with
``jax.vmap(plant.step, in_axes=(0, 0, 0, model_in_axes))``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax

Array = jax.Array
PRNGKey = jax.Array


class Measurement(NamedTuple):
    """What the robot reports after one control period (per arm)."""

    length: Array  # (m,) [mm] measured wire length
    tension: Array  # (m,) [N] measured muscle tension
    theta: Array  # (n,) [rad] true joint angles: evaluation / IK only, never control input
    extras: Any = ()  # plant-specific diagnostics (contact flags, cause tags, ...)


@dataclasses.dataclass(frozen=True)
class Plant:
    """A robot as two pure functions.

    Attributes:
      init: ``(key, model) -> state``.
      step: ``(key, command[m] [mm], state, model) -> (state, Measurement)``; one
        control period including all physics substeps.
      n_muscles: number of muscles ``m`` (static).
      n_joints: number of joints ``n`` (static).
      dt: control period [s].
    """

    init: Callable[[PRNGKey, Any], Any]
    step: Callable[[PRNGKey, Array, Any, Any], tuple[Any, Measurement]]
    n_muscles: int
    n_joints: int
    dt: float = 0.008


@dataclasses.dataclass(frozen=True)
class GeometricModel:
    """The nominal body the controller believes in.

    Attributes:
      joint_lower, joint_upper: (n,) [rad] joint limits of the geometric model.
      muscle_length: ``(theta[n] [rad], f_target[m] [N]) -> l[m] [mm]``, the
        differentiable joint -> muscle mapping (``g`` in the paper's notation).
      forward_kinematics: ``theta[n] -> x[3] [m]`` end-effector position, or None.
      n_muscles, n_joints: static sizes.
    """

    joint_lower: Any
    joint_upper: Any
    muscle_length: Callable[[Array, Array], Array]
    n_muscles: int
    n_joints: int
    forward_kinematics: Callable[[Array], Array] | None = None
