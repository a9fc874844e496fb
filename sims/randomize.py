"""Per-arm, seeded randomization of the actual arms (Playground style).

``randomize(model, keys, params) -> (batched_model, in_axes)`` returns an `ArmModel` whose
changed leaves carry a leading arm axis and an ``in_axes`` pytree with ``0`` exactly at
those leaves and ``None`` everywhere else, for ``jax.vmap(plant.step, in_axes=(0, 0, 0,
in_axes))``. Unchanged fields stay unbatched (one copy on device, no recompilation: only
``jax.Array`` leaves change, never the model's structure).

What differs between the geometric model and an actual arm (all physical):

* attachment / via-point sites moved by N(0, site_std) per coordinate -> moment arms and
  path lengths differ from g's: antagonists fight (danger a);
* wire-length calibration offsets N(0, wire_std) [mm] -> same, directly in length;
* elastic stiffness x lognormal(stiffness_log_std) per muscle (aging grommets);
* foam cover radius x U(foam_scale) -> sandwich at a different elbow angle (danger c);
* torso / waist radius x (1 + U(0, body_grow)) -> earlier link-body contact (danger b);
* pulley jam length + U(0, jam_shift) [mm] -> the unit jams earlier (danger d);
* joint frictionloss ~ U(friction), damping x U(damping_scale), payload U(payload) [kg]
  on the end-effector body.

Derived MuJoCo constants (``*_invweight0``, ``body_subtreemass``) are not recomputed; the
muscle law does not use them and the payload is small against the arm.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sims.arm import ArmModel

Array = jax.Array

#: mjx.Model fields that `randomize` batches.
MJX_FIELDS = ("site_pos", "geom_size", "geom_rbound", "body_mass", "dof_frictionloss", "dof_damping")
#: MuscleParams fields that `randomize` batches.
MUSCLE_FIELDS = ("k_lin", "k_quad", "offset", "jam_length")


@struct.dataclass
class RandomizeParams:
    """Spread of the actual arms around the nominal one (every number a traced leaf).

    Attributes:
      site_std: [m] std of attachment / via-point offsets, per coordinate.
      wire_std: [mm] std of wire-length calibration offsets.
      stiffness_log_std: std of log stiffness scale per muscle.
      foam_lo, foam_hi: foam-cover radius scale range.
      body_grow: max relative growth of torso / waist radius.
      jam_shift: [mm] max extra jam length of pulley muscles (U(0, jam_shift)).
      friction_lo, friction_hi: [N m] joint frictionloss range.
      damping_lo, damping_hi: joint damping scale range.
      payload: [kg] max payload on the end-effector body.
    """

    site_std: float = 0.0015
    wire_std: float = 1.5  # calibrated (docs/experiments/calibration.md): 1.0 gave 3 % danger
    stiffness_log_std: float = 0.3
    foam_lo: float = 0.8
    foam_hi: float = 1.5
    body_grow: float = 0.35
    jam_shift: float = 20.0
    friction_lo: float = 0.02
    friction_hi: float = 0.15
    damping_lo: float = 0.8
    damping_hi: float = 1.5
    payload: float = 0.3


def check_params(params: RandomizeParams) -> None:
    """Raise ValueError for non-finite or inverted ranges (concrete values only)."""
    for name in params.__dataclass_fields__:
        try:
            v = np.asarray(getattr(params, name))
        except jax.errors.TracerArrayConversionError:
            return  # traced sweep: checked where the concrete values were made
        if not np.all(np.isfinite(v)):
            raise ValueError(f"RandomizeParams.{name} must be finite, got {v}")
        if np.any(v < 0):
            raise ValueError(f"RandomizeParams.{name} must be >= 0, got {v}")
    for lo, hi in (("foam_lo", "foam_hi"), ("friction_lo", "friction_hi"), ("damping_lo", "damping_hi")):
        if getattr(params, lo) > getattr(params, hi):
            raise ValueError(f"RandomizeParams.{lo} > {hi}")


def _one(key: Array, model: ArmModel, params: RandomizeParams) -> dict:
    """New values of the randomized fields for one arm."""
    info, mx, mp = model.info, model.mjx, model.muscle
    ks = jax.random.split(key, 10)
    sites = np.asarray(info.muscle_sites, np.int32)
    site_pos = mx.site_pos.at[sites].add(params.site_std * jax.random.normal(ks[0], (len(sites), 3)))

    size, rbound = mx.geom_size, mx.geom_rbound
    foam = np.asarray(info.foam_geoms, np.int32)
    body = np.asarray(info.body_geoms, np.int32)
    if len(foam):
        r0 = size[foam, 0]
        r1 = r0 * jax.random.uniform(ks[1], (), minval=params.foam_lo, maxval=params.foam_hi)
        size, rbound = size.at[foam, 0].set(r1), rbound.at[foam].add(r1 - r0)
    if len(body):
        r0 = size[body, 0]
        r1 = r0 * (1.0 + params.body_grow * jax.random.uniform(ks[2], ()))
        size, rbound = size.at[body, 0].set(r1), rbound.at[body].add(r1 - r0)

    body_mass = mx.body_mass.at[info.ee_body].add(params.payload * jax.random.uniform(ks[3], ()))
    nv = mx.dof_damping.shape[0]
    friction = jax.random.uniform(ks[4], (nv,), minval=params.friction_lo, maxval=params.friction_hi)
    damping = mx.dof_damping * jax.random.uniform(ks[5], (nv,), minval=params.damping_lo, maxval=params.damping_hi)

    m = info.n_muscles
    scale = jnp.exp(params.stiffness_log_std * jax.random.normal(ks[6], (m,)))
    offset = mp.offset + params.wire_std * jax.random.normal(ks[7], (m,))
    jam = np.zeros((m,), np.float32)
    jam[list(info.jam_muscles)] = 1.0
    jam_length = mp.jam_length + jam * params.jam_shift * jax.random.uniform(ks[8], (m,))
    return dict(
        site_pos=site_pos,
        geom_size=size,
        geom_rbound=rbound,
        body_mass=body_mass,
        dof_frictionloss=friction,
        dof_damping=damping,
        k_lin=mp.k_lin * scale,
        k_quad=mp.k_quad * scale,
        offset=offset,
        jam_length=jam_length,
    )


def in_axes_for(model: ArmModel, mjx_fields=MJX_FIELDS, muscle_fields=MUSCLE_FIELDS):
    """``in_axes`` pytree: 0 at the named fields, None elsewhere."""

    def none(tree):
        return jax.tree_util.tree_map(lambda _: None, tree)

    ax_mjx = none(model.mjx).tree_replace({f: 0 for f in mjx_fields})
    ax_mus = none(model.muscle).replace(**{f: 0 for f in muscle_fields})
    return model.replace(mjx=ax_mjx, muscle=ax_mus)


def randomize(model: ArmModel, keys: Array, params: RandomizeParams = RandomizeParams()):
    """Randomized actual arms, one per key.

    Args:
      model: the nominal (unbatched) `ArmModel`, e.g. ``arm.nominal``.
      keys: (N, 2) PRNG keys (or typed keys of shape (N,)); equal keys give equal arms.
      params: spread of the randomization.

    Returns:
      ``(batched_model, in_axes)``: an `ArmModel` with the fields in `MJX_FIELDS` and
      `MUSCLE_FIELDS` batched along axis 0, and the matching ``in_axes``.
    """
    check_params(params)
    missing = set(MJX_FIELDS) - set(model.info.traced_fields)
    if missing:
        raise ValueError(
            f"the arm compiles {sorted(missing)} in as constants; build it with "
            f"ArmConfig(traced_fields=...) including them to randomize them"
        )
    keys = jnp.asarray(keys)
    if keys.ndim < 1 or keys.shape[0] == 0:
        raise ValueError(f"keys must have a leading arm axis, got shape {keys.shape}")
    new = jax.vmap(lambda k: _one(k, model, params))(keys)
    mjx_new = model.mjx.tree_replace({f: new[f] for f in MJX_FIELDS})
    mus_new = model.muscle.replace(**{f: new[f] for f in MUSCLE_FIELDS})
    return model.replace(mjx=mjx_new, muscle=mus_new), in_axes_for(model)


def stack(models: list[ArmModel], mjx_fields=MJX_FIELDS, muscle_fields=MUSCLE_FIELDS):
    """Batch hand-made arms (e.g. nominal with one cause changed) like `randomize` does."""
    base = models[0]
    mjx_new = base.mjx.tree_replace({f: jnp.stack([getattr(m.mjx, f) for m in models]) for f in mjx_fields})
    mus_new = base.muscle.replace(**{f: jnp.stack([getattr(m.muscle, f) for m in models]) for f in muscle_fields})
    return base.replace(mjx=mjx_new, muscle=mus_new), in_axes_for(base, mjx_fields, muscle_fields)
