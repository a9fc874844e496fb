"""Judges of danger: anything ``l [mm] -> p`` in [0, 1] that modification and IK consult.

Muscle-length modification (:func:`dan_jax.modify.modify`) and prioritized IK
(:func:`dan_jax.ik.solve_avoiding`) take the judge as a plain function of the command.
The closed loop builds one per control step from what it knows at that step
(``LoopConfig.judge``), a *builder* ``(state, model, params, key) -> (l -> p)``:

* :func:`dan` — the learned DAN (the default: the paper);
* :func:`lookahead` [ours, simulation only] — forks the arm's plant and safety state,
  holds the candidate command for ``horizon`` control steps through the safety
  mechanism, and calls it dangerous (``p = 1``) if any measured tension would pass
  ``f_thre`` (what makes the mechanism relax). No judge can tell modification more
  about this arm and this motion within ``horizon`` steps, so modification with it is
  the ceiling of what modification can do with that foresight (a danger already
  unavoidable ``horizon`` steps ahead it cannot help, where a learned DAN may flag
  earlier). It is a pure function of the loop state: the arm's own state is never
  advanced by it (tested);
* :func:`constant` — a fixed ``l -> p`` (a user's own model, a rule, a stand-in).

A look-ahead judge is a step function (p in {0, 1}) with no useful gradient: use it
with ``ModifyParams(method="approach")`` (candidates along the way to ``l_ref``) or
``"hold"``, not with the gradient line search.

Example::

    >>> import jax.numpy as jnp
    >>> from dan_jax import judge
    >>> build = judge.constant(lambda l: (l[0] > 110.0).astype(jnp.float32))
    >>> h = build(None, None, None, None)
    >>> float(h(jnp.array([120.0])))
    1.0
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from dan_jax import loop, network, safety
from dan_jax.params import DANConfig

Judge = Callable[[jax.Array], jax.Array]  # l (m,) [mm] -> p ()
Builder = Callable  # (loop_state, model, loop_params, key) -> Judge


def dan(config: DANConfig = DANConfig()) -> Builder:
    """The arm's current DAN: ``h(l) = network.predict(state.learner.variables, l)``
    (``h([l, f])`` with the newest reading ``f`` for a DAN on lengths and tension)."""

    def build(state, model, params, key) -> Judge:
        v = state.learner.variables
        if isinstance(state.f_last, tuple):
            return lambda l: network.predict(v, l, config)
        return lambda l: network.predict(v, jnp.concatenate([l, state.f_last], -1), config)

    return build


def constant(fn: Judge) -> Builder:
    """A judge that does not depend on the loop state (e.g. a user's own model)."""
    return lambda state, model, params, key: fn


def lookahead(plant, horizon: int = 10) -> Builder:
    """Simulation-only ceiling [ours]: would holding ``l`` for ``horizon`` steps pass ``f_thre``?

    Each call steps a *copy* of the plant and safety state (``horizon`` control periods
    of ``plant.step``, the relaxation applied as the loop applies it). Given the loop's
    key (as ``LoopConfig.judge`` gives it), it replays the plant noise the arm will see on
    those steps (:func:`dan_jax.loop.plant_keys`); every candidate sees the same noise.
    ``p`` is 1 if any measured tension exceeds ``params.safety.f_thre`` (or is non-finite)
    on any of those steps, else 0. Cost: ``horizon`` plant steps per candidate.
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an int >= 1 (control steps), got {horizon!r}")

    def build(state, model, params, key) -> Judge:
        keys = loop.plant_keys(key, horizon)

        def h(l):
            def body(carry, k):
                ps, ss = carry
                ps, meas = plant.step(k, safety.command(l, ss), ps, model)
                ss, info = safety.step(ss, meas.tension, params.safety)
                return (ps, ss), jnp.any(info.over)

            _, over = jax.lax.scan(body, (state.plant, state.safety), keys)
            return jnp.any(over).astype(jnp.float32)

        return h

    return build
