"""The series-elastic muscle: a length-controlled wire in series with a nonlinear spring.

Physics (per muscle, lengths in [mm], forces in [N]):

* The winding motor sets the wire length ``l`` (what the robot measures as "muscle
  length"). The path from origin to insertion through via-points has length ``L(q)``
  (a MuJoCo spatial tendon). A wire-length calibration offset ``offset`` of the actual
  arm shifts it: the elastic unit is stretched by ``s = L(q) - l - offset``.
* The elastic unit (Musashi: a grommet) stiffens progressively::

      f_el(s) = k_lin * s + k_quad * s**2     for s > 0,  0 when slack (s <= 0)

  plus viscous damping ``damping * ds/dt`` while taut; total tension never pulls < 0.
* Inverse (for the geometric model): ``s(f) = 2 f / (k_lin + sqrt(k_lin**2 + 4 k_quad f))``,
  the stable root of the quadratic, valid also for ``k_quad -> 0``.
* Pulley jam (danger d): a muscle may run over a pulley at distance ``L_A(q)`` from its
  origin; its elastic unit sits on the distal segment ``L_B = L - L_A`` and occupies
  ``jam_length`` [mm] of it. When ``L_B - s < jam_length`` the unit is pulled against the
  pulley housing: the elastic stretch is capped at ``L_B - jam_length`` and the excess wire
  winding ``p = L_A + jam_length - l - offset > 0`` presses the unit into the housing with
  a stiff contact force ``k_jam * p``. The motor (and its load cell) feel
  ``f = f_el + k_jam * p``; the housing on the proximal segment carries the extra force,
  the distal segment only ``f_el``. Muscles without a pulley get ``jam_length = -1e3``.
* Motor: the wire length moves toward the command at most ``v_max`` [mm/s]; a motor at its
  force limit ``f_max`` is back-driven (pays out wire) so the static tension stays <= f_max.

Everything is a pure JAX function of explicit arrays, so it vmaps over muscles and arms
and every number is a traced, sweepable leaf.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

Array = jax.Array

NO_JAM = -1.0e3  # [mm] jam length of a muscle without pulley: never reached


@struct.dataclass
class MuscleParams:
    """Per-arm muscle parameters; every leaf has shape (m,) or () and is traced.

    Attributes:
      k_lin: (m,) [N/mm] linear stiffness of the elastic unit.
      k_quad: (m,) [N/mm^2] progressive (quadratic) stiffness.
      damping: (m,) [N s/mm] viscous damping of the elastic unit while taut.
      offset: (m,) [mm] wire-length calibration error of the actual arm (0 nominal).
      jam_length: (m,) [mm] length of the elastic unit that can jam in the pulley
        (``NO_JAM`` for muscles without a pulley).
      k_jam: () [N/mm] stiffness of the unit pressed against the pulley housing.
      v_max: () [mm/s] winding-motor speed limit.
      f_max: () [N] winding-motor force limit.
      length_noise: () [mm] std of the measured wire length noise.
      tension_noise: () [N] std of the measured tension noise.
    """

    k_lin: Array
    k_quad: Array
    damping: Array
    offset: Array
    jam_length: Array
    k_jam: Array
    v_max: Array
    f_max: Array
    length_noise: Array
    tension_noise: Array


def default_params(n_muscles: int, jam_length=None, k_lin: float = 8.0, k_quad: float = 2.0) -> MuscleParams:
    """Nominal muscles: 64 N at 4 mm, 280 N at 10 mm, 960 N at 20 mm stretch (grommet-like)."""
    ones = jnp.ones((n_muscles,), jnp.float32)
    jl = NO_JAM * ones if jam_length is None else jnp.asarray(jam_length, jnp.float32)

    def f32(v):
        return jnp.asarray(v, jnp.float32)

    return MuscleParams(
        k_lin=k_lin * ones,
        k_quad=k_quad * ones,
        damping=0.02 * ones,
        offset=0.0 * ones,
        jam_length=jl,
        k_jam=f32(300.0),
        v_max=f32(200.0),
        f_max=f32(1000.0),
        length_noise=f32(0.05),
        tension_noise=f32(1.0),
    )


def elastic_force(stretch_mm: Array, params: MuscleParams) -> Array:
    """Static elastic force [N] at stretch [mm]; 0 when slack, C1 at s = 0."""
    s = jnp.maximum(stretch_mm, 0.0)
    return params.k_lin * s + params.k_quad * s * s


def tension(stretch_mm: Array, stretch_rate: Array, params: MuscleParams) -> Array:
    """Tension [N] of the elastic unit: progressive spring + damping while taut, never < 0.

    Args:
      stretch_mm: (m,) [mm] elastic stretch ``L - l - offset``.
      stretch_rate: (m,) [mm/s] its time derivative.
      params: muscle parameters.
    """
    f = elastic_force(stretch_mm, params) + params.damping * stretch_rate
    return jnp.where(stretch_mm > 0.0, jnp.maximum(f, 0.0), 0.0)


def stretch_for_tension(f: Array, params: MuscleParams) -> Array:
    """Inverse static law: stretch [mm] that carries tension ``f`` [N] (f <= 0 -> 0)."""
    f = jnp.maximum(f, 0.0)
    k1, k2 = params.k_lin, params.k_quad
    return 2.0 * f / (k1 + jnp.sqrt(k1 * k1 + 4.0 * k2 * f))


class MuscleForces(NamedTuple):
    """What one muscle-law evaluation gives (all (m,))."""

    tension: Array  # [N] wire tension felt by the motor / load cell
    elastic: Array  # [N] force of the elastic unit on the distal segment
    jam: Array  # [N] extra force of the unit pressed into the pulley housing
    stretch: Array  # [mm] elastic stretch


def forces(
    path_mm: Array,
    path_rate: Array,
    prox_mm: Array,
    prox_rate: Array,
    wire_mm: Array,
    wire_rate: Array,
    params: MuscleParams,
) -> MuscleForces:
    """Muscle forces from path lengths and wire state, including the pulley jam.

    Args:
      path_mm, path_rate: (m,) [mm], [mm/s] full path length L(q) and its rate.
      prox_mm, prox_rate: (m,) proximal (origin -> pulley) segment L_A(q) and its rate
        (any value for muscles without pulley; ``jam_length`` disables them).
      wire_mm, wire_rate: (m,) [mm], [mm/s] wire length and winding rate.
      params: muscle parameters.
    """
    free = path_mm - wire_mm - params.offset  # stretch if nothing jams
    cap = path_mm - prox_mm - params.jam_length  # max stretch before the unit hits the pulley
    jammed = free > cap
    stretch = jnp.minimum(free, cap)
    rate = jnp.where(jammed, path_rate - prox_rate, path_rate - wire_rate)
    f_el = tension(stretch, rate, params)
    pen = free - cap  # [mm] how far the wire pulls the unit into the housing
    f_jam = jnp.where(jammed, jnp.maximum(params.k_jam * pen + params.damping * (prox_rate - wire_rate), 0.0), 0.0)
    return MuscleForces(tension=f_el + f_jam, elastic=f_el, jam=f_jam, stretch=stretch)


def motor_step(cmd_mm: Array, wire_mm: Array, path_mm: Array, prox_mm: Array, dt: float, params: MuscleParams) -> Array:
    """Next wire length [mm]: move toward the command at <= v_max, back-driven at f_max.

    The force limit is applied exactly on the static law: the wire is paid out to the
    shortest length whose static tension is <= f_max (unjammed or jammed branch).
    """
    step = jnp.clip(cmd_mm - wire_mm, -params.v_max * dt, params.v_max * dt)
    wire = wire_mm + step
    # shortest wire allowed by the force limit, unjammed branch
    l_free = path_mm - params.offset - stretch_for_tension(params.f_max, params)
    jam_at = prox_mm + params.jam_length - params.offset  # wire length where jam starts
    cap = path_mm - prox_mm - params.jam_length
    f_cap = elastic_force(cap, params)
    l_jam = jam_at - jnp.maximum(params.f_max - f_cap, 0.0) / params.k_jam
    l_min = jnp.where(l_free >= jam_at, l_free, l_jam)
    return jnp.maximum(wire, l_min)
