"""A simulated tendon-driven arm as a `dan_jax.plant.Plant`, stepped by MJX.

One control period (8 ms) is ``substeps`` physics substeps in a ``lax.scan``. Each substep:

1. position/velocity stages of MuJoCo (kinematics, tendon lengths ``L``, Jacobians,
   contacts) at the CURRENT state, so the muscle force uses this substep's tendon lengths
   (computing it from ``data.ten_length`` after ``mjx.step`` would lag one substep);
2. the winding motor moves each wire toward its command (speed / force limited) and the
   muscle law (`sims.muscle`) gives the tension, including a pulley jam;
3. ``ctrl = -force`` on one ``<motor tendon>`` per muscle (negative pulls: MuJoCo applies
   ``J^T ctrl``) and on the proximal segment of jam muscles; then actuation, constraint
   solve and the implicitfast integrator.

The plant's ``model`` argument is an `ArmModel`: ``(mjx: mjx.Model, muscle: MuscleParams)``
plus static index data. Randomized arms batch some of its leaves (`sims.randomize`).
Joint angles appear only in ``Measurement.theta`` (evaluation); the controller sees wire
length [mm] and tension [N].

Non-finite physics (an exploding arm) is detected per arm: the arm's state is frozen at
its last finite value and ``extras.finite`` is False from then on, so NaNs never leak into
other arms of a batch or into averages.

Backends (``ArmConfig.impl``; the default ``"auto"`` is ``"warp"`` on a GPU with warp-lang,
else ``"jax"``, see `resolve_impl`). ``"jax"`` runs the stages above one by one. ``"warp"``
(MuJoCo Warp) only offers whole pipeline calls, so the muscle force cannot be injected
between stages; each substep instead calls ``mjx.kinematics``, ``mjx.com_pos`` and
``mjx.tendon`` at the CURRENT state (tendon lengths and Jacobian, velocities as
``ten_J @ qvel``), computes the force exactly as above, sets ``ctrl`` and calls
``mjx.step`` (which recomputes the position stage, collides, solves and integrates with
implicitfast). No substep of lag is introduced; the cost is the repeated position stage.
Contact diagnostics come from the constraint rows of that step (``efc_type``,
``efc_id``, ``efc_force``; geoms and distances from the contact buffer shared by all arms).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from dan_jax.plant import GeometricModel, Measurement, Plant
from sims import geometric as geo
from sims import muscle as muscle_lib
from sims.config import IMPLS, ArmConfig
from sims.mjcf import ArmInfo, prepare

#: Constraint types of contact rows (MuJoCo's ``mjtConstraint``, shared by MuJoCo Warp).
_CONTACT_EFC_TYPES = (
    int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS),
    int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL),
    int(mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC),
)

Array = jax.Array


@struct.dataclass
class ArmModel:
    """Per-arm physical parameters: the plant's ``model`` argument.

    Attributes:
      mjx: the MuJoCo model on device (randomized fields may carry a batch axis).
      muscle: muscle law parameters (randomized leaves may carry a batch axis).
      info: static index data (not a pytree leaf).
    """

    mjx: mjx.Model
    muscle: muscle_lib.MuscleParams
    info: ArmInfo = struct.field(pytree_node=False)


@struct.dataclass
class ArmState:
    """Per-arm simulator state.

    Attributes:
      data: MJX physics state.
      wire: (m,) [mm] wire length set by the winding motors.
      tension: (m,) [N] last noise-free tension (held when physics breaks).
      ok: () bool, False once physics went non-finite (state frozen from then on).
    """

    data: mjx.Data
    wire: Array
    tension: Array
    ok: Array


class Extras(NamedTuple):
    """Per-control-step diagnostics (per arm) for attributing danger to a cause.

    torso_contact: link-body interference (any non-foam contact pair penetrating) [bool].
    foam_contact: foam covers touching (any ``foam*`` pair penetrating) [bool].
    pulley_jam: some elastic unit pressed into its pulley (jam force > 1 N) [bool].
    joint_limit: some joint beyond the ACTUAL arm's range (limit constraint active) [bool].
    finite: physics state finite; False from the first non-finite step on [bool]. With
      ``impl="warp"`` also False once contacts or constraint rows overflowed MuJoCo Warp's
      buffers (``ArmConfig.warp_max_arms``): dropped contacts never pass silently. The
      contact buffer is shared, so its overflow flags (and freezes) every arm of the batch.
    tension_true: (m,) [N] noise-free tension at the end of the period.
    peak_tension: [N] max tension over substeps and muscles.
    torso_force, foam_force: [N] max normal force of those contacts over the period.
    jam_force: [N] max pulley-jam force over the period.
    """

    torso_contact: Array
    foam_contact: Array
    pulley_jam: Array
    joint_limit: Array
    finite: Array
    tension_true: Array
    peak_tension: Array
    torso_force: Array
    foam_force: Array
    jam_force: Array


@dataclasses.dataclass(frozen=True)
class Arm:
    """Everything a closed loop needs about one simulated arm type.

    Attributes:
      plant: `dan_jax.plant.Plant` (``init(key, model)``, ``step(key, cmd, state, model)``).
      model: nominal ``mjx.Model`` of the plant's backend (``ArmConfig.impl``; the geometric
        model always uses a JAX-implementation copy).
      muscle: nominal `MuscleParams`.
      nominal: nominal `ArmModel` (``mjx`` + ``muscle``): the plant's model argument.
      mj_model: the compiled ``mujoco.MjModel`` (muscle motors in place).
      geometric: `dan_jax.plant.GeometricModel` over the nominal model.
      fns: `sims.geometric.GeometricFns` (path lengths, moment arms, holding tensions).
      info: static index data; muscle_names, joint_names: names in order.
      theta0: (n,) [rad] initial posture; wire0: (m,) [mm] its wire lengths.
      impl: the physics backend the plant steps with (``ArmConfig.impl`` resolved).
    """

    plant: Plant
    model: mjx.Model
    muscle: muscle_lib.MuscleParams
    nominal: ArmModel
    mj_model: mujoco.MjModel
    geometric: GeometricModel
    fns: geo.GeometricFns
    info: ArmInfo
    muscle_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    theta0: Array
    wire0: Array
    impl: str = "jax"


def _contact_diag(info: ArmInfo, d: mjx.Data) -> tuple[Array, Array]:
    """Max normal force [N] of body (torso/waist) and of foam contacts, penetrating only."""
    c = d._impl.contact
    if c.dist.shape[0] == 0:
        z = jnp.zeros(())
        return z, z
    foam = jnp.zeros(c.dist.shape, bool)
    for g in info.foam_geoms:  # static, tiny
        foam = foam | (c.geom1 == g) | (c.geom2 == g)
    force = jnp.where(c.dist < 0.0, jnp.abs(d._impl.efc_force[c.efc_address]), 0.0)
    touching = c.dist < 0.0
    # a penetrating contact with (numerically) zero force still counts as touching
    force = jnp.where(touching, jnp.maximum(force, 1e-3), 0.0)
    return jnp.max(jnp.where(foam, 0.0, force)), jnp.max(jnp.where(foam, force, 0.0))


def _contact_diag_warp(info: ArmInfo, d: mjx.Data) -> tuple[Array, Array]:
    """`_contact_diag` for MuJoCo Warp data (one arm inside ``vmap``).

    The contact buffer (``contact__*``) is shared by all arms of a batch and carries no arm
    index inside ``vmap``; the constraint rows are per arm. So: this arm's contact rows
    (``efc_type``, first ``nefc``), their contact ids ``efc_id`` into the shared buffer
    (geoms, distance), and their force ``efc_force``. Exact for condim-1 contacts (all pairs
    of the built-in arm); for cones the largest row, like the JAX path's first row.
    """
    w = d._impl
    njmax = w.efc__type.shape[0]
    if njmax == 0 or w.contact__dist.shape[0] == 0:  # static: no contact rows possible
        z = jnp.zeros(())
        return z, z
    row = jnp.arange(njmax) < w.nefc
    con = row & functools.reduce(jnp.logical_or, [w.efc__type == t for t in _CONTACT_EFC_TYPES])
    cid = jnp.clip(w.efc__id, 0, w.contact__dist.shape[0] - 1)
    geom = w.contact__geom[cid]  # (njmax, 2)
    touching = con & (w.contact__dist[cid] < 0.0)
    foam = jnp.zeros((njmax,), bool)
    for g in info.foam_geoms:  # static, tiny
        foam = foam | (geom[:, 0] == g) | (geom[:, 1] == g)
    force = jnp.where(touching, jnp.maximum(jnp.abs(w.efc__force), 1e-3), 0.0)
    return (jnp.max(jnp.where(foam, 0.0, force), initial=0.0), jnp.max(jnp.where(foam, force, 0.0), initial=0.0))


def _sparse_rows(rownnz, rowadr, colind) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(entry, row, column) indices of a MuJoCo row-sparse matrix (static numpy)."""
    rownnz, rowadr, colind = (np.asarray(a, np.int64) for a in (rownnz, rowadr, colind))
    k = np.concatenate([np.arange(a, a + n) for a, n in zip(rowadr, rownnz)] + [np.zeros(0, np.int64)])
    r = np.repeat(np.arange(len(rownnz)), rownnz)
    return k.astype(np.int32), r.astype(np.int32), colind[k].astype(np.int32)


