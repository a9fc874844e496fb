"""Fault injection: wrap any plant so its sensors, motors and wires fail on purpose.

:func:`with_faults` turns a :class:`~dan_jax.plant.Plant` into another plant whose
``model`` is ``FaultModel(plant=<the inner model>, faults=FaultParams)``, so every
arm of a batch carries its own fault schedule and the faulted loop is the same
jitted, vmapped program as the healthy one (all fault numbers are traced leaves).
With no fault active the wrapper passes commands, keys and readings through
unchanged: the inner plant computes exactly what it would unwrapped.

Fault kinds (one bit each; a step's code is the OR of the active ones):

=================  =========================================================================
``SENSOR_STUCK``   tension reading frozen at its last healthy value (dropout, held)
``SENSOR_ZERO``    tension reading 0 N (dropout, zeroed)
``SENSOR_SPIKE``   reading + ``magnitude`` [N]
``SENSOR_NAN``     reading NaN
``SENSOR_INF``     reading +inf (``magnitude >= 0``) or -inf
``MOTOR_STUCK``    the motor holds the length it last applied; commands are ignored
``MOTOR_SLOW``     the applied length moves at most ``magnitude`` [mm] per control step
``WIRE_SLACK``     the wire slips ``magnitude`` [mm] out: the plant is sent
                   ``command + magnitude``, so the muscle goes slack
``PAYLOAD``        a load of ``magnitude`` (plant units) through the ``payload`` hook
=================  =========================================================================

A sudden payload needs physics the generic plant contract does not expose, so the
caller passes ``payload(model, load) -> model``: e.g. for a `sims` arm add ``load``
[kg] to the hand's ``mjx.Model.body_mass`` (a traced field), for the toy test plant
add a joint torque [N mm]. Without a hook ``PAYLOAD`` does nothing and is not reported.

The wrapper reports, in ``Measurement.extras`` (a :class:`FaultExtras`), the step's
fault code and the muscles whose reading it knows to be invalid (``sensor_fault``,
what a real driver's stuck-value or link-loss detector would flag); the closed loop
(:mod:`dan_jax.loop`) relaxes those muscles, records the code per arm and step and
keeps the datum away from the learner.

Faults come from a fixed-size **schedule** (``start``/``stop`` step, kind, muscle,
magnitude per slot: deterministic, for tests; :func:`schedule`) and from **random
episodes** (per kind a start probability per step, a duration and a magnitude: for
soak runs; :func:`random`). Both may be combined.

Example::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import faults
    >>> from dan_jax.plant import Measurement, Plant
    >>> spring = Plant(init=lambda k, m: (), n_muscles=2, n_joints=1,
    ...                step=lambda k, c, s, m: (s, Measurement(c, 40.0 * (300.0 - c), jnp.zeros(1))))
    >>> plant = faults.with_faults(spring)
    >>> fp = faults.schedule(2, [faults.Event(start=1, kind=faults.SENSOR_NAN, muscle=0)])
    >>> model = faults.FaultModel(plant=(), faults=fp)
    >>> s = plant.init(jax.random.key(0), model)
    >>> for _ in range(2):
    ...     s, meas = plant.step(jax.random.key(1), jnp.full(2, 295.0), s, model)
    >>> meas.tension.tolist(), int(meas.extras.fault) == faults.SENSOR_NAN
    ([nan, 200.0], True)
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dan_jax.plant import Plant

KINDS = (
    "SENSOR_STUCK",
    "SENSOR_ZERO",
    "SENSOR_SPIKE",
    "SENSOR_NAN",
    "SENSOR_INF",
    "MOTOR_STUCK",
    "MOTOR_SLOW",
    "WIRE_SLACK",
    "PAYLOAD",
)
N_KINDS = len(KINDS)
SENSOR_STUCK, SENSOR_ZERO, SENSOR_SPIKE, SENSOR_NAN, SENSOR_INF, MOTOR_STUCK, MOTOR_SLOW, WIRE_SLACK, PAYLOAD = (
    1 << i for i in range(N_KINDS)
)
SENSOR_KINDS = SENSOR_STUCK | SENSOR_ZERO | SENSOR_SPIKE | SENSOR_NAN | SENSOR_INF
#: Set by the closed loop itself (not by a plant): a reading was non-finite or beyond
#: the sensor's full scale (``SafetyParams.f_clip``).
READING_INVALID = 1 << 15
#: Set by :mod:`dan_jax.controller`: the driver's ``l_ref`` was non-finite; the previous
#: target was held instead.
COMMAND_INVALID = 1 << 14

#: Magnitude of random episodes per kind when none is given: spike [N], inf sign,
#: slow motor [mm/step] (6 mm/s), slack [mm]; payload has no plant-free default.
DEFAULT_MAGNITUDE = {"SENSOR_SPIKE": 300.0, "SENSOR_INF": 1.0, "MOTOR_SLOW": 0.05, "WIRE_SLACK": 30.0}


def names(code) -> list[str]:
    """The kinds set in a fault code, e.g. ``['SENSOR_NAN']`` (host side)."""
    code = int(code)
    out = [k for i, k in enumerate(KINDS) if code & (1 << i)]
    out += ["COMMAND_INVALID"] if code & COMMAND_INVALID else []
    return out + (["READING_INVALID"] if code & READING_INVALID else [])


@struct.dataclass
class FaultParams:
    """One arm's faults; every leaf is traced (stack along a leading axis for arms).

    Schedule slots (``K`` of them; an unused slot has ``kind = 0``):
      start, stop: (K,) int32 control steps; slot active for ``start <= t < stop``.
      kind: (K,) int32, one kind bit.
      muscle: (K,) int32 muscle index, or -1 for every muscle.
      magnitude: (K,) float32, in the kind's unit (see the module table).
    Random episodes (per kind, in :data:`KINDS` order):
      rate: (N_KINDS,) probability per control step that an episode starts while
        none of that kind runs.
      duration: (N_KINDS,) int32 [steps] episode length.
      scale: (N_KINDS,) float32 magnitude; each episode draws ``scale * U(0.5, 1.5)``
        (and a random sign for ``SENSOR_INF``) and one random muscle.
    """

    start: jax.Array
    stop: jax.Array
    kind: jax.Array
    muscle: jax.Array
    magnitude: jax.Array
    rate: jax.Array
    duration: jax.Array
    scale: jax.Array


class FaultModel(NamedTuple):
    """The wrapped plant's ``model``: the inner plant's model and the arm's faults."""

    plant: Any
    faults: FaultParams


