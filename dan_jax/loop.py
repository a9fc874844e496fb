"""The closed loop: one 8 ms control step of the paper's whole system, as a pure function.

One step, top to bottom (:func:`make_step`):

1. **command** — the random-motion generator gives ``l_ref`` (and the joint target
   it came from, for evaluation only);
2. **modify** — if enabled and ``h(l_ref) > 0.1``, search ``l_target`` from the
   previous command (:mod:`dan_jax.modify`; or, ``modify_space="joint"`` [ours], over
   the posture behind ``l_ref``); else ``l_target = l_ref``;
3. **safety** — send ``l_target + dl`` with the relaxation computed from the last
   measured tension;
4. **physics** — the plant advances one control period (all substeps);
5. **label** — the safety mechanism reacts to the new tension; ``p`` is the danger
   label (the paper's: ``dl > 0`` anywhere; any :mod:`dan_jax.labels` function);
6. **learn** — if enabled, the online learner sees ``(l_target, p)``
   (:mod:`dan_jax.online`);
7. **metrics** — a small :class:`StepRecord` per step.

Faults [ours]: a plant may report, in ``Measurement.extras``, ``fault`` (an int32
bitmask of :mod:`dan_jax.faults` kinds; a real driver's error flags) and
``sensor_fault`` ((m,) bool, readings it knows to be invalid). Readings flagged
invalid are given to the safety mechanism as NaN, so it relaxes those muscles
(``f_fault``); a reading that is non-finite or beyond the sensor's full scale
(``SafetyParams.f_clip``) adds :data:`dan_jax.faults.READING_INVALID` to the step's
fault code. On any step with a fault code, a flagged reading, or non-finite physics,
the learner is given no datum (its label would be poisoned); the code is recorded per
arm and step in :attr:`StepRecord.fault`.

:func:`make_rollout` wraps the step in ``lax.scan``; the caller vmaps it over arms
(and over stacked :class:`LoopParams` for a sweep) and jits it once::

    rollout = make_rollout(plant, geometric, LoopConfig())
    fn = jax.jit(jax.vmap(rollout, in_axes=(0, model_axes, None)), static_argnums=3)
    state, records = fn(state, batched_model, params, n_steps)

The host side (:func:`run`, impure: progress bar, checkpoints) calls that compiled
function in chunks.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct
from jax.sharding import NamedSharding, PartitionSpec

from dan_jax import commands, faults, fused, labels, modify, network, online, safety, shard
from dan_jax.params import CommandParams, DANConfig, ModifyParams, OnlineParams, SafetyParams
from dan_jax.plant import GeometricModel, Plant

#: What the DAN sees (:attr:`LoopConfig.dan_input`).
DAN_INPUTS = ("length", "joint", "length+tension", "length+tension+wire")
#: The DAN inputs that carry the last reading (``LoopState.f_last``).
READING_INPUTS = ("length+tension", "length+tension+wire")


@struct.dataclass
class LoopParams:
    """Every sweepable number of the loop (traced leaves; static sizes inside)."""

    safety: SafetyParams = SafetyParams()
    online: OnlineParams = OnlineParams()
    modify: ModifyParams = ModifyParams()
    commands: CommandParams = CommandParams()


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static switches of the loop (changing one recompiles).

    Attributes:
      learn: run the online learner (False: evaluate a fixed network).
      modify: run muscle-length modification before sending commands.
      modify_space: ``"length"`` (the paper: search muscle lengths from the command
        sent last) or ``"joint"`` [ours]: search the posture behind ``l_ref`` and send
        ``g(theta, f)``, staying on the geometric model's manifold
        (:func:`dan_jax.modify.modify_joint`).
      label: ``(safety_info, measurement) -> p`` danger label.
      dan_input: ``"length"`` (the paper: DAN sees ``l_ref``), ``"joint"``
        (ablation: DAN sees the joint target instead) or ``"length+tension"`` [ours]:
        DAN sees ``[l, f]``, the command and the tension measured before it (the reading
        the safety mechanism's relaxation for this command comes from), a 2m-input
        network from :func:`dan_jax.network.with_tension`. Modification then asks
        ``l -> h([l, f])`` with ``f`` held at the newest reading. ``"length+tension+wire"``
        [ours]: DAN sees ``[l, f, clip(l - w, ±wire_reach)]``, also the wire travel the
        command asks for from the measured wire length ``w`` (``Measurement.length``, the
        winding motor's encoder), up to the motor's reach in one control period
        (:func:`dan_jax.network.wire_travel`), a 3m-input network from
        :func:`dan_jax.network.with_wire`. The tension
        tells how stretched each elastic unit is; only the travel tells how much a
        candidate command would stretch or slacken it, which is what tells
        modification's candidates apart at one state.
      wire_reach: [mm] the winding motor's travel in one control period, the clip of the
        wire DAN's travel input (default: the simulated arm's, 200 mm/s x 8 ms).
      dan: network shape.
      record_vectors: also record per-step vectors (``l_ref``, ``l_target``,
        joint targets/angles, tensions) for figures; off for long runs.
      record_extras: also record the plant's ``Measurement.extras`` per step
        (contact flags, true tensions, injected faults, ...).
      update_every: run the learner's pending update once every this many steps
        [ours]. 1 is the paper (the update follows the datum in the same step);
        larger values amortise the update's cost over a block of steps, as an
        asynchronous learner on a real robot would, delaying it by < 8 ms x this.
      update_slots: with :func:`batched_rollout`, compute at most this many learner
        updates per block across the whole batch [ours] (:func:`dan_jax.online.update_some`):
        only arms with a pending datum are trained, the rest are not computed and
        discarded. Pending arms beyond the slots wait for the next block. 0 (default):
        every arm's update is computed and masked, as ``vmap`` of one arm does.
      judge: who judges danger for modification [ours]: ``None`` (the paper: the arm's
        DAN) or a :mod:`dan_jax.judge` builder ``(state, model, params, key) -> (l -> p)``,
        e.g. ``judge.lookahead(plant)``, the simulation-only ceiling. The DAN still
        learns and is scored: ``StepRecord.p_pred`` stays its prediction for the command
        sent, ``p_ref`` is the judge's for ``l_ref`` (what modification acted on).
      modifier: the length-space modification [ours: pluggable]: ``None`` (the paper's,
        :func:`dan_jax.modify.modify`) or any ``(h, l_ref, l_current, params.modify) ->
        (l_out, ModifyInfo)``; ``LoopParams.modify`` may then be any pytree of the
        modifier's traced knobs (stack it for a sweep). ``h`` is the DAN or the judge.
      modify_slots: with :func:`batched_rollout`, run the modification search for at most
        this many flagged arms per step across the batch [ours]; the rest of the batch
        takes the search's cheap path (the unflagged arms' command is exactly the
        full computation's). A flagged arm beyond the slots is *held* (``method="hold"``:
        the previous command again, as modification does while a search is pending), so
        the result equals the uncompacted loop whenever the slots suffice. Slots rotate
        over the arms from step to step. 0 (default): every arm's search is computed.
        With a ``judge``, a slot's judge is built from that arm's whole state and model
        (the look-ahead steps its plant), so the cost saved is the judge's too.
      fused_update: with ``update_slots``, run each slot's update as one kernel
        (:func:`dan_jax.fused.update`) instead of XLA's ~660 launches [ours]: the same
        updates up to float rounding; needs a two-hidden-layer DAN and shared
        ``LoopParams.online``. Off the GPU the kernel runs interpreted (tests only).
      fused_precision, fused_warps: the kernel's matmul precision (``"highest"``: full
        float32; ``"default"``: TF32 on NVIDIA GPUs, faster, XLA's default error) and
        warps per arm (:func:`dan_jax.fused.update`'s ``precision``, ``num_warps``).
    """

    learn: bool = True
    modify: bool = False
    label: Callable = labels.safety_active
    dan_input: str = "length"
    wire_reach: float = network.WIRE_REACH
    dan: DANConfig = DANConfig()
    record_vectors: bool = False
    update_every: int = 1
    record_extras: bool = False
    update_slots: int = 0
    modify_space: str = "length"
    judge: Callable | None = None
    modifier: Callable | None = None
    modify_slots: int = 0
    fused_update: bool = False
    fused_precision: str = "highest"
    fused_warps: int = 4

    def __post_init__(self):
        if not isinstance(self.update_every, int) or self.update_every < 1:
            raise ValueError(f"LoopConfig.update_every must be an int >= 1, got {self.update_every!r}")
        if not isinstance(self.update_slots, int) or self.update_slots < 0:
            raise ValueError(f"LoopConfig.update_slots must be an int >= 0, got {self.update_slots!r}")
        if self.fused_update:
            if not (self.learn and self.update_slots):
                raise ValueError("LoopConfig.fused_update needs learn=True and update_slots >= 1")
            fused.check_config(self.dan, self.fused_precision, self.fused_warps)
        if self.dan_input not in DAN_INPUTS:
            raise ValueError(f"LoopConfig.dan_input must be one of {DAN_INPUTS}, got {self.dan_input!r}")
        if not (isinstance(self.wire_reach, (int, float)) and self.wire_reach > 0):
            raise ValueError(f"LoopConfig.wire_reach must be a positive number [mm], got {self.wire_reach!r}")
        if self.modify_space not in ("length", "joint"):
            raise ValueError(f"LoopConfig.modify_space must be 'length' or 'joint', got {self.modify_space!r}")
        if self.judge is not None and not (self.modify and self.modify_space == "length"):
            raise ValueError(
                "LoopConfig.judge judges modification in muscle-length space: it needs modify=True, "
                "modify_space='length'"
            )
        if not isinstance(self.modify_slots, int) or self.modify_slots < 0:
            raise ValueError(f"LoopConfig.modify_slots must be an int >= 0, got {self.modify_slots!r}")
        if self.modify_slots and not (self.modify and self.modify_space == "length" and self.modifier is None):
            raise ValueError(
                "LoopConfig.modify_slots compacts the paper's length-space search (judged by the DAN or "
                "LoopConfig.judge): it needs modify=True, modify_space='length', modifier=None"
            )
        if self.modifier is not None and not (
            callable(self.modifier) and self.modify and self.modify_space == "length"
        ):
            raise ValueError(
                "LoopConfig.modifier is a function (h, l_ref, l_current, params.modify) -> (l_out, ModifyInfo) "
                "of the length-space search: it needs modify=True, modify_space='length'"
            )
        if self.modify and self.dan_input == "joint":
            raise ValueError("LoopConfig.modify needs a dan_input other than 'joint' (it edits muscle lengths)")


