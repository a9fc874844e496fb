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

:func:`lookahead_rows` [ours, simulation only] turns the look-ahead into training data: a
motion whose every ``stride``-th step asks it about the candidates modification would
weigh there, so a DAN can be fitted to the ceiling's answers (the distilled look-ahead,
``examples/muscle_modification.py --prior-label lookahead``).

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

from dan_jax import loop, modify, network, safety
from dan_jax.params import DANConfig

Judge = Callable[[jax.Array], jax.Array]  # l (m,) [mm] -> p ()
Builder = Callable  # (loop_state, model, loop_params, key) -> Judge
_FRESH = 0x5EED  # lookahead(noise="fresh") folds this into the loop's key: a draw the arm never sees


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


def lookahead(plant, horizon: int = 10, noise: str = "replay") -> Builder:
    """Simulation-only ceiling [ours]: would holding ``l`` for ``horizon`` steps pass ``f_thre``?

    Each call steps a *copy* of the plant and safety state (``horizon`` control periods
    of ``plant.step``, the relaxation applied as the loop applies it). With
    ``noise="replay"`` and the loop's key (as ``LoopConfig.judge`` gives it), it replays
    the plant noise the arm will see on those steps (:func:`dan_jax.loop.plant_keys`): a
    clairvoyant judge. ``noise="fresh"`` draws other noise instead (keys folded from the
    loop's, never the arm's own): a judge that knows the arm but not its future noise.
    Every candidate sees the same noise. ``p`` is 1 if any measured tension exceeds
    ``params.safety.f_thre`` (or is non-finite) on any of those steps, else 0. Cost:
    ``horizon`` plant steps per candidate.
    """
    if not isinstance(horizon, int) or horizon < 1:
        raise ValueError(f"horizon must be an int >= 1 (control steps), got {horizon!r}")
    if noise not in ("replay", "fresh"):
        raise ValueError(f"noise must be 'replay' or 'fresh', got {noise!r}")

    def build(state, model, params, key) -> Judge:
        keys = loop.plant_keys(key if noise == "replay" else jax.random.fold_in(key, _FRESH), horizon)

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


def lookahead_rows(
    plant, geometric, horizon: int = 10, stride: int = 50, n_walk: int = 2, dan_input: str = "length+tension"
):
    """One arm's rollout whose every ``stride``-th step labels modification's candidates [ours].

    ``rollout(state, model, params, n_steps) -> (state, rows)`` runs the loop of
    ``LoopConfig(learn=False, dan_input=dan_input)`` (no modification; the state needs a
    2m-input DAN, or a 3m-input one for ``"length+tension+wire"``) and, at every ``stride``-th step, holds each candidate that
    :func:`dan_jax.modify.modify` (``method="approach"``) would weigh there on a copy of
    the arm for ``horizon`` steps (:func:`lookahead`, with the step's key, as
    ``LoopConfig.judge`` calls it): ``l_ref``, the command already sent, ``n_walk``
    random interior points of the walk between them, and the ``params.modify.n_relax``
    lengthened copies (:func:`dan_jax.modify.approach_points`). The judge steps copies,
    so the motion is the plain loop's.

    ``rows`` (leading axis ``n_steps // stride``): ``l`` (K, m) [mm] the candidates,
    ``f`` (m,) [N] the reading before the step (what a tension DAN sees beside each),
    with ``"length+tension+wire"`` also ``w`` (m,) [mm] the wire length measured before it,
    ``p`` (K,) the look-ahead's 0/1 labels, ``ok`` () the step was healthy. Rows from
    other arms than those a DAN will judge make it a prior of the look-ahead's answers.
    """
    if not (isinstance(stride, int) and stride >= 1 and isinstance(n_walk, int) and n_walk >= 0):
        raise ValueError(f"stride must be an int >= 1 and n_walk an int >= 0, got {stride!r}, {n_walk!r}")
    if dan_input not in loop.READING_INPUTS:
        raise ValueError(f"dan_input must be one of {loop.READING_INPUTS}, got {dan_input!r}")
    config = loop.LoopConfig(learn=False, record_vectors=True, dan_input=dan_input)
    step = loop.make_step(plant, geometric, config)
    look = lookahead(plant, horizon)

    def rollout(state, model, params, n_steps: int):
        if n_steps % stride:
            raise ValueError(f"n_steps ({n_steps}) must be a multiple of stride ({stride})")
        mp = params.modify
        n_path = mp.n_iter + 1
        walk = min(n_walk, max(n_path - 2, 0))

        def plain(s, _):
            return step(s, model, params)[0], None

        def block(s, _):
            s, _ = jax.lax.scan(plain, s, None, length=stride - 1)
            new, rec = step(s, model, params)
            pts = modify.approach_points(rec.vectors["l_ref"], s.l_sent, mp)
            inner = 1 + jax.random.choice(jax.random.fold_in(s.key, 1), max(n_path - 2, 1), (walk,), replace=False)
            idx = jnp.concatenate([jnp.array([n_path - 1, 0]), inner, jnp.arange(n_path, pts.shape[0])])
            cands = pts[idx]
            p = jax.vmap(look(s, model, params, s.key))(cands)
            ok = (rec.fault == 0) & rec.finite & jnp.all(jnp.isfinite(s.f_last))
            wire = {} if isinstance(s.w_last, tuple) else dict(w=s.w_last)
            return new, dict(l=cands, f=s.f_last, p=p, ok=ok, **wire)

        return jax.lax.scan(block, state, None, length=n_steps // stride)

    return rollout