class FaultState(NamedTuple):
    t: jax.Array  # () int32 control steps taken
    applied: jax.Array  # (m,) [mm] length the motor applied last step (before slack)
    has_applied: jax.Array  # () bool
    held: jax.Array  # (m,) [N] last healthy tension reading (what a stuck sensor shows)
    remaining: jax.Array  # (N_KINDS,) int32 steps left of each random episode
    muscle: jax.Array  # (N_KINDS,) int32 muscle of each random episode
    magnitude: jax.Array  # (N_KINDS,) float32 magnitude of each random episode


class FaultExtras(NamedTuple):
    fault: jax.Array  # () int32 OR of the active kinds' bits
    sensor_fault: jax.Array  # (m,) bool, readings known to be invalid (sensor kinds)
    muscles: jax.Array  # (m,) bool, muscles touched by any active fault
    command: jax.Array  # (m,) [mm] command the wrapper received
    applied: jax.Array  # (m,) [mm] what the inner plant was sent (motor faults, slack)
    tension_true: jax.Array  # (m,) [N] the inner plant's reading, before sensor faults
    finite: jax.Array  # () bool, the inner plant's physics is finite
    inner: Any  # the inner plant's extras


class Event(NamedTuple):
    """One scheduled fault (host side): ``kind`` from ``start`` for ``duration`` steps."""

    start: int
    kind: int
    muscle: int = -1
    duration: int = 1 << 30
    magnitude: float = 0.0
    arm: int = 0