class LoopState(NamedTuple):
    plant: Any
    safety: safety.SafetyState
    learner: online.OnlineState
    command: commands.CommandState
    l_sent: jax.Array  # (m,) [mm] previous target command (l_ref_current)
    key: jax.Array
    t: jax.Array  # () int32 control steps taken
    # (m,) [N] the tension the safety mechanism used last, for a DAN on [l, f]; () otherwise,
    # so a length DAN's state (and its checkpoints) keep their layout
    f_last: Any = ()
    # (m,) [mm] the wire length measured last, for a DAN on [l, f, travel]; () otherwise
    w_last: Any = ()


class StepRecord(NamedTuple):
    label: jax.Array  # () measured danger label p
    p_pred: jax.Array  # () DAN's prediction for the command sent, before this step's update
    p_ref: jax.Array  # () DAN's prediction for the unmodified l_ref
    modified: jax.Array  # () bool, modification ran
    mod_dist: jax.Array  # () [mm] ||l_target - l_ref||
    added: jax.Array  # () bool, the learner kept this datum
    updated: jax.Array  # () bool, the learner updated the network
    loss: jax.Array  # () update loss (nan when none)
    tension_max: jax.Array  # () [N] largest measured tension
    dl_max: jax.Array  # () [mm] largest relaxation
    finite: jax.Array  # () bool, the plant reported finite physics
    fault: jax.Array  # () int32 fault bitmask: the plant's (dan_jax.faults kinds) | READING_INVALID; 0 healthy
    vectors: Any = ()  # dict of (m,)/(n,) arrays when LoopConfig.record_vectors
    extras: Any = ()  # the plant's Measurement.extras when LoopConfig.record_extras