def _specializer(nominal: mjx.Model, traced: tuple[str, ...]):
    """``model.mjx -> mjx.Model`` with only the ``traced`` fields taken from the argument.

    The other fields are the nominal model's, closed over as compile-time constants. A
    concrete (non-traced) argument whose constant fields differ from the nominal raises,
    so a change that the plant would ignore never passes silently outside jit.
    """
    names = [f.name for f in dataclasses.fields(nominal) if f.name not in ("_impl",)]
    const = [n for n in names if n not in traced and isinstance(getattr(nominal, n), jax.Array)]

    def specialize(mx: mjx.Model) -> mjx.Model:
        for n in const:
            v = getattr(mx, n)
            if v is getattr(nominal, n) or isinstance(v, jax.core.Tracer):
                continue
            if v.shape != getattr(nominal, n).shape or not np.array_equal(
                np.asarray(v), np.asarray(getattr(nominal, n)), equal_nan=True
            ):
                raise ValueError(
                    f"mjx.Model.{n} differs from the nominal model but is compiled "
                    f"in as a constant; add it to ArmConfig.traced_fields"
                )
        return nominal.tree_replace({n: getattr(mx, n) for n in traced})

    return specialize


def make_plant(
    info: ArmInfo,
    data0: mjx.Data,
    theta0: Array,
    wire0: Array,
    jnt_limited: np.ndarray,
    nominal: mjx.Model,
    traced: tuple[str, ...],
    impl: str = "jax",
) -> Plant:
    """Build the plant's pure ``init``/``step`` for arms described by ``info``.

    ``impl`` is ``nominal``'s backend (``"jax"`` or ``"warp"``, see the module docstring);
    ``data0`` must come from the same backend.
    """
    if impl not in ("jax", "warp"):
        raise ValueError(f"impl must be 'jax' or 'warp', got {impl!r}")
    warp = impl == "warp"
    specialize = _specializer(nominal, traced)
    m_mus = info.n_muscles
    mt = np.asarray(info.muscle_tendon)
    pt = np.asarray(info.prox_tendon)
    jam_idx = np.asarray(info.jam_muscles, dtype=np.int32)
    adr = np.asarray(info.qpos_adr)
    limited = np.asarray(jnt_limited, bool)
    dt_sub = info.control_dt / info.substeps
    qpos0 = data0.qpos.at[adr].set(theta0)

    def init(key, model: ArmModel) -> ArmState:
        del key, model  # the initial posture is the same for every arm
        return ArmState(
            data=data0.replace(qpos=qpos0), wire=wire0, tension=jnp.zeros((m_mus,), jnp.float32), ok=jnp.array(True)
        )

    def substep(m: mjx.Model, p: muscle_lib.MuscleParams, cmd: Array, carry, _):
        d, wire = carry
        d = mjx.fwd_position(m, d)
        d = mjx.fwd_velocity(m, d)
        ten_len = d.ten_length * 1e3  # [mm]
        ten_vel = d._impl.ten_velocity * 1e3  # [mm/s]
        path, prox = ten_len[mt], ten_len[pt]
        new_wire = muscle_lib.motor_step(cmd, wire, path, prox, dt_sub, p)
        fr = muscle_lib.forces(path, ten_vel[mt], prox, ten_vel[pt], new_wire, (new_wire - wire) / dt_sub, p)
        ctrl = -jnp.concatenate([fr.elastic, fr.jam[jam_idx]])  # negative pulls
        d = d.replace(ctrl=ctrl)
        d = mjx.fwd_actuation(m, d)
        d = mjx.fwd_acceleration(m, d)
        if d._impl.efc_J.size:  # static: the model has constraint rows
            d = mjx.solve(m, d)
        else:
            d = d.replace(qacc=d.qacc_smooth)
        body_f, foam_f = _contact_diag(info, d)
        q = d.qpos[adr]
        beyond = (q < m.jnt_range[:, 0]) | (q > m.jnt_range[:, 1])
        at_limit = jnp.any(beyond & limited)
        d = mjx.implicit(m, d)
        diag = (fr.tension, jnp.max(fr.jam, initial=0.0), body_f, foam_f, at_limit)
        return (d, new_wire), diag

    if warp:  # static sparsity of the tendon Jacobian (MuJoCo Warp stores it row-sparse)
        w = nominal._impl
        ten_k, ten_r, ten_c = _sparse_rows(w.ten_J_rownnz, w.ten_J_rowadr, w.ten_J_colind)
        n_ten = int(np.asarray(w.ten_J_rownnz).shape[0])
        loss_bits = _warp_loss_bits()

    def substep_warp(m: mjx.Model, p: muscle_lib.MuscleParams, cmd: Array, carry, _):
        d, wire = carry
        # tendon lengths / Jacobian at the current state: no lag against the JAX path
        d = mjx.tendon(m, mjx.com_pos(m, mjx.kinematics(m, d)))
        ten_len = d.ten_length * 1e3  # [mm]
        ten_vel = jnp.zeros((n_ten,), d.qvel.dtype).at[ten_r].add(d._impl.ten_J[ten_k] * d.qvel[ten_c]) * 1e3  # [mm/s]
        path, prox = ten_len[mt], ten_len[pt]
        new_wire = muscle_lib.motor_step(cmd, wire, path, prox, dt_sub, p)
        fr = muscle_lib.forces(path, ten_vel[mt], prox, ten_vel[pt], new_wire, (new_wire - wire) / dt_sub, p)
        ctrl = -jnp.concatenate([fr.elastic, fr.jam[jam_idx]])  # negative pulls
        q = d.qpos[adr]
        beyond = (q < m.jnt_range[:, 0]) | (q > m.jnt_range[:, 1])
        at_limit = jnp.any(beyond & limited)
        # forward (position stage again, collision, actuation, solve) + implicitfast
        d = mjx.step(m, d.replace(ctrl=ctrl))
        body_f, foam_f = _contact_diag_warp(info, d)  # rows of this step's solve
        overflow = jnp.any((d._impl.overflow & loss_bits) != 0)
        diag = (fr.tension, jnp.max(fr.jam, initial=0.0), body_f, foam_f, at_limit, overflow)
        return (d, new_wire), diag

    def step(key, command, state: ArmState, model: ArmModel):
        command = jnp.asarray(command)
        if command.shape != (m_mus,):
            raise ValueError(
                f"command must have shape ({m_mus},) [mm] (one wire length per muscle), got {command.shape}"
            )
        m, p = specialize(model.mjx), model.muscle
        if warp:

            def body(c, x):
                return substep_warp(m, p, command, c, x)

            (d, wire), (ten, jam, body_f, foam_f, lim, overflow) = jax.lax.scan(
                body, (state.data, state.wire), None, length=info.substeps
            )
        else:

            def body(c, x):
                return substep(m, p, command, c, x)

            (d, wire), (ten, jam, body_f, foam_f, lim) = jax.lax.scan(
                body, (state.data, state.wire), None, length=info.substeps
            )
        tension = ten[-1]
        finite = (
            jnp.all(jnp.isfinite(d.qpos))
            & jnp.all(jnp.isfinite(d.qvel))
            & jnp.all(jnp.isfinite(wire))
            & jnp.all(jnp.isfinite(ten))
        )
        if warp:
            finite = finite & ~jnp.any(overflow)
        ok = state.ok & finite
        new = ArmState(data=d, wire=wire, tension=tension, ok=ok)
        if warp:
            # the contact buffer is shared by all arms: only per-arm fields may be selected
            # (`mjx.Data.where`), a plain tree_map would give it an arm axis
            held = jax.tree_util.tree_map(
                lambda a, b: jnp.where(ok, a, b), new.replace(data=()), state.replace(data=())
            )
            held = held.replace(data=d.where(~ok, state.data))
        else:
            held = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, state)
        held = held.replace(ok=ok)

        def safe(x):
            return jnp.where(ok, x, 0.0)

        extras = Extras(
            torso_contact=ok & (jnp.max(body_f) > 0.0),
            foam_contact=ok & (jnp.max(foam_f) > 0.0),
            pulley_jam=ok & (jnp.max(jam) > 1.0),
            joint_limit=ok & jnp.any(lim),
            finite=ok,
            tension_true=held.tension,
            peak_tension=safe(jnp.max(ten)),
            torso_force=safe(jnp.max(body_f)),
            foam_force=safe(jnp.max(foam_f)),
            jam_force=safe(jnp.max(jam)),
        )
        k_l, k_f = jax.random.split(key)
        length = held.wire + p.length_noise * jax.random.normal(k_l, (m_mus,))
        meas_t = held.tension + p.tension_noise * jax.random.normal(k_f, (m_mus,))
        meas = Measurement(length=length, tension=meas_t, theta=held.data.qpos[adr], extras=extras)
        return held, meas

    return Plant(init=init, step=step, n_muscles=m_mus, n_joints=info.n_joints, dt=info.control_dt)


