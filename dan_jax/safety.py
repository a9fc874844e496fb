"""Safety mechanism: relax a muscle whose tension passes a threshold (paper Sec. III-B).

Per muscle, with ``d = |f - f_thre|``::

    f > f_thre:  dl_t = dl_{t-1} + max(-C_minus d, min(C_gain d - dl_{t-1}, C_plus d))
    otherwise:   dl_t = dl_{t-1} + max(-C_minus d, min(0    - dl_{t-1}, C_plus d))

and the robot receives ``l_ref + dl_t`` [mm]. Relaxation grows by at most
``C_plus d`` per step towards ``C_gain d`` while the tension is too high, and
decays by at most ``C_minus d`` per step back to 0 once it is not. ``dl`` never
goes negative, so the mechanism only ever lengthens a command.

Fail-safe: a non-finite tension reading is replaced by ``params.f_fault`` (> f_thre),
so a broken sensor relaxes the muscle, and a finite reading is clipped to the sensor's
full scale ``[-f_clip, f_clip]``, so one absurd spike cannot throw the command metres
away (nor a huge negative one drop all relaxation at once). Hence, whatever the
readings, ``0 <= dl <= c_gain * (f_clip - f_thre)`` [mm] and the command is finite
whenever ``l_ref`` is.

Example::

    >>> import jax.numpy as jnp
    >>> from dan_jax import safety, SafetyParams
    >>> s = safety.init(2)
    >>> s, info = safety.step(s, jnp.array([250.0, 50.0]), SafetyParams())
    >>> info.dl.tolist()  # [mm]: 0.003 mm/N * 50 N on the first muscle
    [0.15000000596046448, 0.0]
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from dan_jax.params import SafetyParams


class SafetyState(NamedTuple):
    dl: jax.Array  # (m,) [mm] relaxation added to the command


class SafetyInfo(NamedTuple):
    dl: jax.Array  # (m,) [mm] relaxation after this step
    active: jax.Array  # (m,) bool, dl > 0: the paper's danger condition per muscle
    over: jax.Array  # (m,) bool, tension above f_thre (or non-finite)
    tension: jax.Array  # (m,) [N] the tension used (after the fail-safe substitution and clip)


def init(n_muscles: int, dtype=jnp.float32) -> SafetyState:
    """No relaxation on any of ``n_muscles`` muscles."""
    return SafetyState(dl=jnp.zeros((n_muscles,), dtype))


def step(state: SafetyState, tension: jax.Array, params: SafetyParams) -> tuple[SafetyState, SafetyInfo]:
    """One control period of the safety mechanism.

    Args:
      state: previous relaxation.
      tension: (m,) [N] measured tension.
      params: thresholds and gains (traced, so vmappable).
    """
    if jnp.shape(tension) != state.dl.shape:
        raise ValueError(f"tension must have shape {state.dl.shape} [N] (one per muscle), got {jnp.shape(tension)}")
    finite = jnp.isfinite(tension)
    f = jnp.where(finite, jnp.clip(tension, -params.f_clip, params.f_clip), params.f_fault).astype(state.dl.dtype)
    over = f > params.f_thre
    d = jnp.abs(f - params.f_thre)
    target = jnp.where(over, params.c_gain * d, 0.0)
    delta = jnp.maximum(-params.c_minus * d, jnp.minimum(target - state.dl, params.c_plus * d))
    dl = state.dl + delta
    return SafetyState(dl=dl), SafetyInfo(dl=dl, active=dl > 0.0, over=over, tension=f)


def command(l_ref: jax.Array, state: SafetyState) -> jax.Array:
    """The length sent to the robot: ``l_ref + dl`` [mm]."""
    return l_ref + state.dl


def run(state: SafetyState, tensions: jax.Array, params: SafetyParams) -> tuple[SafetyState, SafetyInfo]:
    """Open-loop ``lax.scan`` of :func:`step` over a (T, m) tension sequence."""
    if tensions.ndim != 2 or tensions.shape[1] != state.dl.shape[0]:
        raise ValueError(f"tensions must be (T, {state.dl.shape[0]}), got {tensions.shape}")
    return jax.lax.scan(lambda s, f: step(s, f, params), state, tensions)


def run_closed(
    plant: Callable,
    l_refs: jax.Array,
    state: SafetyState,
    plant_state,
    params: SafetyParams,
    tension0: jax.Array | None = None,
):
    """Closed-loop ``lax.scan``: the safety mechanism drives a plant.

    Each step sends ``l_ref_t + dl`` and reads back the tension; the relaxation
    for step ``t`` is computed from the tension measured after step ``t - 1``.

    Args:
      plant: ``(plant_state, command[m] [mm]) -> (plant_state, tension[m] [N])``.
      l_refs: (T, m) [mm] target lengths.
      state, plant_state: initial carries.
      params: safety parameters.
      tension0: (m,) [N] tension before the first step (zeros by default).

    Returns:
      ``((state, plant_state), (commands, tensions, infos))`` with per-step arrays.
    """
    if l_refs.ndim != 2 or l_refs.shape[1] != state.dl.shape[0]:
        raise ValueError(f"l_refs must be (T, {state.dl.shape[0]}), got {l_refs.shape}")
    f0 = jnp.zeros_like(state.dl) if tension0 is None else tension0

    def body(carry, l_ref):
        s, ps, f_prev = carry
        s, info = step(s, f_prev, params)
        cmd = command(l_ref, s)
        ps, f = plant(ps, cmd)
        return (s, ps, f), (cmd, f, info)

    (state, plant_state, _), out = jax.lax.scan(body, (state, plant_state, f0), l_refs)
    return (state, plant_state), out