def dan_inputs(config: LoopConfig, l, theta, f_last=(), w_last=()):
    """What the DAN sees for command ``l`` [mm] (:attr:`LoopConfig.dan_input`): ``l``, the joint
    target ``theta`` [rad], ``[l, f_last]`` with the reading before the command [N], or
    ``[l, f_last, travel]`` with also the travel from the measured wire length [mm]
    (:func:`dan_jax.network.wire_travel`, up to ``config.wire_reach``)."""
    if config.dan_input == "joint":
        return theta
    if config.dan_input == "length+tension":
        return jnp.concatenate([l, f_last], -1)
    if config.dan_input == "length+tension+wire":
        return jnp.concatenate([l, f_last, network.wire_travel(l, w_last, config.wire_reach)], -1)
    return l


def _check_state(config: LoopConfig, state: LoopState):
    """Trace-time check that the state was built for the config's DAN input."""
    has_f = not isinstance(state.f_last, tuple)
    has_w = not isinstance(state.w_last, tuple)
    if (config.dan_input in READING_INPUTS) != has_f or (config.dan_input == "length+tension+wire") != has_w:
        raise ValueError(
            "LoopConfig(dan_input='length+tension') needs a state built by loop.init with a 2m-input DAN "
            "(network.with_tension), dan_input='length+tension+wire' one with a 3m-input DAN "
            f"(network.with_wire); got dan_input={config.dan_input!r} with a state "
            f"{'with' if has_f else 'without'} a tension slot and {'with' if has_w else 'without'} a wire slot"
        )


def init(
    key: jax.Array,
    plant: Plant,
    geometric: GeometricModel,
    variables,
    model,
    params: LoopParams = LoopParams(),
) -> LoopState:
    """Initial state of one arm: plant at rest, no relaxation, empty buffer.

    A DAN of ``2 * n_muscles`` inputs (:func:`dan_jax.network.with_tension`) gets a
    last-tension slot (zero: no reading yet) for ``LoopConfig(dan_input="length+tension")``;
    one of ``3 * n_muscles`` (:func:`dan_jax.network.with_wire`) also a last-wire-length
    slot (the first command: no travel yet) for ``dan_input="length+tension+wire"``.
    """
    k_plant, k_cmd, k_learn, k_loop = jax.random.split(key, 4)
    cmd = commands.init(k_cmd, geometric, params.commands)
    l0 = geometric.muscle_length(cmd.theta_from, cmd.f_from)
    m = geometric.n_muscles
    width = network.n_inputs(variables)
    f_last = jnp.zeros((m,), jnp.float32) if width in (2 * m, 3 * m) else ()
    w_last = jnp.asarray(l0, jnp.float32) if width == 3 * m else ()
    return LoopState(
        plant=plant.init(k_plant, model),
        safety=safety.init(geometric.n_muscles),
        learner=online.init(k_learn, variables, params.online),
        command=cmd,
        l_sent=jnp.asarray(l0, jnp.float32),
        key=k_loop,
        t=jnp.zeros((), jnp.int32),
        f_last=f_last,
        w_last=w_last,
    )


