"""Every hyperparameter of the paper, with its default, in one place.

Each class is a ``flax.struct.dataclass``. Numbers someone may sweep are traced
leaves, so a stacked params pytree under ``jax.vmap`` is a sweep in one compiled
program; sizes that fix array shapes are ``static`` (``pytree_node=False``) and
recompile when changed.

Construction validates concrete values and raises ``ValueError`` naming the field::

    >>> SafetyParams(f_thre=-1.0)
    Traceback (most recent call last):
    ...
    ValueError: SafetyParams.f_thre must be > 0, got -1.0

Stack configs for a sweep with :func:`stack`::

    >>> grid = stack([OnlineParams(c_diff=c) for c in (10.0, 20.0)])
    >>> grid.c_diff.shape
    (2,)
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

static = lambda default: struct.field(pytree_node=False, default=default)  # noqa: E731


def _concrete(value: Any):
    """The value as a NumPy array, or None if it is traced (inside jit/vmap), not numeric,
    or an array spanning several processes (``shard.put`` on a multi-process mesh rebuilds
    params from their leaves; this process cannot read the other processes' rows, and the
    values were checked where they were made)."""
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, jax.Array) and not value.is_fully_addressable:
        return None
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None


def _check(obj, field: str, ok, what: str) -> None:
    raw = getattr(obj, field)
    value = _concrete(raw)
    if value is None:
        if isinstance(raw, (str, bytes)):
            raise ValueError(f"{type(obj).__name__}.{field} must be a number or numeric array, got {raw!r}")
        return  # traced (checked where the concrete values were made) or a non-array pytree placeholder
    if not np.all(np.isfinite(value)) or not np.all(ok(value)):
        shown = value.item() if value.ndim == 0 else value
        raise ValueError(f"{type(obj).__name__}.{field} must be {what}, got {shown}")


def _positive(obj, *fields):
    for f in fields:
        _check(obj, f, lambda v: v > 0, "> 0")


def _nonnegative(obj, *fields):
    for f in fields:
        _check(obj, f, lambda v: v >= 0, ">= 0")


def _probability(obj, *fields):
    for f in fields:
        _check(obj, f, lambda v: (v >= 0) & (v <= 1), "in [0, 1]")


def _static_int(obj, field: str, minimum: int = 1):
    value = getattr(obj, field)
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{type(obj).__name__}.{field} must be an int >= {minimum}, got {value!r}")


@struct.dataclass
class SafetyParams:
    """Safety mechanism (paper Sec. III-B). Per muscle, every control period.

    Attributes:
      f_thre: [N] tension above which the muscle is relaxed (200; 100 in the
        single-muscle demo, 150 in the IK experiment).
      c_minus: [mm/N] per-step bound on tightening, times ``d = |f - f_thre|``.
      c_plus: [mm/N] per-step bound on relaxing, times ``d``.
      c_gain: [mm/N] maximum relaxation is ``c_gain * d``.
      f_fault: [N] tension assumed when the reading is non-finite [ours]; must
        exceed ``f_thre`` so a broken sensor relaxes the muscle.
      f_clip: [N] full scale of the tension sensor [ours]: readings are clipped to
        ``[-f_clip, f_clip]`` before use, so a spike cannot move the command by more
        than ``c_plus * (f_clip - f_thre)`` in one step and the relaxation stays
        below ``c_gain * (f_clip - f_thre)``; a reading beyond it is implausible
        (the closed loop reports it and does not learn from it). Must be >= f_fault.
    """

    f_thre: Any = 200.0
    c_minus: Any = 0.001
    c_plus: Any = 0.003
    c_gain: Any = 2.0
    f_fault: Any = 400.0
    f_clip: Any = 5000.0

    def __post_init__(self):
        _positive(self, "f_thre", "c_minus", "c_plus", "c_gain", "f_clip")
        _check(self, "f_fault", lambda v: True, "a finite number")
        ft, ff, fc = _concrete(self.f_thre), _concrete(self.f_fault), _concrete(self.f_clip)
        if ft is not None and ff is not None and not np.all(np.isfinite(ff) & (ff > ft)):
            raise ValueError(f"SafetyParams.f_fault must be finite and > f_thre, got {ff} (f_thre={ft})")
        if ff is not None and fc is not None and not np.all(fc >= ff):
            raise ValueError(f"SafetyParams.f_clip must be >= f_fault, got {fc} (f_fault={ff})")


@struct.dataclass
class DANConfig:
    """Danger Avoidance Network shape (paper Sec. III-A): ``m -> 64 -> 64 -> 1``.

    Attributes:
      hidden: widths of the hidden layers, each followed by BatchNorm and ReLU.
      bn_momentum: BatchNorm running-average momentum (Flax convention).
      bn_epsilon: BatchNorm variance floor; keeps identical samples finite.
    """

    hidden: Sequence[int] = static((64, 64))
    bn_momentum: float = static(0.9)
    bn_epsilon: float = static(1e-5)

    def __post_init__(self):
        try:
            hidden = tuple(self.hidden)
        except TypeError:
            raise ValueError(f"DANConfig.hidden must be a sequence of positive ints, got {self.hidden!r}") from None
        if len(hidden) < 1 or any(not isinstance(w, (int, np.integer)) or isinstance(w, bool) or w < 1 for w in hidden):
            raise ValueError(f"DANConfig.hidden must be positive ints, got {self.hidden!r}")
        # A static field must be hashable (the config is a jit static argument).
        object.__setattr__(self, "hidden", tuple(int(w) for w in hidden))
        if not 0.0 <= self.bn_momentum < 1.0:
            raise ValueError(f"DANConfig.bn_momentum must be in [0, 1), got {self.bn_momentum}")
        if not (isinstance(self.bn_epsilon, (int, float)) and 0.0 < self.bn_epsilon < float("inf")):
            # epsilon = 0 turns a batch of identical samples (variance 0) into NaN
            raise ValueError(f"DANConfig.bn_epsilon must be a finite float > 0, got {self.bn_epsilon!r}")


@struct.dataclass
class PretrainParams:
    """Initial training on the geometric model (paper Sec. III-C).

    Attributes:
      widen: [rad] joint limits widened by this much on each side (10 deg).
      noise_std: [mm] Gaussian noise ``C_st`` added to ``l_ref`` at every use.
      f_target: [N] target tension of the joint -> muscle mapping (10 N).
      learning_rate: Adam step size [ours: the paper gives none].
      n_samples, batch_size, epochs: 12000, 100, 100 (static).
    """

    widen: Any = math.radians(10.0)
    noise_std: Any = 3.0
    f_target: Any = 10.0
    learning_rate: Any = 1e-3
    n_samples: int = static(12000)
    batch_size: int = static(100)
    epochs: int = static(100)

    def __post_init__(self):
        _nonnegative(self, "widen", "noise_std", "f_target")
        _positive(self, "learning_rate")
        for f in ("n_samples", "batch_size", "epochs"):
            _static_int(self, f)
        if self.batch_size > self.n_samples:
            raise ValueError("PretrainParams.batch_size must be <= n_samples")


@struct.dataclass
class FitParams:
    """Supervised training of a DAN on labelled commands [ours]: the offline ceiling
    (:func:`dan_jax.pretrain.fit`) and the fleet prior (:func:`dan_jax.pretrain.fleet_prior`).

    Attributes:
      learning_rate: Adam step size, cosine-decayed to 0 over the run.
      batch_size, epochs: static.
    """

    learning_rate: Any = 3e-3
    batch_size: int = static(256)
    epochs: int = static(30)

    def __post_init__(self):
        _positive(self, "learning_rate")
        for f in ("batch_size", "epochs"):
            _static_int(self, f)


@struct.dataclass
class OnlineParams:
    """Online learning of DAN (paper Sec. III-D).

    Attributes:
      c_diff: [mm] keep a datum only if ``||l - l_prev_kept||_2 > c_diff``.
      p_high: keep a dangerous datum if ``p_pred < p_high`` (0.9).
      p_low: keep a safe datum if ``p_pred > p_low`` (0.1).
      learning_rate: momentum-SGD step size [ours: the paper gives none].
      momentum: momentum-SGD coefficient [ours].
      noise_std: [mm] noise added to buffered samples at every update [ours; 0].
      l_max: [mm] keep a datum only if every length is within ``[-l_max, l_max]``
        [ours]: a command metres away from any body is a fault, not evidence, and
        one such row would spoil every update until the FIFO drops it.
      n_thre: update only once the buffer holds more than this (30; traced, so
        it can be swept). ``n_thre >= n_max`` never updates (a valid "collect
        only" setting).
      n_max: buffer capacity (100, static).
      batch_size, epochs: 10 and 3 (static).
      balance: buffer replacement once full [ours]: 0 drops the oldest row (the
        paper's FIFO); 1 drops the oldest row of the class that holds more rows (ties:
        the incoming datum's class), so rare dangerous data are not pushed out by a
        stream of safe false alarms. Traced (> 0.5 means on), so it can be swept.
    """

    c_diff: Any = 20.0
    p_high: Any = 0.9
    p_low: Any = 0.1
    learning_rate: Any = 0.01
    momentum: Any = 0.9
    noise_std: Any = 0.0
    n_thre: Any = 30
    n_max: int = static(100)
    batch_size: int = static(10)
    epochs: int = static(3)
    l_max: Any = 1e4
    balance: Any = 0.0

    def __post_init__(self):
        _nonnegative(self, "c_diff", "noise_std", "n_thre")
        _probability(self, "balance")
        _positive(self, "l_max")
        _probability(self, "p_high", "p_low", "momentum")
        _positive(self, "learning_rate")
        for f in ("n_max", "batch_size", "epochs"):
            _static_int(self, f)
        if self.batch_size > self.n_max:
            raise ValueError("OnlineParams.batch_size must be <= n_max")


@struct.dataclass
class ModifyParams:
    """Muscle-length modification (paper Sec. III-E, first application).

    Minimises ``L(l) = h(l) + c_loss * ||l_ref - l||_2 / length_unit`` by
    ``n_iter`` line-search steps from ``l_ref_current``.

    Attributes:
      c_loss: weight of the distance term (0.01).
      gamma_max: largest step size (0.1); ``n_batch`` sizes
        ``gamma_max * k / n_batch``, ``k = 1..n_batch``, are tried each iteration.
      p_threshold: modify only when ``h(l_ref) > p_threshold`` (0.1).
      length_unit: [mm] the unit lengths are measured in inside ``L`` [ours]. The
        paper's constants only move the command by millimetres per control step if
        the loss is written in metres (1000 mm): then one iteration moves at most
        ``gamma_max * c_loss`` m = 1 mm toward ``l_ref`` where ``h`` is flat.
      max_step: [mm] trust region on one iteration's move [ours]; keeps a steep
        ``h`` from throwing the command far away from both ``l_ref`` and the
        current command.
      max_step_joint: [rad] trust region on one iteration's move of
        :func:`dan_jax.modify.modify_joint` (the joint-space search) [ours].
      slew: [mm per control step] the command sent moves at most this far (norm) from
        the command sent last, on every step [ours]; ``inf`` (default) is the paper.
        Without it, the command snaps back to ``l_ref`` in one step when the flag clears
        (benchmarks/results/modification_study_cpu.md); 2 mm is above the random
        motion's own speed (< 1.93 mm per step), so unmodified motion is not limited.
      leash: [mm] the command sent stays at most this far (norm) from ``l_ref`` [ours];
        ``inf`` (default) is the paper. A judge that flags every fast shortening (the
        wire DAN, ``dan_input="length+tension+wire"``) otherwise lets the command drift
        from ``l_ref`` step by step until the arm hangs slack. Applied before ``slew``,
        which still bounds the move sent.
      method: ``"gradient"`` (default: the paper's equation, line search on ``L``),
        ``"approach"`` (the paper's prose: walk from the current command toward
        ``l_ref`` in ``n_iter`` equal steps and stop before predicted danger) or
        ``"hold"`` (send the current command again while ``l_ref`` is flagged) (static).
      n_batch, n_iter: 10 and 30 (static).
      relax: [mm] with ``method="approach"`` and ``n_relax > 0`` [ours]: when the current
        command is itself flagged (no point of the walk toward ``l_ref`` starts safe),
        also try the current command with every muscle lengthened by
        ``relax * k / n_relax``, ``k = 1..n_relax``, and send the least-lengthened one
        judged safe. Lengthening a muscle lowers its tension (what the safety mechanism
        does, one muscle at a time, once the tension has passed ``f_thre``); 1 mm on
        every muscle moves the command ``sqrt(m)`` mm, so ``slew`` still bounds the move
        sent per step.
      n_relax: number of lengthened candidates (0: none, the paper's walk only) (static).
    """

    c_loss: Any = 0.01
    gamma_max: Any = 0.1
    p_threshold: Any = 0.1
    length_unit: Any = 1000.0
    max_step: Any = 5.0
    max_step_joint: Any = 0.05
    slew: Any = float("inf")
    leash: Any = float("inf")
    method: str = static("gradient")
    n_batch: int = static(10)
    n_iter: int = static(30)
    relax: Any = 2.0
    n_relax: int = static(0)

    def __post_init__(self):
        _nonnegative(self, "c_loss", "relax")
        _positive(self, "gamma_max", "length_unit", "max_step", "max_step_joint")
        for name in ("slew", "leash"):  # +inf allowed: no limit (the paper)
            raw = getattr(self, name)
            v = _concrete(raw)
            if isinstance(raw, (str, bytes)) or v is not None and (np.any(np.isnan(v)) or np.any(v <= 0)):
                raise ValueError(f"ModifyParams.{name} must be > 0 (inf: no limit), got {raw!r}")
        if self.method not in ("gradient", "approach", "hold"):
            raise ValueError(f"ModifyParams.method must be 'gradient', 'approach' or 'hold', got {self.method!r}")
        _probability(self, "p_threshold")
        _static_int(self, "n_batch")
        _static_int(self, "n_iter", minimum=0)
        _static_int(self, "n_relax", minimum=0)
        if self.n_relax and self.method != "approach":
            raise ValueError(f"ModifyParams.n_relax > 0 needs method='approach', got method={self.method!r}")


@struct.dataclass
class CommandParams:
    """The paper's random-motion protocol (Sec. IV-B) [ours where the paper is silent].

    A new random joint target, uniform within the geometric model's limits (shrunk
    by ``margin``), every ``period`` seconds; the joint target moves there from the
    previous one along a minimum-jerk profile; the target tension is drawn per
    muscle, uniform in ``[f_low, f_high]``, and interpolated the same way.

    Attributes:
      period: [s] time from one random target to the next.
      margin: [rad] distance kept from the geometric model's joint limits.
      f_low, f_high: [N] range of the random target tension.
    """

    period: Any = 2.0
    margin: Any = 0.0
    f_low: Any = 10.0
    f_high: Any = 40.0

    def __post_init__(self):
        _positive(self, "period")
        _nonnegative(self, "margin", "f_low", "f_high")
        lo, hi = _concrete(self.f_low), _concrete(self.f_high)
        if lo is not None and hi is not None and not np.all(lo <= hi):
            raise ValueError(f"CommandParams.f_low must be <= f_high, got {lo} > {hi}")


def _static_fields(obj, prefix: str = "") -> dict:
    """``{"path.field": value}`` of every static (shape-fixing) field, recursively."""
    out = {}
    for f in getattr(obj, "__dataclass_fields__", {}).values():
        value = getattr(obj, f.name)
        if not f.metadata.get("pytree_node", True):
            out[prefix + f.name] = value
        else:
            out.update(_static_fields(value, prefix + f.name + "."))
    return out


def stack(configs: Sequence[Any]):
    """Stack same-structure params into one pytree with a leading sweep axis.

    Raises ValueError naming the field if two configs differ in a static field
    (those fix shapes, so they cannot be swept in one program).
    """
    if len(configs) == 0:
        raise ValueError("stack() needs at least one config")
    ref = jax.tree.structure(configs[0])
    for i, c in enumerate(configs[1:], 1):
        if jax.tree.structure(c) != ref:
            a, b = _static_fields(configs[0]), _static_fields(c)
            diff = {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}
            raise ValueError(
                f"stack(): config {i} differs from config 0 in static (shape-fixing) fields "
                f"{diff or type(c).__name__}; only traced fields can be swept"
            )
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x, jnp.float32) for x in xs]), *configs)
