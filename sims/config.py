"""Build-time configuration of a simulated tendon-driven arm (static: fixes shapes/graphs).

Numbers someone may sweep at run time (stiffness, offsets, noise, motor limits) live in
`sims.muscle.MuscleParams` and in the `mjx.Model` fields that `sims.randomize` batches;
this config only sets what is compiled into the step (substeps, solver, which tendons are
muscles) and the nominal values those traced leaves start from.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

DEFAULT_XML = "musashi_arm.xml"

#: mjx.Model fields the plant reads from its ``model`` argument (traced, batchable); every
#: other field is compiled in as a constant of the nominal model, which lets XLA fold the
#: model structure (about 6x faster stepping on CPU than passing the whole model traced).
TRACED_MJX_FIELDS = ("site_pos", "geom_size", "geom_rbound", "body_mass", "dof_frictionloss", "dof_damping")

#: Physics backends of `mujoco.mjx` the plant can step with (`ArmConfig.impl`); "auto"
#: picks the faster one for the default JAX device (`sims.arm.resolve_impl`).
IMPLS = ("auto", "jax", "warp")


@dataclasses.dataclass(frozen=True)
class ArmConfig:
    """How to turn an MJCF into a length-controlled arm.

    Attributes:
      timestep: [s] physics substep (MuJoCo ``opt.timestep``).
      substeps: physics substeps per control period (control period = timestep*substeps).
      solver_iterations, ls_iterations: Newton solver iterations (MJX unrolls them).
      min_joint_damping: [N m s/rad] joint damping floor (keeps light DOFs stable).
      min_armature: [kg m^2] joint armature floor.
      k_lin: [N/mm], k_quad: [N/mm^2] nominal elastic law (see `sims.muscle`).
      damping: [N s/mm] elastic-unit damping.
      jam_lengths: {muscle name: [mm]} elastic-unit length of muscles over a pulley
        (needs a tendon ``<name>__jam`` for the origin -> pulley segment).
      k_jam: [N/mm] stiffness of a jammed unit against the pulley housing.
      v_max: [mm/s] motor speed limit; f_max: [N] motor force limit.
      length_noise: [mm], tension_noise: [N] measurement noise std.
      limit_margin: [rad] the geometric model's joint limits are the MJCF ranges shrunk
        by this much (the actual arm can move a little beyond what the controller plans).
      ee_site: end-effector site for forward kinematics (None: origin of the last body).
      init_tension: [N] target tension of the initial posture's wire lengths.
      f_min: [N] smallest tension the geometric model asks of any muscle.
      traced_fields: ``mjx.Model`` fields the plant takes from its ``model`` argument;
        all others are constants of the nominal model (see `TRACED_MJX_FIELDS`).
      gravity_comp: the geometric model solves for muscle tensions that hold the posture
        against gravity (min-norm change from the target tension) before inverting the
        elastic law; without it the arm sags and tracking is poor.
      impl: physics backend: ``"jax"`` (MJX's JAX implementation, differentiable, any
        device), ``"warp"`` (MuJoCo Warp through ``mjx.put_model(..., impl="warp")``:
        float32, no autodiff, CUDA GPU or CPU; needs ``pip install warp-lang``) or
        ``"auto"`` (default): ``"warp"`` when JAX's default device is a GPU and warp-lang
        imports, else ``"jax"`` -- the faster one measured on each (4096 arms, the full
        closed loop: H200 703 k vs 435 k arm-steps/s, H100 847 k vs 547 k;
        docs/benchmarks.md). Nothing in
        the closed loop differentiates the plant. The geometric model always uses the JAX
        implementation (it is differentiated). Runs on different backends differ
        numerically, and their plant states are different trees (a checkpoint resumes only
        on the backend that wrote it); pin ``"jax"`` or ``"warp"`` to compare devices.
      warp_max_arms: (warp only) most arms one batch may hold. MuJoCo Warp allocates
        contacts for ALL arms of a batch in one buffer; it holds ``warp_max_arms`` x twice
        the JAX implementation's per-arm contacts. When it overflows, every arm of the batch
        is frozen and flagged ``finite=False`` (see `sims.arm.Extras`).
    """

    timestep: float = 0.002
    substeps: int = 4
    solver_iterations: int = 4
    ls_iterations: int = 8
    min_joint_damping: float = 0.5
    min_armature: float = 0.01
    k_lin: float = 8.0
    k_quad: float = 2.0
    damping: float = 0.02
    jam_lengths: Mapping[str, float] = dataclasses.field(default_factory=lambda: {"brachialis": 50.0})
    k_jam: float = 300.0
    v_max: float = 200.0
    f_max: float = 1000.0
    length_noise: float = 0.05
    tension_noise: float = 1.0
    limit_margin: float = 0.15
    ee_site: str | None = "hand"
    init_tension: float = 20.0
    f_min: float = 5.0
    gravity_comp: bool = True
    traced_fields: tuple[str, ...] = TRACED_MJX_FIELDS
    impl: str = "auto"
    warp_max_arms: int = 8192

    def __post_init__(self):
        if self.impl not in IMPLS:
            raise ValueError(f"ArmConfig.impl must be one of {IMPLS}, got {self.impl!r}")
        if not isinstance(self.warp_max_arms, int) or self.warp_max_arms < 1:
            raise ValueError(f"ArmConfig.warp_max_arms must be an int >= 1, got {self.warp_max_arms!r}")

    @property
    def control_dt(self) -> float:
        """Control period [s]."""
        return self.timestep * self.substeps