def _params(n_arms, start, stop, kind, muscle, magnitude, rate, duration, scale) -> FaultParams:
    i32 = lambda x: jnp.asarray(x, jnp.int32)  # noqa: E731
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return FaultParams(
        start=i32(start),
        stop=i32(stop),
        kind=i32(kind),
        muscle=i32(muscle),
        magnitude=f32(magnitude),
        rate=f32(rate),
        duration=i32(duration),
        scale=f32(scale),
    )


def _kind_index(kind: int) -> int:
    if kind not in [1 << i for i in range(N_KINDS)]:
        raise ValueError(f"kind must be one fault bit of dan_jax.faults.KINDS, got {kind!r}")
    return int(kind).bit_length() - 1


def schedule(
    n_muscles: int, events: Sequence[Event] = (), n_arms: int | None = None, n_slots: int | None = None
) -> FaultParams:
    """Deterministic faults: one slot per event.

    Args:
      n_muscles: muscles of the plant (checks ``Event.muscle``).
      events: the faults; ``Event.arm`` picks the arm when ``n_arms`` is given.
      n_arms: None for one arm's params, else params with a leading arm axis.
      n_slots: schedule size (default: the largest number of events of one arm,
        at least 1). Equal sizes keep healthy and faulted runs one compiled program.
    """
    arms = 1 if n_arms is None else int(n_arms)
    per_arm = [[e for e in events if (e.arm if n_arms is not None else 0) == a] for a in range(arms)]
    if n_arms is None and any(e.arm != 0 for e in events):
        raise ValueError("Event.arm must be 0 when n_arms is None")
    if n_arms is not None and any(not 0 <= e.arm < arms for e in events):
        raise ValueError(f"Event.arm must be in [0, {arms}), got {[e.arm for e in events]}")
    k = max([len(p) for p in per_arm] + [1]) if n_slots is None else int(n_slots)
    if any(len(p) > k for p in per_arm):
        raise ValueError(f"n_slots={k} is fewer than the events of one arm")
    tab = np.zeros((arms, 5, k), np.float64)  # start, stop, kind, muscle, magnitude
    tab[:, 3, :] = -1
    for a, evs in enumerate(per_arm):
        for j, e in enumerate(evs):
            _kind_index(e.kind)
            if not -1 <= e.muscle < n_muscles:
                raise ValueError(f"Event.muscle must be -1 or in [0, {n_muscles}), got {e.muscle}")
            if e.start < 0 or e.duration < 1:
                raise ValueError(f"Event.start must be >= 0 and duration >= 1, got {e.start}, {e.duration}")
            if not np.isfinite(e.magnitude):
                raise ValueError(f"Event.magnitude must be finite, got {e.magnitude}")
            tab[a, :, j] = (e.start, min(e.start + e.duration, 2**31 - 1), e.kind, e.muscle, e.magnitude)
    z = np.zeros((arms, N_KINDS))
    out = _params(arms, tab[:, 0], tab[:, 1], tab[:, 2], tab[:, 3], tab[:, 4], z, np.ones_like(z), z)
    return jax.tree.map(lambda x: x[0], out) if n_arms is None else out


