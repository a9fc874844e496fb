"""Turn any MJCF whose muscles are spatial tendons into a length-controlled arm model.

Conventions read from the MJCF (all optional except the tendons):

* every ``<spatial>`` tendon is a muscle, except tendons named ``<muscle>__jam``: those are
  the proximal (origin -> pulley) segment of ``<muscle>``, needed to simulate the pulley
  jam (see `sims.muscle`);
* ``<contact><pair>`` entries named ``foam*`` are soft foam covers (danger c); every other
  contact is link-body interference (danger b);
* joints must be hinges or slides (theta = qpos); their ranges are the ACTUAL arm's.

Whatever actuators the MJCF had are removed and replaced by one ``<motor tendon=...>`` per
muscle plus one per jam segment (ctrl = -force [N]; negative pulls), with no ctrl limits:
the muscle law (computed in JAX) is the only source of actuation.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import mujoco
import numpy as np

from sims.config import DEFAULT_XML, ArmConfig

JAM_SUFFIX = "__jam"


@dataclasses.dataclass(frozen=True)
class ArmInfo:
    """Static index data of a prepared arm (hashable: lives in pytree aux data).

    Attributes:
      muscle_names, joint_names: names in order.
      muscle_tendon: (m,) tendon id of each muscle's full path.
      prox_tendon: (m,) tendon id of the origin -> pulley segment (= muscle_tendon when the
        muscle has no pulley).
      jam_muscles: indices of muscles with a pulley (their jam actuators follow the m
        muscle actuators, in this order).
      muscle_sites: ids of the sites the muscle paths run through (attachment/via-points).
      foam_geoms: geoms of ``foam*`` pairs; body_geoms: static-body geoms of other pairs
        (torso, waist, ...), the interference that randomization may enlarge.
      qpos_adr: (n,) qpos address of each joint.
      ee_site: end-effector site id (-1: use ee_body).
      ee_body: body whose mass carries the payload (the end effector's body).
      substeps: physics substeps per control period; control_dt [s].
      traced_fields: ``mjx.Model`` fields the plant reads from its model argument.
    """

    muscle_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    muscle_tendon: tuple[int, ...]
    prox_tendon: tuple[int, ...]
    jam_muscles: tuple[int, ...]
    muscle_sites: tuple[int, ...]
    foam_geoms: tuple[int, ...]
    body_geoms: tuple[int, ...]
    qpos_adr: tuple[int, ...]
    ee_site: int
    ee_body: int
    substeps: int
    control_dt: float
    traced_fields: tuple[str, ...] = ()

    @property
    def n_muscles(self) -> int:
        return len(self.muscle_tendon)

    @property
    def n_joints(self) -> int:
        return len(self.qpos_adr)


def default_xml_path() -> str:
    """Path of the built-in Musashi-like arm."""
    return os.path.join(os.path.dirname(__file__), DEFAULT_XML)


def _to_spec(src: Any) -> mujoco.MjSpec:
    if src is None:
        src = default_xml_path()
    if isinstance(src, mujoco.MjSpec):
        return src.copy() if hasattr(src, "copy") else src
    if isinstance(src, str):
        if src.lstrip().startswith("<"):
            return mujoco.MjSpec.from_string(src)
        if not os.path.exists(src):
            raise ValueError(f"MJCF file not found: {src!r}")
        return mujoco.MjSpec.from_file(src)
    raise ValueError(f"expected an MJCF path, an XML string or an MjSpec, got {type(src)}")


def _check_config(cfg: ArmConfig) -> None:
    nums = {k: v for k, v in dataclasses.asdict(cfg).items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    nums.update({f"jam_lengths[{k}]": v for k, v in cfg.jam_lengths.items()})
    for k, v in nums.items():
        if not np.isfinite(v):
            raise ValueError(f"ArmConfig.{k} must be finite, got {v}")
    for k in ("timestep", "k_lin", "k_jam", "v_max", "f_max"):
        if getattr(cfg, k) <= 0:
            raise ValueError(f"ArmConfig.{k} must be > 0, got {getattr(cfg, k)}")
    for k in ("k_quad", "damping", "length_noise", "tension_noise", "limit_margin"):
        if getattr(cfg, k) < 0:
            raise ValueError(f"ArmConfig.{k} must be >= 0, got {getattr(cfg, k)}")
    if cfg.substeps < 1 or cfg.solver_iterations < 1:
        raise ValueError("ArmConfig.substeps and solver_iterations must be >= 1")


def prepare(src: Any = None, config: ArmConfig = ArmConfig()) -> tuple[mujoco.MjModel, ArmInfo]:
    """Compile an MJCF into a MuJoCo model with muscle motors, plus its static index info.

    Args:
      src: MJCF path, XML string, ``mujoco.MjSpec`` or None (built-in Musashi-like arm).
      config: build-time configuration.

    Raises:
      ValueError: no spatial tendons, unsupported joints, unknown jam muscle, bad config.
    """
    _check_config(config)
    spec = _to_spec(src)
    try:
        probe = spec.compile()
    except Exception as e:  # mujoco raises its own error type
        raise ValueError(f"MJCF does not compile: {e}") from e

    tnames = [probe.tendon(i).name for i in range(probe.ntendon)]
    spatial = [
        i
        for i in range(probe.ntendon)
        if probe.tendon_num[i] > 0 and int(probe.wrap_type[probe.tendon_adr[i]]) != int(mujoco.mjtWrap.mjWRAP_JOINT)
    ]
    muscles = [i for i in spatial if not tnames[i].endswith(JAM_SUFFIX)]
    if not muscles:
        raise ValueError("model has no spatial tendons: nothing to use as muscles")
    if any(not tnames[i] for i in muscles):
        raise ValueError("every muscle tendon needs a name")
    mnames = tuple(tnames[i] for i in muscles)

    jam_seg = {tnames[i][: -len(JAM_SUFFIX)]: i for i in spatial if tnames[i].endswith(JAM_SUFFIX)}
    for name in jam_seg:
        if name not in mnames:
            raise ValueError(f"jam segment {name + JAM_SUFFIX!r} names no muscle tendon")
    jam_muscles = tuple(k for k, n in enumerate(mnames) if n in jam_seg and n in config.jam_lengths)
    for name in config.jam_lengths:
        if name in mnames and name not in jam_seg:
            raise ValueError(
                f"ArmConfig.jam_lengths names {name!r} but the MJCF has no "
                f"tendon {name + JAM_SUFFIX!r} (its origin -> pulley segment)"
            )

    for j in range(probe.njnt):
        if int(probe.jnt_type[j]) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
            raise ValueError(
                f"joint {probe.joint(j).name!r} is not a hinge or slide; only hinge/slide skeletons are supported"
            )
    if probe.njnt == 0:
        raise ValueError("model has no joints")

    # Replace the actuators: one motor per muscle path, one per jam segment.
    for a in list(spec.actuators):
        spec.delete(a)
    targets = list(mnames) + [mnames[k] + JAM_SUFFIX for k in jam_muscles]
    for t in targets:
        spec.add_actuator(
            name="mus_" + t,
            target=t,
            trntype=mujoco.mjtTrn.mjTRN_TENDON,
            gainprm=[1.0] + [0.0] * 9,
            ctrllimited=mujoco.mjtLimited.mjLIMITED_FALSE,
        )
    spec.option.timestep = config.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON
    spec.option.iterations = config.solver_iterations
    spec.option.ls_iterations = config.ls_iterations
    m = spec.compile()

    # Damping / armature floors keep light DOFs (e.g. forearm rotation) stable at 2 ms.
    m.dof_damping[:] = np.maximum(m.dof_damping, config.min_joint_damping)
    m.dof_armature[:] = np.maximum(m.dof_armature, config.min_armature)

    name2t = {m.tendon(i).name: i for i in range(m.ntendon)}
    muscle_tendon = tuple(name2t[n] for n in mnames)
    prox = list(muscle_tendon)
    for k in jam_muscles:
        prox[k] = name2t[mnames[k] + JAM_SUFFIX]

    sites = set()
    for t in muscle_tendon:
        for w in range(m.tendon_adr[t], m.tendon_adr[t] + m.tendon_num[t]):
            if int(m.wrap_type[w]) == int(mujoco.mjtWrap.mjWRAP_SITE):  # attachments and via-points
                sites.add(int(m.wrap_objid[w]))

    foam, body = set(), set()
    for p in range(m.npair):
        pair = (int(m.pair_geom1[p]), int(m.pair_geom2[p]))
        if m.pair(p).name.startswith("foam"):
            foam.update(pair)
        else:
            body.update(g for g in pair if m.geom_bodyid[g] == 0)

    ee_site = -1
    if config.ee_site is not None:
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, config.ee_site)
        ee_site = int(sid)
    ee_body = int(m.site_bodyid[ee_site]) if ee_site >= 0 else m.nbody - 1

    info = ArmInfo(
        muscle_names=mnames,
        joint_names=tuple(m.joint(j).name for j in range(m.njnt)),
        muscle_tendon=muscle_tendon,
        prox_tendon=tuple(prox),
        jam_muscles=jam_muscles,
        muscle_sites=tuple(sorted(sites)),
        foam_geoms=tuple(sorted(foam)),
        body_geoms=tuple(sorted(body)),
        qpos_adr=tuple(int(m.jnt_qposadr[j]) for j in range(m.njnt)),
        ee_site=ee_site,
        ee_body=ee_body,
        substeps=config.substeps,
        control_dt=config.control_dt,
        traced_fields=tuple(config.traced_fields),
    )
    return m, info