def propose(
    config: LoopConfig,
    variables,
    l_ref,
    l_prev,
    params: LoopParams,
    theta=None,
    f_target=None,
    geometric: GeometricModel | None = None,
    judge: Callable | None = None,
    tension=(),
    wire=(),
):
    """Step 2 of the loop: the target command ``l_target`` for ``l_ref`` (modified or not).

    Shared by :func:`make_step` and :mod:`dan_jax.controller`. ``theta``/``f_target``
    (the posture and tension behind ``l_ref``) are needed by ``dan_input="joint"`` and
    ``modify_space="joint"`` only, ``tension`` (m,) [N] (the newest reading) by
    ``dan_input="length+tension"`` and ``"length+tension+wire"`` only, ``wire`` (m,) [mm] (the
    newest measured wire length) by the latter only. Returns ``(l_target, p_ref, p_pred, modified)`` with
    ``p_pred`` the DAN's prediction for ``l_target`` before this step's update.
    ``judge`` (``l -> p``, from ``LoopConfig.judge``) replaces the DAN in the length-space
    search; ``p_pred`` is then the DAN's own prediction for the result.
    """
    # h(l): the DAN on what it sees for command l (l, [l, f], or the joint target, which ignores l)
    dan = lambda l: network.predict(variables, dan_inputs(config, l, theta, tension, wire), config.dan)  # noqa: E731
    # a judge may be a simulation (the look-ahead): it sees l_ref and the walk in one batched call
    search = functools.partial(modify.modify, fused=judge is not None) if config.modifier is None else config.modifier
    if config.modify and judge is not None:
        l_target, minfo = search(judge, l_ref, l_prev, params.modify)
        return l_target, minfo.p_ref, dan(l_target), minfo.modified
    if config.modify and config.modify_space == "joint":
        l_target, minfo = modify.modify_joint(
            dan,
            geometric.muscle_length,
            l_ref,
            theta,
            f_target,
            geometric.joint_lower,
            geometric.joint_upper,
            params.modify,
        )
        return l_target, minfo.p_ref, minfo.p_safe, minfo.modified
    if config.modify:
        l_target, minfo = search(dan, l_ref, l_prev, params.modify)
        return l_target, minfo.p_ref, minfo.p_safe, minfo.modified
    p = dan(l_ref)
    return l_ref, p, p, jnp.zeros((), bool)


class Sensed(NamedTuple):
    """What step 5 of the loop makes of one measured tension (see :func:`sense`)."""

    safety: safety.SafetyState  # relaxation after this reading
    info: safety.SafetyInfo
    label: jax.Array  # () the danger label p
    label_learn: jax.Array  # () p, or NaN when the step is faulty (the learner keeps no NaN)
    fault: jax.Array  # () int32 fault bitmask (dan_jax.faults kinds | READING_INVALID)
    finite: jax.Array  # () bool, the plant reported finite physics


def sense(config: LoopConfig, safety_state: safety.SafetyState, meas, params: LoopParams) -> Sensed:
    """Step 5 of the loop: the safety mechanism reacts to a measurement; the danger label.

    ``meas`` needs ``.tension`` (m,) [N] and ``.extras`` (optional ``sensor_fault``,
    ``fault``, ``finite``; see the module docstring). Shared by :func:`make_step` and
    :mod:`dan_jax.controller`.
    """
    # readings the plant flags as invalid count as non-finite, so the mechanism relaxes those muscles
    tension = meas.tension
    flagged = getattr(meas.extras, "sensor_fault", None)
    if flagged is not None:
        tension = jnp.where(flagged, jnp.nan, tension)
    safety_state, sinfo = safety.step(safety_state, tension, params.safety)
    p = jnp.asarray(config.label(sinfo, meas), jnp.float32)
    finite = jnp.asarray(getattr(meas.extras, "finite", True), bool)
    plausible = jnp.all(jnp.abs(meas.tension) <= params.safety.f_clip)  # False for NaN
    fault = jnp.asarray(getattr(meas.extras, "fault", 0), jnp.int32) | jnp.where(
        plausible, 0, faults.READING_INVALID
    ).astype(jnp.int32)
    # A label measured during a fault, or from a reading flagged invalid, is not evidence
    # about the arm: give the learner NaN, which it never buffers.
    clean = (fault == 0) & finite & (True if flagged is None else ~jnp.any(flagged))
    p_learn = jnp.where(clean, p, jnp.nan)
    return Sensed(safety=safety_state, info=sinfo, label=p, label_learn=p_learn, fault=fault, finite=finite)