def default_posture(lower: np.ndarray, upper: np.ndarray, joint_names) -> np.ndarray:
    """Initial posture [rad]: arm hanging with the elbow slightly flexed, clipped to limits."""
    theta = np.zeros(len(lower), np.float32)
    if "el_flex" in joint_names:
        theta[list(joint_names).index("el_flex")] = 0.5
    return np.clip(theta, lower, upper).astype(np.float32)


def nominal_muscle_params(info: ArmInfo, config: ArmConfig) -> muscle_lib.MuscleParams:
    """Nominal `MuscleParams` from the config (jam lengths from ``config.jam_lengths``)."""
    jl = np.full((info.n_muscles,), muscle_lib.NO_JAM, np.float32)
    for k in info.jam_muscles:
        jl[k] = config.jam_lengths[info.muscle_names[k]]
    p = muscle_lib.default_params(info.n_muscles, jam_length=jl, k_lin=config.k_lin, k_quad=config.k_quad)

    def f32(v):
        return jnp.asarray(v, jnp.float32)

    return p.replace(
        damping=config.damping * jnp.ones((info.n_muscles,), jnp.float32),
        k_jam=f32(config.k_jam),
        v_max=f32(config.v_max),
        f_max=f32(config.f_max),
        length_noise=f32(config.length_noise),
        tension_noise=f32(config.tension_noise),
    )


