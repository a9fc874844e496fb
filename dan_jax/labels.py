"""Danger labels: what counts as "dangerous" for one control step.

A label function maps ``(safety_info, measurement) -> p`` with ``p`` a float32
scalar in {0, 1} (any value in [0, 1] is accepted by the learner). The paper's
definition is one example; users pass their own pure function to the closed loop.

Example::

    >>> import jax.numpy as jnp
    >>> from dan_jax import labels
    >>> label = labels.tension_over(150.0)
    >>> float(label(None, jnp.array([100.0, 151.0])))
    1.0
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

LabelFn = Callable[[Any, Any], jax.Array]


def _tension_of(measurement) -> jax.Array:
    return getattr(measurement, "tension", measurement)


def safety_active(safety_info, measurement=None) -> jax.Array:
    """The paper's label (eq. 2): 1 if the safety mechanism relaxes any muscle (dl > 0)."""
    return jnp.any(safety_info.active).astype(jnp.float32)


def tension_over(f_max) -> LabelFn:
    """1 if any measured tension exceeds ``f_max`` [N] (or is non-finite)."""

    def label(safety_info, measurement) -> jax.Array:
        f = _tension_of(measurement)
        return jnp.any(~(f <= f_max) | ~jnp.isfinite(f)).astype(jnp.float32)  # -inf is a broken sensor too

    return label


def any_of(*fns: LabelFn) -> LabelFn:
    """1 if any of the given labels is 1 (e.g. safety active or a contact flag)."""

    def label(safety_info, measurement) -> jax.Array:
        return jnp.max(jnp.stack([jnp.asarray(fn(safety_info, measurement), jnp.float32) for fn in fns]))

    return label


def ahead(over, horizon: int) -> jax.Array:
    """Hindsight label of a recorded stream [ours]: 1 at step ``t`` if ``over`` is true at any
    of steps ``t .. t + horizon - 1`` ("this command leads to danger within the horizon").

    ``over`` (..., T) bool, e.g. "some tension above f_thre after the command of step t";
    the last steps look only as far as the stream goes. Not a per-step label function:
    it needs the future, so it serves offline fits and replays (:mod:`dan_jax.replay`)
    of recorded streams, and a learner that may wait ``horizon`` steps for its label.

    >>> ahead(jnp.array([0, 0, 0, 1, 0, 0], bool), 2).astype(int).tolist()
    [0, 0, 1, 1, 0, 0]
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an int >= 1 (steps), got {horizon!r}")
    over = jnp.asarray(over, bool)
    T = over.shape[-1]
    cs = jnp.concatenate([jnp.zeros(over.shape[:-1] + (1,), jnp.int32), jnp.cumsum(over, -1, dtype=jnp.int32)], -1)
    ends = jnp.minimum(jnp.arange(T) + horizon, T)
    return (cs[..., ends] - cs[..., :T]) > 0
