"""A peer learner: an online kernel perceptron with a fixed support set, Fastron-style [ours].

Fastron (Das, Gupta & Yip 2017; Das & Yip, T-RO 2020) learns a configuration-space
collision boundary as ``f(x) = sum_i alpha_i K(x, s_i)`` over a bounded set of support
points ``s_i`` with an RBF kernel ``K(x, s) = exp(-gamma ||x - s||^2)``, and corrects
it online. Here it is fed the DAN's own stream (commands ``l`` [mm] and danger labels)
with the same memory budget as the DAN's buffer (``support_size`` rows = ``n_max``):

* inputs are normalised like the DAN's (``(l - mean) / scale``, from the geometric
  model's range), so ``gamma`` is in units of that scale;
* a datum with label ``y`` (+1 danger, -1 safe) is *misclassified* if ``y f(x) <= 0``;
  a misclassified datum (and, like the DAN's rule, one at least ``c_diff`` [mm] from the
  last one kept) becomes a support point with the one-step correction
  ``alpha = r_y y - f(x)``, so that ``f(x) = r_y y`` right after (``r_+ = beta``, the
  conditional bias towards danger, ``r_- = 1``);
* with the support set full, the most redundant point goes first: the largest
  ``y_i (f(s_i) - alpha_i)``, i.e. the one best classified by the others (Fastron's
  removal rule), so the budget is spent near the boundary.

The danger score is ``sigmoid(f(x))``: ``> 0.5`` is the perceptron's own decision
(``f > 0``). Pure and fixed-shape: :func:`step` runs under ``jax.vmap`` over arms and
over stacked :class:`KernelParams`; :func:`learner` plugs it into
:func:`dan_jax.replay.replay`.

Example::

    >>> import jax.numpy as jnp
    >>> from dan_jax import kernel
    >>> s = kernel.init(jnp.zeros(2), jnp.ones(2), support_size=8)
    >>> s, info = kernel.step(jnp.array([0.0, 0.0]), 1.0, s, kernel.KernelParams())
    >>> bool(info.added), float(kernel.predict(s, jnp.zeros(2))) > 0.5
    (True, True)
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from dan_jax import replay


@struct.dataclass
class KernelParams:
    """Sweepable numbers of the kernel perceptron (traced leaves).

    Attributes:
      gamma: RBF width [1 / normalised unit^2]: ``K = exp(-gamma ||z - s||^2)``.
      beta: conditional bias: a dangerous datum is corrected to ``f = beta`` (safe: -1).
      c_diff: [mm] a datum is kept only this far from the last one kept (0: every
        misclassified datum, as Fastron).
      l_max: [mm] commands beyond this are never kept (as ``OnlineParams.l_max``).
    """

    gamma: Any = 1.0
    beta: Any = 1.0
    c_diff: Any = 0.0
    l_max: Any = 1e4


class KernelState(NamedTuple):
    support: jax.Array  # (S, m) normalised support points
    alpha: jax.Array  # (S,) weights (0 for empty slots)
    label: jax.Array  # (S,) +1 / -1 (0 for empty slots)
    used: jax.Array  # (S,) bool
    mean: jax.Array  # (m,) [mm] input normalisation
    scale: jax.Array  # (m,) [mm]
    last_l: jax.Array  # (m,) [mm] last kept command
    has_last: jax.Array  # () bool
    n_updates: jax.Array  # () int32


class KernelInfo(NamedTuple):
    p_pred: jax.Array  # () score before this step's update
    added: jax.Array  # () bool


def init(mean, scale, support_size: int = 100) -> KernelState:
    """An empty support set; ``mean`` / ``scale`` (m,) [mm] normalise the input
    (e.g. a DAN's ``variables["norm"]``)."""
    mean = jnp.asarray(mean, jnp.float32)
    scale = jnp.asarray(scale, jnp.float32)
    if mean.ndim != 1 or scale.shape != mean.shape:
        raise ValueError(f"mean and scale must be (m,) vectors of one shape, got {mean.shape}, {scale.shape}")
    if not isinstance(support_size, int) or support_size < 1:
        raise ValueError(f"support_size must be a positive int, got {support_size!r}")
    m = mean.shape[0]
    return KernelState(
        support=jnp.zeros((support_size, m), jnp.float32),
        alpha=jnp.zeros((support_size,), jnp.float32),
        label=jnp.zeros((support_size,), jnp.float32),
        used=jnp.zeros((support_size,), bool),
        mean=mean,
        scale=jnp.where(scale > 1e-6, scale, 1.0),
        last_l=jnp.zeros((m,), jnp.float32),
        has_last=jnp.zeros((), bool),
        n_updates=jnp.zeros((), jnp.int32),
    )


def _z(state: KernelState, l):
    return (jnp.asarray(l, jnp.float32) - state.mean) / state.scale


def _gram(state: KernelState, z, params: KernelParams):
    d2 = jnp.sum((z[..., None, :] - state.support) ** 2, axis=-1)
    return jnp.where(state.used, jnp.exp(-params.gamma * d2), 0.0)


def score(state: KernelState, l, params: KernelParams = KernelParams()) -> jax.Array:
    """``f(l)`` for ``l`` (..., m) [mm]; 0 with an empty support set."""
    return _gram(state, _z(state, l), params) @ state.alpha


def predict(state: KernelState, l, params: KernelParams = KernelParams()) -> jax.Array:
    """Danger score ``sigmoid(f(l))`` in [0, 1]; ``> 0.5`` is the perceptron's decision."""
    return jax.nn.sigmoid(score(state, l, params))


def should_keep(l, p, f, state: KernelState, params: KernelParams) -> jax.Array:
    """Misclassified (``y f <= 0``), moved ``> c_diff`` since the last kept, finite, plausible."""
    y = jnp.where(p > 0.5, 1.0, -1.0)
    wrong = y * f <= 0.0
    moved = ~state.has_last | (jnp.linalg.norm(l - state.last_l) > params.c_diff)
    ok = jnp.all(jnp.isfinite(l)) & jnp.isfinite(p) & jnp.isfinite(f) & jnp.all(jnp.abs(l) <= params.l_max)
    return wrong & moved & ok


def add(l, p, f, state: KernelState, params: KernelParams) -> KernelState:
    """Make ``l`` a support point with the one-step correction (evicting the most
    redundant point when full)."""
    z = _z(state, l)
    y = jnp.where(p > 0.5, 1.0, -1.0)
    # redundancy of each support point: its margin without its own weight
    f_s = _gram(state, state.support, params) @ state.alpha
    redundancy = jnp.where(state.used, state.label * (f_s - state.alpha), -jnp.inf)
    free = jnp.argmin(state.used)  # first empty slot
    slot = jnp.where(jnp.all(state.used), jnp.argmax(redundancy), free)
    # remove the evicted point's contribution before correcting at z
    evicted = state._replace(alpha=state.alpha.at[slot].set(0.0), used=state.used.at[slot].set(False))
    f_now = _gram(evicted, z, params) @ evicted.alpha
    r = jnp.where(y > 0, params.beta, 1.0)
    del f  # the score with the evicted point still in is stale
    return evicted._replace(
        support=evicted.support.at[slot].set(z),
        alpha=evicted.alpha.at[slot].set(r * y - f_now),
        label=evicted.label.at[slot].set(y),
        used=evicted.used.at[slot].set(True),
        last_l=jnp.asarray(l, jnp.float32),
        has_last=jnp.ones((), bool),
        n_updates=state.n_updates + 1,
    )


def step(l, p, state: KernelState, params: KernelParams = KernelParams()) -> tuple[KernelState, KernelInfo]:
    """One online step for one arm: score ``l`` (m,) [mm], keep and correct if misclassified."""
    l = jnp.asarray(l, jnp.float32)
    p = jnp.asarray(p, jnp.float32)
    if l.shape != state.mean.shape or p.shape != ():
        raise ValueError(f"l must be {state.mean.shape} [mm] and p a scalar, got {l.shape}, {p.shape}")
    f = score(state, l, params)
    keep = should_keep(l, p, f, state, params)
    new = add(l, p, f, state, params)
    state = jax.tree.map(lambda a, b: jnp.where(keep, a, b), new, state)
    return state, KernelInfo(p_pred=jax.nn.sigmoid(f), added=keep)


def learner() -> replay.Learner:
    """The kernel perceptron as a :class:`dan_jax.replay.Learner` (its model is its state)."""

    def keep(state, x, p, s, params):
        return jax.vmap(lambda xi, pi, si: should_keep(xi, pi, si, state, params))(x, p, s)

    return replay.Learner(
        score=score,
        keep=keep,
        apply=lambda state, x, p, s, key, params: add(x, p, s, state, params),
        model=lambda s: s,
        finish=lambda s, key: s,
    )