def _warp_loss_bits() -> int:
    """MuJoCo Warp overflow bits that mean dropped contacts / constraint rows.

    Not the solver's (line-search) iteration limits: the JAX path stops at them silently.
    """
    from mujoco.mjx.third_party.mujoco_warp._src.types import OverflowType as O

    return int(O.ALL & ~(O.ITERATIONS | O.LS_ITERATIONS | O.CONTACT_MATCH | O.TACTILE))


def _put_warp(mj_model: mujoco.MjModel, data_jax: mjx.Data, max_arms: int) -> tuple[mjx.Model, mjx.Data]:
    """MuJoCo Warp model and data of ``mj_model`` (``ArmConfig.impl == "warp"``).

    Capacity: per arm twice the JAX implementation's contacts (a capsule pair may touch at
    two points in MuJoCo Warp, at one in MJX-JAX) and constraint rows; the contact buffer
    serves ``max_arms`` arms. The broadphase keeps the bounding-sphere filter (``geom_rbound``
    is randomized with ``geom_size``) and drops the oriented-box one, whose ``geom_aabb`` is a
    constant of the nominal model and would go stale when ``geom_size`` is randomized.
    Only overflows that drop data are printed (not solver iteration limits, which the JAX
    path does not report either).
    """
    try:
        import mujoco.mjx.warp as mjxw
        import warp  # noqa: F401
        from mujoco.mjx.third_party import mujoco_warp  # noqa: F401
        from mujoco.mjx.third_party.mujoco_warp._src import types as mjwp_types
    except (ImportError, RuntimeError) as e:
        raise ImportError(
            "ArmConfig(impl='warp') needs NVIDIA Warp and MuJoCo Warp: `pip install warp-lang` "
            "(MuJoCo Warp ships inside mujoco-mjx as mujoco.mjx.third_party.mujoco_warp); or "
            f"use impl='jax'. Import failed: {e}"
        ) from e
    if not mjxw.WARP_INSTALLED:
        raise ImportError(
            "ArmConfig(impl='warp') needs warp-lang (`pip install warp-lang`); mujoco.mjx.warp could not import it"
        )
    ncon = int(data_jax._impl.contact.dist.shape[0])
    nefc = int(data_jax._impl.efc_J.shape[0])
    mx = mjx.put_model(mj_model, impl="warp")
    bf = mjwp_types.BroadphaseFilter
    opt_w = mx.opt._impl.replace(broadphase_filter=int(bf.PLANE | bf.SPHERE), warn_overflow=_warp_loss_bits())
    mx = mx.replace(opt=mx.opt.replace(_impl=opt_w))
    data0 = mjx.make_data(mj_model, impl="warp", naconmax=max(1, 2 * ncon * max_arms), njmax=max(1, 2 * nefc))
    return mx, data0