def random(
    rate,
    duration=100,
    magnitude: dict | None = None,
    n_arms: int | None = None,
    base: FaultParams | None = None,
    n_slots: int = 1,
) -> FaultParams:
    """Random fault episodes, e.g. for a soak run.

    Args:
      rate: per-step start probability, one float for every kind or a dict
        ``{kind name: p}`` (kinds left out never start).
      duration: [steps] episode length, one int or a dict by kind name.
      magnitude: dict by kind name; default :data:`DEFAULT_MAGNITUDE`. ``PAYLOAD``
        needs one (plant units) if its rate is > 0.
      n_arms: leading arm axis (None: one arm).
      base: schedule to combine with (its slots are kept).
    """

    def by_name(v, default):
        return {k: float(v) for k in KINDS} if not isinstance(v, dict) else {k: float(v.get(k, default)) for k in KINDS}

    for d in (rate, duration, magnitude):
        if isinstance(d, dict) and set(d) - set(KINDS):
            raise ValueError(f"unknown fault kind(s) {sorted(set(d) - set(KINDS))}; known: {KINDS}")
    r = by_name(rate, 0.0)
    du = by_name(duration, 100)
    mag = {**DEFAULT_MAGNITUDE, **(magnitude or {})}
    if r["PAYLOAD"] > 0 and "PAYLOAD" not in mag:
        raise ValueError("random(): a PAYLOAD rate needs magnitude={'PAYLOAD': load} in the plant's unit")
    if not all(0.0 <= v <= 1.0 for v in r.values()):
        raise ValueError(f"rate must be in [0, 1], got {r}")
    if not all(v >= 1 for v in du.values()):
        raise ValueError(f"duration must be >= 1 step, got {du}")
    rate_a = np.array([r[k] for k in KINDS])
    dur_a = np.array([int(du[k]) for k in KINDS])
    mag_a = np.array([float(mag.get(k, 0.0)) for k in KINDS])
    arms = 1 if n_arms is None else int(n_arms)
    if base is None:
        base = schedule(1, (), n_arms=arms, n_slots=n_slots)
    elif n_arms is None:
        base = jax.tree.map(lambda x: x[None], base)
    tile = lambda a: np.broadcast_to(a, (arms, N_KINDS))  # noqa: E731
    out = base.replace(
        rate=jnp.asarray(tile(rate_a), jnp.float32),
        duration=jnp.asarray(tile(dur_a), jnp.int32),
        scale=jnp.asarray(tile(mag_a), jnp.float32),
    )
    return jax.tree.map(lambda x: x[0], out) if n_arms is None else out


def none(n_arms: int | None = None, n_slots: int = 1) -> FaultParams:
    """No faults (same shapes as a one-slot schedule)."""
    return schedule(1, (), n_arms=n_arms, n_slots=n_slots)


def _active(fp: FaultParams, fs: FaultState, remaining, n_muscles: int):
    """Per kind and muscle: active (N_KINDS, m) bool and magnitude (N_KINDS, m)."""
    idx = jnp.arange(n_muscles)
    bits = 1 << jnp.arange(N_KINDS, dtype=jnp.int32)
    live = (fp.start <= fs.t) & (fs.t < fp.stop)  # (K,)
    on_muscle = (fp.muscle[:, None] < 0) | (fp.muscle[:, None] == idx[None, :])  # (K, m)
    slot = (
        live[:, None, None] & (fp.kind[:, None, None] == bits[None, :, None]) & on_muscle[:, None, :]
    )  # (K, kinds, m)
    on = jnp.any(slot, axis=0)
    mag = jnp.sum(jnp.where(slot, fp.magnitude[:, None, None], 0.0), axis=0)
    rnd = (remaining[:, None] > 0) & (fs.muscle[:, None] == idx[None, :])  # (kinds, m)
    return on | rnd, mag + jnp.where(rnd, fs.magnitude[:, None], 0.0)


def _draw(key, fp: FaultParams, fs: FaultState, n_muscles: int):
    """Start new random episodes; returns (remaining, muscle, magnitude) for this step."""
    k_start, k_muscle, k_mag, k_sign = jax.random.split(key, 4)
    idle = fs.remaining <= 0
    start = idle & (jax.random.uniform(k_start, (N_KINDS,)) < fp.rate)
    muscle = jax.random.randint(k_muscle, (N_KINDS,), 0, n_muscles)
    mag = fp.scale * jax.random.uniform(k_mag, (N_KINDS,), minval=0.5, maxval=1.5)
    sign = jnp.where(jax.random.bernoulli(k_sign, 0.5, (N_KINDS,)), 1.0, -1.0)
    mag = jnp.where(jnp.arange(N_KINDS) == KINDS.index("SENSOR_INF"), sign, mag)
    return (
        jnp.where(start, fp.duration, fs.remaining),
        jnp.where(start, muscle, fs.muscle),
        jnp.where(start, mag, fs.magnitude),
    )