def learn(
    config: LoopConfig, x, p_learn, learner: online.OnlineState, params: LoopParams, p_pred, update: bool | None = None
):
    """Step 6 of the loop: the learner sees ``(x, p)``; returns ``(learner, added, updated, loss)``.

    ``update`` (default: ``update_every == 1`` and no ``update_slots``, the paper) runs
    the update in the same step (:func:`dan_jax.online.step`); otherwise the datum is
    only accumulated and the update runs elsewhere (end of a block, or an
    asynchronous learner). Shared by :func:`make_step` and :mod:`dan_jax.controller`.
    """
    if update is None:
        update = config.update_every == 1 and not config.update_slots
    if config.learn and update:
        learner, linfo = online.step(x, p_learn, learner, params.online, config.dan, p_pred=p_pred)
        return learner, linfo.added, linfo.updated, linfo.loss
    if config.learn:
        learner, added = online.accumulate(x, p_learn, learner, params.online, p_pred)
        return learner, added, jnp.zeros((), bool), jnp.full((), jnp.nan)
    z = jnp.zeros((), bool)
    return learner, z, z, jnp.full((), jnp.nan)


def plant_keys(key: jax.Array, n: int) -> jax.Array:
    """The keys :func:`make_step` will give ``plant.step`` on the next ``n`` steps from loop key ``key``."""

    def body(k, _):
        k, _, k_plant = jax.random.split(k, 3)
        return k, k_plant

    return jax.lax.scan(body, key, None, length=n)[1]


class Commanded(NamedTuple):
    """Step 1 of :func:`make_step`'s step for one arm: its keys and the new command."""

    key: jax.Array  # the loop key after this step
    k_plant: jax.Array  # the plant's key for this step
    command: commands.CommandState
    cmd: Any  # commands.step's output: l_ref, theta, f_target


def _parts(plant: Plant, geometric: GeometricModel, config: LoopConfig):
    """The step cut around modification: ``command(state, params)``, ``proposal(state, model,
    params, c)`` and ``finish(state, model, params, c, proposal)``, so a batched rollout can
    compute the proposal of only some arms (``LoopConfig.modify_slots``)."""

    # named scopes label the step's parts in profiles (benchmarks/tools/profile_loop.py)
    @jax.named_scope("commands")
    def command(state: LoopState, params: LoopParams) -> Commanded:
        _check_state(config, state)
        key, k_cmd, k_plant = jax.random.split(state.key, 3)
        cmd_state, cmd = commands.step(k_cmd, state.command, geometric, params.commands, plant.dt)
        return Commanded(key, k_plant, cmd_state, cmd)

    @jax.named_scope("modify")
    def proposal(state: LoopState, model, params: LoopParams, c: Commanded):
        # a judge gets the step's key unsplit: a look-ahead replays the plant noise this arm will see
        h = None if config.judge is None else config.judge(state, model, params, state.key)
        return propose(
            config,
            state.learner.variables,
            c.cmd.l_ref,
            state.l_sent,
            params,
            c.cmd.theta,
            c.cmd.f_target,
            geometric,
            judge=h,
            tension=state.f_last,
            wire=state.w_last,
        )

    def finish(state: LoopState, model, params: LoopParams, c: Commanded, prop):
        key, k_plant, cmd_state, cmd = c
        l_ref = cmd.l_ref
        l_target, p_ref, p_pred, modified = prop

        # 3. safety: relaxation from the last tension, 4. physics
        with jax.named_scope("safety"):
            sent = safety.command(l_target, state.safety)
        with jax.named_scope("physics"):
            plant_state, meas = plant.step(k_plant, sent, state.plant, model)

        # 5. label: the safety mechanism reacts to the new tension
        with jax.named_scope("label"):
            sensed = sense(config, state.safety, meas, params)
        safety_state, sinfo, p = sensed.safety, sensed.info, sensed.label

        # 6. learn
        with jax.named_scope("learn"):
            learner, added, updated, loss = learn(
                config,
                dan_inputs(config, l_target, cmd.theta, state.f_last, state.w_last),
                sensed.label_learn,
                state.learner,
                params,
                p_pred,
            )

        # 7. metrics
        vectors = ()
        if config.record_vectors:
            vectors = dict(
                l_ref=l_ref,
                l_target=l_target,
                sent=sent,
                tension=meas.tension,
                length=meas.length,
                theta_ref=cmd.theta,
                theta=meas.theta,
                dl=safety_state.dl,
            )
        record = StepRecord(
            label=p,
            p_pred=p_pred,
            p_ref=p_ref,
            modified=modified,
            mod_dist=jnp.linalg.norm(l_target - l_ref),
            added=added,
            updated=updated,
            loss=loss,
            tension_max=jnp.max(sinfo.tension),
            dl_max=jnp.max(safety_state.dl),
            finite=sensed.finite,
            fault=sensed.fault,
            vectors=vectors,
            extras=meas.extras if config.record_extras else (),
        )
        new = LoopState(
            plant=plant_state,
            safety=safety_state,
            learner=learner,
            command=cmd_state,
            l_sent=l_target,
            key=key,
            t=state.t + 1,
            f_last=sinfo.tension if config.dan_input in READING_INPUTS else state.f_last,
            # an unreadable encoder keeps the last travel's origin: a NaN never reaches the DAN
            w_last=_wire(meas.length, state.w_last) if config.dan_input == "length+tension+wire" else state.w_last,
        )
        return new, record

    return command, proposal, finish


def _wire(length, last):
    """The measured wire length [mm], muscle by muscle the last one where it is not finite."""
    return jnp.where(jnp.isfinite(length), length, last).astype(jnp.float32)