def resolve_impl(impl: str) -> str:
    """The backend ``ArmConfig.impl`` names: ``"auto"`` is ``"warp"`` on a GPU with warp-lang
    importable, else ``"jax"``; ``"jax"`` and ``"warp"`` are returned as they are."""
    if impl not in IMPLS:
        raise ValueError(f"ArmConfig.impl must be one of {IMPLS}, got {impl!r}")
    if impl != "auto":
        return impl
    if jax.default_backend() != "gpu":
        return "jax"  # MuJoCo Warp on the CPU is a kernel-compiling fallback, not faster
    try:
        import mujoco.mjx.warp as mjxw
    except (ImportError, RuntimeError):
        return "jax"
    return "warp" if mjxw.WARP_INSTALLED else "jax"


def make_arm(xml_path_or_spec: Any = None, config: ArmConfig = ArmConfig(), theta0=None) -> Arm:
    """Build an `Arm` from an MJCF (None: the built-in Musashi-like arm).

    Args:
      xml_path_or_spec: MJCF path, XML string, ``mujoco.MjSpec`` or None.
      config: build-time configuration (`sims.config.ArmConfig`).
      theta0: (n,) [rad] initial posture; default: arm hanging, elbow slightly flexed.

    Raises:
      ValueError: bad model (no tendons, unsupported joints), bad config or posture.
      ImportError: ``config.impl == "warp"`` but warp-lang / MuJoCo Warp cannot be imported.
    """
    impl = resolve_impl(config.impl)
    mj_model, info = prepare(xml_path_or_spec, config)
    mx = mjx.put_model(mj_model)
    data0 = jax.device_put(mjx.make_data(mx))
    nominal = nominal_muscle_params(info, config)
    lower, upper = geo.joint_limits(mj_model, config.limit_margin)
    fns = geo.make_geometric(mx, data0, info, nominal, config)  # always JAX: differentiated
    if impl == "warp":
        mx, data0 = _put_warp(mj_model, data0, config.warp_max_arms)
    if theta0 is None:
        theta0 = default_posture(lower, upper, info.joint_names)
    theta0 = np.asarray(theta0, np.float32)
    if theta0.shape != (info.n_joints,) or not np.all(np.isfinite(theta0)):
        raise ValueError(f"theta0 must be finite with shape ({info.n_joints},), got {theta0}")
    wire0 = jax.jit(fns.muscle_length)(jnp.asarray(theta0), jnp.float32(config.init_tension))
    wire0 = jax.device_put(jnp.asarray(wire0, jnp.float32))
    for f in config.traced_fields:
        if not isinstance(getattr(mx, f, None), jax.Array):
            raise ValueError(f"ArmConfig.traced_fields: {f!r} is not a jax.Array field of mjx.Model")
    plant = make_plant(
        info, data0, jnp.asarray(theta0), wire0, mj_model.jnt_limited, mx, tuple(config.traced_fields), impl=impl
    )
    return Arm(
        plant=plant,
        model=mx,
        muscle=nominal,
        nominal=ArmModel(mjx=mx, muscle=nominal, info=info),
        mj_model=mj_model,
        geometric=geo.geometric_model(fns, lower, upper, info),
        fns=fns,
        info=info,
        muscle_names=info.muscle_names,
        joint_names=info.joint_names,
        theta0=jnp.asarray(theta0),
        wire0=wire0,
        impl=impl,
    )
