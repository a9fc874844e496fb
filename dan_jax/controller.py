"""The controller a robot's driver calls once per control period (8 ms), for one arm.

:mod:`dan_jax.loop` runs the whole system with the plant *inside* ``jit``; a real
robot's driver does I/O and cannot be traced. This module is the other half: a pure,
jitted ``step(state, l_ref, tension, params) -> (state, sent, info)`` that the driver
calls with the newest measured tension (and, for a DAN that sees the wire travel, the
newest measured wire lengths: ``wire=``), built from the same pieces as
:func:`dan_jax.loop.make_step` (:func:`dan_jax.loop.propose`, :func:`~dan_jax.loop.sense`,
:func:`~dan_jax.loop.learn`), so that both send the same commands for the same
measurements (tested bit for bit on a replayed toy plant).

One call, with the tension ``f`` measured after the previous command was applied:

1. **sense** — the safety mechanism reacts to ``f``; the danger label ``p`` it gives
   belongs to the *previous* command;
2. **learn** — the learner sees ``(l_target_prev, p)`` with the prediction made when
   ``l_target_prev`` was chosen (``schedule="sync"``: the update runs here, the paper;
   ``"async"``: the datum is only buffered and :class:`dan_jax.driver.AsyncLearner`
   trains beside the loop);
3. **modify** — the new target ``l_target`` for ``l_ref`` (if ``modify``), searched from
   the previous target, with the network after step 2;
4. **send** — ``sent = l_target + dl``, the relaxation from ``f``.

This is the order of :func:`dan_jax.loop.make_step`, which interleaves the same pieces
around its physics call: there the relaxation sent at step ``t`` comes from the tension
measured at the end of step ``t - 1``, and the label of step ``t`` from the tension
measured after command ``t``; here that label arrives with the next call, so the state
keeps the previous target and its prediction to pair with it. The first call labels
nothing (no command has been sent yet) but still runs the safety mechanism on its
reading.

Fail-safe: a non-finite or out-of-range tension relaxes that muscle and gives the
learner no datum (as in the closed loop); a non-finite ``l_ref`` holds the previous
target (fault bit :data:`dan_jax.faults.COMMAND_INVALID`), so ``sent`` is finite
whenever one finite target has been seen (give :func:`init` the robot's current
lengths as ``l_current`` and it always is).

Example::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import controller, network
    >>> v = network.init(jax.random.key(0), 3, l_mean=jnp.full(3, 300.0), l_scale=jnp.full(3, 20.0))
    >>> s = controller.init(jax.random.key(1), v, 3, l_current=jnp.full(3, 300.0))
    >>> s, sent, info = controller.step(s, jnp.full(3, 301.0), jnp.array([10.0, 250.0, 10.0]))
    >>> [round(x, 2) for x in sent.tolist()]  # 0.003 mm/N * 50 N on the loaded muscle
    [301.0, 301.15, 301.0]
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from dan_jax import checkpoint, faults, labels, loop, network, online, packing, safety
from dan_jax.loop import LoopConfig, LoopParams
from dan_jax.params import DANConfig

#: The controller's sweepable numbers are the loop's (``commands`` is unused here).
ControllerParams = LoopParams

SCHEDULES = ("sync", "async")
DAN_INPUTS = ("length", "length+tension", "length+tension+wire")


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Static switches of the controller (changing one recompiles).

    Attributes:
      learn: buffer the robot's danger labels and train the DAN online.
      modify: muscle-length modification (the paper's, in length space) before sending.
      label: ``(safety_info, reading) -> p`` danger label; ``reading`` has ``.tension``
        (m,) [N] and ``.extras`` (``fault``, ``sensor_fault``), no joint angles: a robot's
        controller does not know them.
      dan: network shape.
      schedule: ``"sync"``: the online update runs inside the step that keeps the datum
        (the paper; its worst case is the latency tail); ``"async"`` [ours]: the step only
        buffers and marks ``learner.pending``; :class:`dan_jax.driver.AsyncLearner` trains
        on a snapshot in a worker thread and swaps the weights in between periods.
      dan_input: ``"length"`` (the paper), ``"length+tension"`` [ours]: the DAN (2m
        inputs, :func:`dan_jax.network.with_tension`) sees the target and the reading the
        call got, or ``"length+tension+wire"`` [ours]: also the travel from the wire
        lengths the call got (3m inputs, :func:`dan_jax.network.with_wire`; the step then
        needs ``wire=``) (see :class:`dan_jax.loop.LoopConfig`).
      wire_reach: [mm] the clip of the wire travel (the winding motor's reach in one
        period), as :attr:`dan_jax.loop.LoopConfig.wire_reach`.
      modifier: ``None`` (the paper's modification) or a pluggable length-space search,
        as :attr:`dan_jax.loop.LoopConfig.modifier`.
    """

    learn: bool = True
    modify: bool = False
    label: Callable = labels.safety_active
    dan: DANConfig = DANConfig()
    schedule: str = "sync"
    dan_input: str = "length"
    modifier: Callable | None = None
    wire_reach: float = network.WIRE_REACH

    def __post_init__(self):
        if self.dan_input not in DAN_INPUTS:
            raise ValueError(f"ControllerConfig.dan_input must be one of {DAN_INPUTS}, got {self.dan_input!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"ControllerConfig.schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if not callable(self.label):
            raise ValueError(
                f"ControllerConfig.label must be a function (safety_info, reading) -> p, got {self.label!r}"
            )
        self.loop_config()  # the loop's own checks (e.g. of modifier), at construction

    def loop_config(self) -> LoopConfig:
        """The :class:`dan_jax.loop.LoopConfig` whose step this controller reproduces."""
        return LoopConfig(
            learn=self.learn,
            modify=self.modify,
            label=self.label,
            dan=self.dan,
            dan_input=self.dan_input,
            modifier=self.modifier,
            wire_reach=self.wire_reach,
        )


class ControllerState(NamedTuple):
    safety: safety.SafetyState  # relaxation from the newest reading
    learner: online.OnlineState  # DAN, optimizer state, buffer
    l_target: jax.Array  # (m,) [mm] target of the previous command (before relaxation); NaN if unknown
    p_pred: jax.Array  # () the DAN's prediction for l_target when it was chosen
    has_prev: jax.Array  # () bool, a command was sent: the next reading labels it
    t: jax.Array  # () int32 steps taken
    # (m,) [N] the reading l_target was chosen with, for a DAN on [l, f]; () for a length DAN
    f_prev: Any = ()
    # (m,) [mm] the wire lengths l_target was chosen with, for a DAN on [l, f, travel]; () otherwise
    w_prev: Any = ()


class Extras(NamedTuple):
    """What the driver knows about a reading beyond its value (see :mod:`dan_jax.loop`)."""

    fault: jax.Array  # () int32 the driver's own error bits (dan_jax.faults kinds), 0 healthy
    sensor_fault: jax.Array  # (m,) bool, readings the driver knows to be invalid


class Reading(NamedTuple):
    """The measurement a label function sees."""

    tension: jax.Array  # (m,) [N] as measured
    extras: Extras


class StepInfo(NamedTuple):
    label: jax.Array  # () danger label of the PREVIOUS command (NaN on the first call)
    fault: jax.Array  # () int32 fault bits of this call (faults kinds | READING_INVALID | COMMAND_INVALID)
    added: jax.Array  # () bool, the learner kept the previous command's datum
    updated: jax.Array  # () bool, the network was updated in this step (sync schedule)
    loss: jax.Array  # () update loss (NaN when none)
    pending: jax.Array  # () bool, a kept datum awaits an update (async schedule)
    p_ref: jax.Array  # () DAN's prediction for l_ref
    p_pred: jax.Array  # () DAN's prediction for l_target
    modified: jax.Array  # () bool, modification ran
    l_target: jax.Array  # (m,) [mm] the command before relaxation
    dl_max: jax.Array  # () [mm] largest relaxation
    tension_max: jax.Array  # () [N] largest tension used (after the fail-safe)
    ok: jax.Array  # () bool, sent is finite


def init(
    key: jax.Array, variables, n_muscles: int, params: ControllerParams = ControllerParams(), l_current=None
) -> ControllerState:
    """Initial state: no relaxation, empty buffer, the given (e.g. pretrained) DAN.

    Args:
      key: PRNG key of the learner (shuffling).
      variables: DAN variables (:func:`dan_jax.pretrain.pretrain`, or a DAN learned in
        simulation: see docs/robot.md).
      n_muscles: ``m``; the network takes ``m`` inputs, ``2m`` (lengths and tensions,
        for ``ControllerConfig(dan_input="length+tension")``) or ``3m`` (and wire travels,
        for ``"length+tension+wire"``).
      params: controller parameters (only ``online`` is read here).
      l_current: (m,) [mm] the robot's current commanded lengths: where the first
        modification search starts, what a non-finite first ``l_ref`` holds, and (for a
        wire DAN) the wire lengths assumed until a finite reading comes.
    """
    if not isinstance(n_muscles, int) or isinstance(n_muscles, bool) or n_muscles < 1:
        raise ValueError(f"n_muscles must be a positive int, got {n_muscles!r}")
    m_net = int(variables["norm"]["mean"].shape[-1])
    if m_net not in (n_muscles, 2 * n_muscles, 3 * n_muscles):
        raise ValueError(
            f"the DAN takes {m_net} inputs, but n_muscles={n_muscles} (a DAN takes m lengths, 2m: lengths and "
            "tensions, or 3m: and wire travels)"
        )
    if l_current is None:
        l0 = jnp.full((n_muscles,), jnp.nan, jnp.float32)
    else:
        l0 = jnp.asarray(l_current, jnp.float32)
        if l0.shape != (n_muscles,):
            raise ValueError(f"l_current must have shape ({n_muscles},) [mm], got {l0.shape}")
    return ControllerState(
        safety=safety.init(n_muscles),
        learner=online.init(key, variables, params.online),
        l_target=l0,
        p_pred=jnp.full((), jnp.nan, jnp.float32),
        has_prev=jnp.zeros((), bool),
        t=jnp.zeros((), jnp.int32),
        f_prev=jnp.zeros((n_muscles,), jnp.float32) if m_net > n_muscles else (),
        w_prev=l0 if m_net == 3 * n_muscles else (),
    )


def make_step(config: ControllerConfig = ControllerConfig()):
    """The pure, unjitted ``step(state, l_ref, tension, params, fault=None, sensor_fault=None,
    wire=None)`` for ``config``; :func:`step` is it jitted. Wrap it yourself to count traces or vmap it."""
    lc = config.loop_config()
    sync = config.schedule == "sync"
    with_f = config.dan_input in loop.READING_INPUTS
    with_w = config.dan_input == "length+tension+wire"

    def step_fn(
        state: ControllerState,
        l_ref,
        tension,
        params: ControllerParams = ControllerParams(),
        fault=None,
        sensor_fault=None,
        wire=None,
    ):
        m = state.l_target.shape[0]
        l_ref = jnp.asarray(l_ref, jnp.float32)
        tension = jnp.asarray(tension, jnp.float32)
        if l_ref.shape != (m,):
            raise ValueError(f"l_ref must have shape ({m},) [mm], one length per muscle, got {l_ref.shape}")
        if tension.shape != (m,):
            raise ValueError(f"tension must have shape ({m},) [N], one reading per muscle, got {tension.shape}")
        flags = jnp.zeros((m,), bool) if sensor_fault is None else jnp.asarray(sensor_fault, bool)
        if flags.shape != (m,):
            raise ValueError(f"sensor_fault must have shape ({m},) (bool per muscle), got {flags.shape}")
        code = jnp.zeros((), jnp.int32) if fault is None else jnp.asarray(fault, jnp.int32)
        if code.shape != ():
            raise ValueError(f"fault must be a scalar int bitmask, got shape {code.shape}")
        if with_f == isinstance(state.f_prev, tuple) or with_w == isinstance(state.w_prev, tuple):
            raise ValueError(
                "ControllerConfig(dan_input='length+tension') needs a state from controller.init with a 2m-input "
                "DAN (network.with_tension), 'length+tension+wire' one with a 3m-input DAN (network.with_wire), "
                f"and the DAN's input size fixes dan_input (this config: {config.dan_input!r})"
            )
        if with_w != (wire is not None):
            raise ValueError(
                "wire= (m,) [mm], the newest measured wire lengths, is what a DAN on the wire travel needs "
                "(ControllerConfig(dan_input='length+tension+wire')), and only it"
            )
        if with_w:
            wire = jnp.asarray(wire, jnp.float32)
            if wire.shape != (m,):
                raise ValueError(f"wire must have shape ({m},) [mm], one length per muscle, got {wire.shape}")
        # what the DAN saw when l_target was chosen
        x_prev = loop.dan_inputs(lc, state.l_target, None, state.f_prev, state.w_prev)

        # 1. sense: the label belongs to the previous command
        sensed = loop.sense(lc, state.safety, Reading(tension, Extras(code, flags)), params)

        # 2. learn from (previous target, its label); nothing to pair on the first call,
        # and the learner is left untouched then (its key included), as the closed loop's
        p_learn = jnp.where(state.has_prev, sensed.label_learn, jnp.nan)
        learner, added, updated, loss = loop.learn(
            lc, x_prev, p_learn, state.learner, params, state.p_pred, update=sync
        )
        if config.learn and sync:
            # a NaN label is never buffered, so only the key (split by every sync update call) needs keeping
            learner = learner._replace(key=jnp.where(state.has_prev, learner.key, state.learner.key))

        # 3. modify, with the network after this step's update; a non-finite l_ref holds the last target
        ref_ok = jnp.all(jnp.isfinite(l_ref))
        l_ref_used = jnp.where(ref_ok, l_ref, state.l_target)
        w = ()
        if with_w:
            # fail-safe: a length that is not finite keeps that muscle's last; none known yet: no travel
            w = loop._wire(wire, state.w_prev)
            w = jnp.where(jnp.isfinite(w), w, l_ref_used)
        l_target, p_ref, p_pred, modified = loop.propose(
            lc, learner.variables, l_ref_used, state.l_target, params, tension=sensed.info.tension, wire=w
        )

        # 4. send with the relaxation from this reading
        sent = safety.command(l_target, sensed.safety)
        fault_code = sensed.fault | jnp.where(ref_ok, 0, faults.COMMAND_INVALID).astype(jnp.int32)
        info = StepInfo(
            label=jnp.where(state.has_prev, sensed.label, jnp.nan),
            fault=fault_code,
            added=added,
            updated=updated,
            loss=loss,
            pending=learner.pending,
            p_ref=p_ref,
            p_pred=p_pred,
            modified=modified,
            l_target=l_target,
            dl_max=jnp.max(sensed.safety.dl),
            tension_max=jnp.max(sensed.info.tension),
            ok=jnp.all(jnp.isfinite(sent)),
        )
        new = ControllerState(
            safety=sensed.safety,
            learner=learner,
            l_target=l_target,
            p_pred=p_pred,
            has_prev=jnp.ones((), bool),
            t=state.t + 1,
            f_prev=sensed.info.tension if with_f else state.f_prev,
            w_prev=w if with_w else state.w_prev,
        )
        return new, sent, info

    return step_fn


_STEPS: dict = {}


def step(
    state: ControllerState,
    l_ref,
    tension,
    params: ControllerParams = ControllerParams(),
    config: ControllerConfig = ControllerConfig(),
    fault=None,
    sensor_fault=None,
    wire=None,
):
    """One control period (jitted once per config and input signature).

    Args:
      state: from :func:`init`, the previous call, or :func:`restore`.
      l_ref: (m,) [mm] the command the motion generator wants now.
      tension: (m,) [N] the newest measured tension (after the previous command).
      params: thresholds, gains, learning rates (traced).
      config: static switches.
      fault: () int the driver's error bits for this reading (0 or None: healthy).
      sensor_fault: (m,) bool readings the driver knows to be invalid (relaxed, not learned).
      wire: (m,) [mm] the newest measured wire lengths (the winding motors' encoders),
        for ``dan_input="length+tension+wire"`` only; a non-finite one keeps that
        muscle's last.

    Returns:
      ``(state, sent, info)``: ``sent`` (m,) [mm] goes to the robot now.
    """
    fn = _STEPS.get(config)
    if fn is None:
        fn = _STEPS[config] = jax.jit(make_step(config))
    return fn(state, l_ref, tension, params, fault, sensor_fault, wire)


class _PackedFns(NamedTuple):
    info_layout: packing.Layout
    # (state buffers, l_ref, tension, params buffers, fault, sensor_fault, wire) -> (buffers, sent, info buffers)
    step: Callable
    pack: Callable
    unpack: Callable
    learner: Callable
    replace: Callable


@functools.lru_cache(maxsize=32)
def _packed_fns(config: ControllerConfig, state_l: packing.Layout, params_l: packing.Layout, m: int) -> _PackedFns:
    """The jitted programs of one :class:`PackedStep` layout (cached: a second driver run compiles nothing)."""
    raw = make_step(config)

    def inner(sb, l_ref, tension, pb, fault, sensor_fault, wire):
        state, sent, info = raw(state_l.unpack(sb), l_ref, tension, params_l.unpack(pb), fault, sensor_fault, wire)
        return state_l.pack(state), sent, info

    buf = lambda layout: tuple(jax.ShapeDtypeStruct((n,), d) for n, d in zip(layout.sizes, layout.dtypes))  # noqa: E731
    f32 = jax.ShapeDtypeStruct((m,), jnp.float32)
    code, flags = jax.ShapeDtypeStruct((), jnp.int32), jax.ShapeDtypeStruct((m,), bool)
    w = f32 if config.dan_input == "length+tension+wire" else None
    info_l = packing.Layout.of(jax.eval_shape(inner, buf(state_l), f32, f32, buf(params_l), code, flags, w)[2])

    def step_fn(sb, l_ref, tension, pb, fault, sensor_fault, wire):
        sb, sent, info = inner(sb, l_ref, tension, pb, fault, sensor_fault, wire)
        return sb, sent, info_l.pack(info)

    def replace_fn(sb, fields):
        s = state_l.unpack(sb)
        return state_l.pack(s._replace(learner=s.learner._replace(**fields)))

    return _PackedFns(
        info_l,
        jax.jit(step_fn),
        jax.jit(state_l.pack),
        jax.jit(state_l.unpack),
        jax.jit(lambda sb: state_l.unpack(sb).learner),
        jax.jit(replace_fn),
    )


class PackedStep:
    """:func:`step` on a state held as a few flat buffers (:mod:`dan_jax.packing`): same commands, less dispatch.

    On a CPU a jitted call pays for every array it returns; the state's 41 leaves cost
    about 0.2 ms per period, more than the control law. This step takes and returns the
    state as one buffer per dtype (4) and the info as 3, and unpacks them inside ``jit``:
    the same arithmetic, so the same commands and states bit for bit
    (``tests/test_controller.py``). :func:`dan_jax.driver.run` uses it.

    Args:
      state: a state of the layout to run (:func:`init`, :func:`restore`); only its
        structure, shapes and dtypes are read.
      params: the controller's parameters, fixed for this object (make a new one to change them).
      config: static switches, as for :func:`step`.

    Example::

        >>> import jax, jax.numpy as jnp, numpy as np
        >>> from dan_jax import controller, network
        >>> v = network.init(jax.random.key(0), 3, l_mean=jnp.full(3, 300.0), l_scale=jnp.full(3, 20.0))
        >>> s = controller.init(jax.random.key(1), v, 3, l_current=jnp.full(3, 300.0))
        >>> fast = controller.PackedStep(s)
        >>> packed = fast.pack(s)
        >>> packed, sent, info = fast(packed, np.full(3, 301.0, np.float32), np.array([10.0, 250.0, 10.0], np.float32))
        >>> [round(x, 2) for x in np.asarray(sent).tolist()], int(fast.unpack(packed).t)  # 250 N > f_thre: relaxed
        ([301.0, 301.15, 301.0], 1)
        >>> bool(fast.info(info).added)  # host copies of StepInfo
        False
    """

    def __init__(
        self,
        state: ControllerState,
        params: ControllerParams = ControllerParams(),
        config: ControllerConfig = ControllerConfig(),
    ):
        if not isinstance(state, ControllerState):
            raise ValueError(f"PackedStep needs a ControllerState (controller.init), got {type(state).__name__}")
        self.config = config
        params = jax.tree.map(jnp.asarray, params)
        m = int(state.l_target.shape[0])
        self.state_layout = packing.Layout.of(state)
        self.params_layout = packing.Layout.of(params)
        fns = _packed_fns(config, self.state_layout, self.params_layout, m)
        self.info_layout = fns.info_layout
        self._step, self.pack, self.unpack, self.learner, self._replace = (
            fns.step,
            fns.pack,
            fns.unpack,
            fns.learner,
            fns.replace,
        )
        self._params = jax.device_put(self.params_layout.pack(params))
        self._no_fault = (jnp.zeros((), jnp.int32), jnp.zeros((m,), bool))

    def __call__(self, packed, l_ref, tension, fault=None, sensor_fault=None, wire=None):
        """One period: ``(packed, sent, info_buffers)``; decode the info with :meth:`info` after the write.
        ``wire`` (m,) [mm]: the measured wire lengths, for a wire DAN only (as :func:`step`)."""
        code, flags = self._no_fault
        return self._step(
            packed,
            l_ref,
            tension,
            self._params,
            code if fault is None else fault,
            flags if sensor_fault is None else sensor_fault,
            wire,
        )

    def info(self, buffers) -> StepInfo:
        """The step's :class:`StepInfo` as NumPy values (host copies: waits for the step)."""
        return self.info_layout.host(buffers)

    def replace_learner(self, packed, **fields):
        """``packed`` with the learner's ``fields`` replaced (e.g. an update's ``variables``)."""
        return self._replace(packed, fields)

    def warmup(self, packed, *field_sets: tuple) -> None:
        """Compile the step, the learner's extraction and the replacement of each set of learner
        fields (e.g. ``("pending",)``), before the robot starts."""
        l_target = self.unpack(packed).l_target
        wire = l_target if self.config.dan_input == "length+tension+wire" else None
        jax.block_until_ready(self(packed, l_target, jnp.zeros_like(l_target), wire=wire))
        learner = self.learner(packed)
        for fields in field_sets:
            jax.block_until_ready(self.replace_learner(packed, **{k: getattr(learner, k) for k in fields}))


def set_variables(state: ControllerState, variables) -> ControllerState:
    """Swap a network in (e.g. a DAN learned in simulation), keeping buffer and optimizer state."""
    old = jax.tree.structure(state.learner.variables)
    if jax.tree.structure(variables) != old:
        raise ValueError("variables do not have the structure of the controller's DAN")
    for a, b in zip(jax.tree.leaves(variables), jax.tree.leaves(state.learner.variables)):
        if jnp.shape(a) != jnp.shape(b):
            raise ValueError(f"variables' shapes differ from the controller's DAN: {jnp.shape(a)} vs {jnp.shape(b)}")
    return state._replace(learner=state.learner._replace(variables=variables))


def describe(config: ControllerConfig, n_muscles: int) -> dict:
    """JSON-able static description saved with a checkpoint (and compared on restore)."""
    label = getattr(config.label, "__qualname__", repr(config.label))
    return {
        "n_muscles": int(n_muscles),
        "learn": config.learn,
        "modify": config.modify,
        "label": label,
        "dan_hidden": list(config.dan.hidden),
        "schedule": config.schedule,
        # written only when not the paper's, so checkpoints from before the option still match
        **({"dan_input": config.dan_input} if config.dan_input != "length" else {}),
        **({"wire_reach": float(config.wire_reach)} if config.dan_input == "length+tension+wire" else {}),
        **({"modifier": getattr(config.modifier, "__qualname__", repr(config.modifier))} if config.modifier else {}),
    }


def save(
    directory, state: ControllerState, config: ControllerConfig = ControllerConfig(), metadata: dict | None = None
):
    """Write the whole controller state as ``<directory>/step_<t>`` (impure: file I/O).

    Uses :mod:`dan_jax.checkpoint` (orbax, fingerprint and SHA-256 digest). A complete
    checkpoint is never overwritten: saving twice at the same step raises
    ``FileExistsError`` and leaves the first one untouched. With the asynchronous
    learner, call :meth:`dan_jax.driver.AsyncLearner.finish` first so an update in
    flight is not lost.
    """
    meta = {"controller": describe(config, state.l_target.shape[0]), **(metadata or {})}
    return checkpoint.save(directory, int(state.t), state, meta)


def restore(
    directory,
    like: ControllerState,
    config: ControllerConfig | None = None,
    step: int | None = None,
    new_session: bool = True,
    l_current=None,
) -> ControllerState:
    """The latest (or given) saved state, shaped like ``like`` (e.g. a fresh :func:`init`).

    ``new_session`` (default): the robot restarted since the save, so the next reading
    is not the result of the saved last command: it labels nothing (the learner, its
    buffer and the relaxation are kept). ``l_current`` (m,) [mm]: the robot's lengths
    now, where the next modification search starts. ``new_session=False`` continues
    the saved period exactly (a replay or a simulation resumed bit for bit).

    Raises ``ValueError`` when the checkpoint's shapes differ (muscle count, buffer size,
    network widths) or, given ``config``, when it was written by a controller with
    other static switches; ``FileNotFoundError`` when there is none.
    """
    if config is not None:
        saved = checkpoint.metadata(directory, step).get("controller")
        want = describe(config, like.l_target.shape[0])
        # the schedule may change between runs: the state is the same for both
        keys = sorted(
            k for k in set(saved or {}) | set(want) if k != "schedule" and (saved or {}).get(k) != want.get(k)
        )
        if saved is not None and keys:
            raise ValueError(
                f"checkpoint in {directory} was written by another controller config "
                f"(differs in {keys}); refusing to restore it"
            )
    _, state = checkpoint.restore(directory, like, step)
    if new_session:
        state = state._replace(has_prev=jnp.zeros((), bool))
    if l_current is not None:
        l0 = jnp.asarray(l_current, jnp.float32)
        if l0.shape != state.l_target.shape:
            raise ValueError(f"l_current must have shape {state.l_target.shape} [mm], got {l0.shape}")
        state = state._replace(l_target=l0)
    return jax.device_put(state)


def latest_step(directory) -> int | None:
    """Step of the newest complete checkpoint in ``directory``, or None."""
    s = checkpoint.steps(directory)
    return s[-1] if s else None


__all__ = [
    "ControllerConfig",
    "ControllerParams",
    "ControllerState",
    "Extras",
    "PackedStep",
    "Reading",
    "StepInfo",
    "init",
    "latest_step",
    "make_step",
    "restore",
    "save",
    "set_variables",
    "step",
]
