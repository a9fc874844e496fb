"""Scripted commands that produce each danger cause (a-d) on the built-in arm, and controls.

Each `Case` is an arm (the nominal one with ONE physical property changed) and a joint
target that the command ramps to with the geometric model's ``g`` (target tension 20 N)
and holds. The paired "removed" case is the same command on an arm where that cause is
physically absent. Used by the tests, the renderer and as documentation of the causes.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sims import muscle as muscle_lib
from sims.arm import Arm, ArmModel


class Case(NamedTuple):
    name: str
    cause: str  # "antagonist", "torso", "foam", "pulley_jam", or "none"
    model: ArmModel
    target: np.ndarray  # (n,) [rad]


def with_fields(model: ArmModel, **fields) -> ArmModel:
    """Copy of ``model`` with mjx.Model or MuscleParams fields replaced by name."""
    mx, mp = model.mjx, model.muscle
    for k, v in fields.items():
        if k in mp.__dataclass_fields__:
            mp = mp.replace(**{k: jnp.asarray(v, jnp.float32)})
        else:
            mx = mx.tree_replace({k: jnp.asarray(v)})
    return model.replace(mjx=mx, muscle=mp)


def _scale_radius(model: ArmModel, geoms, scale=None, value=None) -> ArmModel:
    g = np.asarray(geoms, np.int32)
    size = np.asarray(model.mjx.geom_size).copy()
    rbound = np.asarray(model.mjx.geom_rbound).copy()
    r0 = size[g, 0].copy()
    size[g, 0] = r0 * scale if value is None else value
    rbound[g] += size[g, 0] - r0
    return with_fields(model, geom_size=size, geom_rbound=rbound)


# Joint targets [rad]: sh_flex, sh_abd, sh_rot, el_flex, fa_rot.
NEUTRAL = np.array([0.3, 0.3, 0.1, 0.8, 0.0], np.float32)
TORSO = np.array([-0.4, 0.0, 0.9, 2.0, 0.0], np.float32)  # forearm swung into the belly
DEEP_FLEX = np.array([0.3, 0.2, 0.0, 2.4, 0.0], np.float32)  # foam sandwiched
JAM_FLEX = np.array([0.3, 0.2, 0.0, 2.2, 0.0], np.float32)  # brachialis distal segment short


def danger_cases(arm: Arm) -> list[Case]:
    """Pairs (cause present, cause removed) for each danger a-d on the built-in arm."""
    nom, info = arm.nominal, arm.info
    idx = {n: i for i, n in enumerate(arm.muscle_names)}
    off = np.zeros(info.n_muscles, np.float32)
    off[[idx["delt_ant"], idx["delt_post"]]] = -12.0  # [mm] both wires 12 mm short
    fight = with_fields(nom, offset=off)
    jl = np.asarray(nom.muscle.jam_length).copy()
    jam = jl.copy()
    jam[idx["brachialis"]] = 80.0  # [mm] long unit: meets the pulley at ~2.2 rad
    nojam = jl.copy()
    nojam[idx["brachialis"]] = muscle_lib.NO_JAM
    return [
        Case("a_fight", "antagonist", fight, NEUTRAL),
        Case("a_removed", "none", nom, NEUTRAL),
        Case("b_contact", "torso", _scale_radius(nom, info.body_geoms, scale=1.1), TORSO),
        Case("b_removed", "none", _scale_radius(nom, info.body_geoms, value=0.005), TORSO),
        Case("c_thick_foam", "foam", _scale_radius(nom, info.foam_geoms, scale=1.5), DEEP_FLEX),
        Case("c_removed", "none", _scale_radius(nom, info.foam_geoms, value=0.0005), DEEP_FLEX),
        Case("d_jam", "pulley_jam", with_fields(nom, jam_length=jam), JAM_FLEX),
        Case("d_removed", "none", with_fields(nom, jam_length=nojam), JAM_FLEX),
    ]


def ramp_thetas(theta0, target, steps: int, ramp: int) -> np.ndarray:
    """(steps, n) [rad]: cosine ramp from theta0 to target over ``ramp`` steps, then hold."""
    s = np.clip(np.arange(steps) / max(ramp, 1), 0.0, 1.0)
    s = 0.5 - 0.5 * np.cos(np.pi * s)
    theta0, target = np.asarray(theta0), np.asarray(target)
    return (theta0[None] + s[:, None] * (target - theta0)[None]).astype(np.float32)


def ramp_commands(arm: Arm, targets, steps: int = 100, ramp: int = 50, f_target: float = 20.0) -> jax.Array:
    """(len(targets), steps, m) [mm] wire-length commands from ``g`` along cosine ramps."""
    th = np.stack([ramp_thetas(arm.theta0, t, steps, ramp) for t in targets])
    g = jax.jit(jax.vmap(arm.geometric.muscle_length, in_axes=(0, None)))
    flat = g(jnp.asarray(th.reshape(-1, th.shape[-1])), jnp.float32(f_target))
    return flat.reshape(th.shape[0], steps, -1)