def with_faults(plant: Plant, payload: Callable[[Any, jax.Array], Any] | None = None) -> Plant:
    """``plant`` with injected faults; its model is ``FaultModel(plant_model, FaultParams)``.

    Args:
      plant: any plant (the toy test plant, a `sims` MJX arm, a robot driver).
      payload: ``(model, load) -> model`` applying a load (plant units) to the
        inner model, for ``PAYLOAD`` faults; called every step (``load = 0`` when
        none is active, which must leave the model's values unchanged).

    The inner plant gets the same key it would unwrapped; the fault draws use a key
    folded from it, so a run without active faults is the unwrapped plant's run.
    """
    m = plant.n_muscles
    k = {name: i for i, name in enumerate(KINDS)}
    reported = jnp.asarray(
        [(1 << i) if (name != "PAYLOAD" or payload is not None) else 0 for i, name in enumerate(KINDS)], jnp.int32
    )

    def init(key, model: FaultModel):
        z = jnp.zeros((m,), jnp.float32)
        fs = FaultState(
            t=jnp.zeros((), jnp.int32),
            applied=z,
            has_applied=jnp.zeros((), bool),
            held=z,
            remaining=jnp.zeros((N_KINDS,), jnp.int32),
            muscle=jnp.zeros((N_KINDS,), jnp.int32),
            magnitude=jnp.zeros((N_KINDS,), jnp.float32),
        )
        return plant.init(key, model.plant), fs

    def step(key, command, state, model: FaultModel):
        inner_state, fs = state
        fp = model.faults
        command = jnp.asarray(command)
        remaining, muscle, magnitude = _draw(jax.random.fold_in(key, 0x5EED), fp, fs, m)
        on, mag = _active(fp, fs._replace(muscle=muscle, magnitude=magnitude), remaining, m)

        # Motor and wire: what the inner plant is actually sent.
        prev = jnp.where(fs.has_applied, fs.applied, command)
        slow = prev + jnp.clip(command - prev, -jnp.abs(mag[k["MOTOR_SLOW"]]), jnp.abs(mag[k["MOTOR_SLOW"]]))
        applied = jnp.where(on[k["MOTOR_STUCK"]], prev, jnp.where(on[k["MOTOR_SLOW"]], slow, command))
        sent = applied + jnp.where(on[k["WIRE_SLACK"]], mag[k["WIRE_SLACK"]], 0.0)
        inner_model = model.plant
        if payload is not None:
            load = jnp.max(jnp.where(on[k["PAYLOAD"]], mag[k["PAYLOAD"]], 0.0))
            inner_model = payload(inner_model, load)
        inner_state, meas = plant.step(key, sent, inner_state, inner_model)

        # Sensor: what the controller reads.
        true = meas.tension
        reading = jnp.where(on[k["SENSOR_STUCK"]], fs.held, true)
        held = reading
        reading = jnp.where(on[k["SENSOR_ZERO"]], 0.0, reading)
        reading = reading + jnp.where(on[k["SENSOR_SPIKE"]], mag[k["SENSOR_SPIKE"]], 0.0)
        reading = jnp.where(on[k["SENSOR_NAN"]], jnp.nan, reading)
        reading = jnp.where(on[k["SENSOR_INF"]], jnp.where(mag[k["SENSOR_INF"]] >= 0, jnp.inf, -jnp.inf), reading)

        any_on = jnp.any(on, axis=1)
        sensor = jnp.any(on[: k["SENSOR_INF"] + 1], axis=0)
        extras = FaultExtras(
            fault=jnp.sum(jnp.where(any_on, reported, 0)).astype(jnp.int32),
            sensor_fault=sensor,
            muscles=jnp.any(on & (reported[:, None] > 0), axis=0),
            command=command,
            applied=sent,
            tension_true=true,
            finite=jnp.asarray(getattr(meas.extras, "finite", True), bool),
            inner=meas.extras,
        )
        fs = FaultState(
            t=fs.t + 1,
            applied=applied,
            has_applied=jnp.ones((), bool),
            held=held,
            remaining=jnp.maximum(remaining - 1, 0),
            muscle=muscle,
            magnitude=magnitude,
        )
        return (inner_state, fs), meas._replace(tension=reading, extras=extras)

    return Plant(init=init, step=step, n_muscles=m, n_joints=plant.n_joints, dt=plant.dt)