def make_step(plant: Plant, geometric: GeometricModel, config: LoopConfig = LoopConfig()):
    """``step(state, model, params) -> (state, StepRecord)`` for one arm."""
    command, proposal, finish = _parts(plant, geometric, config)

    def step(state: LoopState, model, params: LoopParams):
        # 1. command
        c = command(state, params)
        # 2. modify
        prop = proposal(state, model, params, c)
        # 3.-7. safety, physics, label, learn, metrics
        return finish(state, model, params, c, prop)

    return step


def make_rollout(plant: Plant, geometric: GeometricModel, config: LoopConfig = LoopConfig()):
    """``rollout(state, model, params, n_steps) -> (state, records)`` via ``lax.scan``.

    ``n_steps`` is static (a multiple of ``config.update_every``). Records have a
    leading time axis.
    """
    step = make_step(plant, geometric, config)
    U = config.update_every

    def rollout(state: LoopState, model, params: LoopParams, n_steps: int):
        body = lambda s, _: step(s, model, params)  # noqa: E731
        if (U == 1 and not config.update_slots) or not config.learn:
            return jax.lax.scan(body, state, None, length=n_steps)
        if n_steps % U:
            raise ValueError(f"n_steps ({n_steps}) must be a multiple of update_every ({U})")

        def block(s, _):
            s, rec = jax.lax.scan(body, s, None, length=U)
            learner, updated, _, loss = online.update_pending(s.learner, params.online, config.dan)
            return s._replace(learner=learner), _block_records(rec, updated, loss)

        state, rec = jax.lax.scan(block, state, None, length=n_steps // U)
        return state, jax.tree.map(lambda x: x.reshape((n_steps,) + x.shape[2:]), rec)

    return rollout


def _block_records(rec, updated, loss):
    """Mark the block's update on its last step (records have a leading time axis)."""
    return rec._replace(updated=rec.updated.at[-1].set(updated), loss=rec.loss.at[-1].set(loss))


def _compacted_step(plant: Plant, geometric: GeometricModel, config: LoopConfig, model_axes, params_axes):
    """One step of a batch of arms with the modification search run for at most
    ``config.modify_slots`` flagged arms (:attr:`LoopConfig.modify_slots`) [ours]."""
    if params_axes not in (None, 0):
        raise ValueError(f"LoopConfig.modify_slots needs params_axes None or 0, got {params_axes!r}")
    command, proposal, finish = _parts(plant, geometric, config)
    vcommand = jax.vmap(command, in_axes=(0, params_axes))
    vfinish = jax.vmap(finish, in_axes=(0, model_axes, params_axes, 0, 0))

    def cheap(state, model, params, c):
        # "hold" searches nothing; its result for an unflagged arm is every method's
        held = params.replace(modify=params.modify.replace(method="hold", n_relax=0))
        return proposal(state, model, held, c)

    vcheap = jax.vmap(cheap, in_axes=(0, model_axes, params_axes, 0))

    def slot(variables, l_prev, f_last, w_last, cmd, params):
        return propose(
            config,
            variables,
            cmd.l_ref,
            l_prev,
            params,
            cmd.theta,
            cmd.f_target,
            geometric,
            tension=f_last,
            wire=w_last,
        )

    vslot = jax.vmap(slot, in_axes=(0, 0, 0, 0, 0, params_axes))
    # a judge (e.g. the look-ahead) may read the whole arm: its slots get the arm's state and model

    @jax.named_scope("modify_slots")
    def step_proposal(states: LoopState, models, params: LoopParams, c: Commanded):
        held = vcheap(states, models, params, c)
        flagged = held[3]
        n = flagged.shape[0]
        arms = jnp.arange(n)
        # flagged arms first, in an order that rotates with the step so none is always last
        order = jnp.where(flagged, (arms - states.t) % n, n + arms)
        idx = jnp.argsort(order)[: min(config.modify_slots, n)]
        take = lambda tree: jax.tree.map(lambda x: x[idx], tree)  # noqa: E731
        p_slots = params if params_axes is None else take(params)
        if config.judge is None:
            full = vslot(
                take(states.learner.variables),
                states.l_sent[idx],
                take(states.f_last),
                take(states.w_last),
                take(c.cmd),
                p_slots,
            )
        else:
            rows_axes = state_axes(states)
            rows = map_arm_leaves(lambda x: x[idx], states, rows_axes)
            vjudged = jax.vmap(proposal, in_axes=(rows_axes, model_axes, params_axes, 0))
            full = vjudged(rows, map_arm_leaves(lambda x: x[idx], models, model_axes), p_slots, take(c))
        use = flagged[idx]

        def merge(a, b):
            mask = use.reshape(use.shape + (1,) * (b.ndim - 1))
            return a.at[idx].set(jnp.where(mask, b, a[idx]))

        return tuple(merge(a, b) for a, b in zip(held, full))

    def step(states: LoopState, models, params: LoopParams):
        c = vcommand(states, params)
        return vfinish(states, models, params, c, step_proposal(states, models, params, c))

    return step


def state_axes(state):
    """``0`` for the leaves of a batched loop state that carry the arm axis, ``None`` for
    those the batch shares.

    The one shared part today is MuJoCo Warp's contact buffer (``_impl.contact__*``
    of the plant's ``mjx.Data``: one buffer for all arms, rewritten every step), which
    must be neither copied per arm nor tiled. Anything whose leading size is not the arm
    count is shared too.
    """
    n_arms = jax.tree.leaves(state.t)[0].shape[0]

    def axis(path, x):
        shared = "contact__" in jax.tree_util.keystr(path) or jnp.ndim(x) == 0 or jnp.shape(x)[0] != n_arms
        return None if shared else 0

    return jax.tree_util.tree_map_with_path(axis, state)


def map_arm_leaves(fn: Callable, tree, axes=0):
    """``fn`` applied to the leaves of ``tree`` whose ``in_axes``-style entry in ``axes`` is 0
    (those with an arm axis); the shared ones are kept as they are."""
    leaves, treedef = jax.tree.flatten(tree, is_leaf=lambda x: x is None)
    if axes == 0:
        ax = [0] * len(leaves)
    else:
        ax = jax.tree.flatten(axes, is_leaf=lambda x: x is None)[0]
        if len(ax) != len(leaves):
            raise ValueError("model_axes must have the structure of model")
    return jax.tree.unflatten(treedef, [fn(x) if a == 0 else x for x, a in zip(leaves, ax)])


def _make_compacted_rollout(
    plant: Plant, geometric: GeometricModel, config: LoopConfig, model_axes=0, params_axes=None
):
    """``rollout(states, models, params, n_steps)`` over a batch of arms, with the
    learner's updates compacted into ``config.update_slots`` per block and/or the
    modification search into ``config.modify_slots`` per step [ours].

    Steps are vmapped over arms inside a ``lax.scan`` over time (the transpose of
    ``vmap(make_rollout(...))``); after every block of ``update_every`` steps,
    :func:`dan_jax.online.update_some` trains only arms with a pending datum.
    Inputs and outputs have the layout of ``vmap(make_rollout(...))``: a leading arm
    axis, then time for the records.
    """
    compact_learn = bool(config.learn and config.update_slots)
    if not (compact_learn or config.modify_slots):
        raise ValueError(
            "a compacted rollout needs LoopConfig(learn=True, update_slots >= 1) or LoopConfig(modify_slots >= 1)"
        )
    if config.modify_slots:
        vstep = _compacted_step(plant, geometric, config, model_axes, params_axes)
    else:
        vstep = jax.vmap(make_step(plant, geometric, config), in_axes=(0, model_axes, params_axes))
    U, S = config.update_every, config.update_slots
    blocks = config.learn and (U > 1 or S > 0)  # otherwise the update runs inside the step (the paper)

    def rollout(states: LoopState, models, params: LoopParams, n_steps: int):
        if n_steps % U:
            raise ValueError(f"n_steps ({n_steps}) must be a multiple of update_every ({U})")
        n_arms = states.t.shape[0]
        body = lambda s, _: vstep(s, models, params)  # noqa: E731
        if not blocks:
            states, rec = jax.lax.scan(body, states, None, length=n_steps)
            return states, jax.tree.map(lambda x: jnp.moveaxis(x, 0, 1), rec)

        def block(s, _):
            s, rec = jax.lax.scan(body, s, None, length=U)
            with jax.named_scope("learn"):
                if S:
                    learner, updated, _, loss = online.update_some(
                        s.learner,
                        params.online,
                        min(S, n_arms),
                        config.dan,
                        params_batched=params_axes is not None,
                        fused=config.fused_update,
                        fused_precision=config.fused_precision,
                        fused_warps=config.fused_warps,
                    )
                else:
                    learner, updated, _, loss = jax.vmap(
                        lambda ls, po: online.update_pending(ls, po, config.dan), in_axes=(0, params_axes)
                    )(s.learner, params.online)
            return s._replace(learner=learner), _block_records(rec, updated, loss)

        states, rec = jax.lax.scan(block, states, None, length=n_steps // U)
        # (blocks, U, arms, ...) -> (arms, n_steps, ...)
        return states, jax.tree.map(lambda x: jnp.moveaxis(x.reshape((n_steps,) + x.shape[2:]), 0, 1), rec)

    return rollout


class Batched:
    """The compiled callable :func:`batched_rollout` returns:
    ``fn(states, models, params, n_steps) -> (states, records)``.

    It compiles ahead of time once per ``(n_steps, tree structure, shapes, dtypes)``
    and then calls the executable: plain ``jax.jit`` may compile a second time when a
    state produced outside the compiled function (e.g. by ``loop.init``) is replaced
    by one it produced itself, although shapes and dtypes agree; for a closed loop
    that costs a minute of compile. Build one with :func:`batched_rollout`; the
    constructor (``Batched(rollout, model_axes, params_axes)`` vmaps a one-arm
    ``rollout``) is there for wrapping an instrumented rollout, as the tests do.
    """

    def __init__(self, rollout, model_axes=0, params_axes=None, prebatched: bool = False, mesh=None):
        self._fn = rollout if prebatched else jax.vmap(rollout, in_axes=(0, model_axes, params_axes, None))
        self._jit = jax.jit(self._fn, static_argnums=3)
        self._mesh = mesh
        self._compiled = {}

    def _lower(self, state, model, params, n_steps):
        if self._mesh is None:
            return self._jit.lower(state, model, params, n_steps)
        # on a mesh the state keeps the layout it came in (its zero-size leaves replicated, as
        # shard.put places them), so the state a call returns has the signature it was given
        keep = jax.tree.map(lambda x: x.sharding, state)
        arms = NamedSharding(self._mesh, PartitionSpec(shard.AXIS))
        return jax.jit(self._fn, static_argnums=3, out_shardings=(keep, arms)).lower(state, model, params, n_steps)

    @staticmethod
    def _signature(tree):
        leaves, treedef = jax.tree.flatten(tree)
        return treedef, tuple((jnp.shape(x), jnp.result_type(x), getattr(x, "sharding", None)) for x in leaves)

    def _check_placed(self, state, model):
        mesh_devices = set(self._mesh.devices.flat)
        for name, tree in (("state", state), ("model", model)):
            if any(
                getattr(x, "sharding", None) is None or x.sharding.device_set != mesh_devices
                for x in jax.tree.leaves(tree)
            ):
                raise ValueError(
                    f"{name} is not on the rollout's mesh of {len(mesh_devices)} devices: "
                    f"place it with dan_jax.shard.put({name}, mesh)"
                )

    def __call__(self, state, model, params, n_steps: int):
        key = (int(n_steps), self._signature((state, model, params)))
        exe = self._compiled.get(key)
        if exe is None:
            if self._mesh is not None:  # placement is part of the signature: checked once per new one
                self._check_placed(state, model)
            exe = self._compiled[key] = self._lower(state, model, params, int(n_steps)).compile()
        return exe(state, model, params)

    @property
    def n_compiled(self) -> int:
        """How many programs were compiled (one per distinct signature)."""
        return len(self._compiled)


def auto_update_slots(n_arms: int) -> int:
    """``ceil(n_arms / 64)`` learner-update slots [ours]: in the paper's motion ~0.4 % of
    arms have a pending datum on a step, so this many rarely make one wait."""
    return -(-int(n_arms) // 64)


def auto_modify_slots(n_arms: int) -> int:
    """``ceil(n_arms / 4)`` modification slots [ours]: the DANs of the paper's motion flag
    about 10-16 % of steps, so a quarter of the batch leaves room for bursts."""
    return -(-int(n_arms) // 4)


def batched_rollout(
    plant: Plant,
    geometric: GeometricModel,
    config: LoopConfig = LoopConfig(),
    model_axes=0,
    params_axes=None,
    mesh=None,
) -> Batched:
    """The closed loop over a batch of arms, compiled: the one way to batch it.

    ``fn = batched_rollout(plant, geometric, config, model_axes=axes)`` then
    ``states, records = fn(states, models, params, n_steps)``, every input and
    output with a leading arm axis (records: arm, then time). ``model_axes`` is the
    ``in_axes`` of the randomized models (``sims.randomize``); ``params_axes=0``
    stacks one :class:`LoopParams` per arm, so a hyperparameter sweep is one call.

    Which program it builds follows from ``config``: ``vmap(make_rollout(...))``, the
    paper's per-step loop, by default; with ``config.update_slots`` and/or
    ``config.modify_slots`` [ours] the steps are vmapped inside the scan over time,
    so the learner's updates and the modification search run only for the arms
    that need them (same results when the slots suffice). With a ``mesh``
    (:func:`dan_jax.shard.arm_mesh`) every device runs the loop on its own arms
    (``jax.shard_map``); slots are then per device. Place the inputs with
    :func:`dan_jax.shard.put`.

    Example::

        fn = loop.batched_rollout(arm.plant, arm.geometric, LoopConfig(), model_axes=axes)
        states, records = fn(states, models, LoopParams(), 250)
    """
    compacted = bool((config.learn and config.update_slots) or config.modify_slots)
    if config.learn and config.fused_update and fused.interpreted():
        warnings.warn(
            "LoopConfig(fused_update=True) off a GPU runs the kernel in Pallas' interpreter: the same updates, "
            "far slower than XLA's; use fused_update=False on this backend",
            RuntimeWarning,
            stacklevel=2,
        )
    if mesh is not None:
        if compacted:
            inner = _make_compacted_rollout(plant, geometric, config, model_axes, params_axes)
        else:
            inner = jax.vmap(make_rollout(plant, geometric, config), in_axes=(0, model_axes, params_axes, None))
        return Batched(shard._local(inner, mesh, model_axes, params_axes), prebatched=True, mesh=mesh)
    if compacted:
        return Batched(_make_compacted_rollout(plant, geometric, config, model_axes, params_axes), prebatched=True)
    return Batched(make_rollout(plant, geometric, config), model_axes, params_axes)


def set_variables(state: LoopState, variables) -> LoopState:
    """Swap the network (e.g. a saved checkpoint) into a state, keeping the buffer."""
    return state._replace(learner=state.learner._replace(variables=variables))
