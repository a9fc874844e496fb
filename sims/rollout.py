"""Open-loop rollouts of a plant: a ``lax.scan`` of ``plant.step`` over a command sequence.

Used by tests, the calibration benchmark and the renderer; the closed loop with safety and
DAN lives in `dan_jax`.
"""

from __future__ import annotations

import jax

from dan_jax.plant import Plant


def rollout(plant: Plant, key, commands, state, model):
    """Apply ``commands`` (T, m) [mm] one per control period.

    Returns ``(final_state, measurements)`` with every `Measurement` leaf stacked over T.
    """
    keys = jax.random.split(key, commands.shape[0])

    def body(s, xs):
        k, c = xs
        return plant.step(k, c, s, model)

    return jax.lax.scan(body, state, (keys, commands))


def open_loop(plant: Plant, in_axes):
    """:func:`rollout` vmapped over arms: ``(keys[N], commands[N, T, m], states[N], models)
    -> (states, meas[N, T])``. The plant alone (no safety mechanism, no DAN); the closed
    loop on many arms is :func:`dan_jax.loop.batched_rollout`."""
    return jax.vmap(lambda k, c, s, m: rollout(plant, k, c, s, m), in_axes=(0, 0, 0, in_axes))
