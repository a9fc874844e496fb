"""Online learning replayed on a recorded stream, event by event [ours].

With muscle-length modification off, the closed loop's commands do not depend on the
DAN: the learner's whole history is a function of the stream of commands and labels
it sees, ``(x_t, p_t)``. So learners can be compared on *one* recorded stream without
physics, as a real robot's log would be replayed.

Replaying step by step would pay an update (or, under ``vmap``, every arm's masked
update) on every step. But an online learner of this kind only changes at the steps
where it keeps a datum; between them its predictions are those of a fixed network.
:func:`replay` therefore scores a window of upcoming steps at once, jumps to the first
step the learner keeps, applies it, and goes on from the next step. It visits each kept
datum once, and each window once, so ``T`` steps cost about ``T / window + kept``
iterations instead of ``T``.

For the paper's learner (:func:`dan`) the result is the closed loop's own learner
(``LoopConfig(learn=True)``, ``update_every=1``) on the same stream: the same rule
(:func:`dan_jax.online.should_keep`), the same update (:func:`dan_jax.online.update_pending`),
with the key the loop's learner holds at that step (:func:`key_chain`), so the same
shuffles. Only the forward passes run in windows instead of one by one (tested equal on
a toy plant). Any learner with the three functions of :class:`Learner` replays the same
way (:mod:`dan_jax.kernel`'s kernel perceptron does).

Snapshots: ``snapshot_steps`` (static) are the step counts after which the learner's
model is copied out, as :func:`dan_jax.experiments.learn` snapshots the loop's DAN.

Example::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import network, online, replay, OnlineParams
    >>> v = network.init(jax.random.key(0), 3)
    >>> s0 = online.init(jax.random.key(1), v, OnlineParams())
    >>> x = jnp.linspace(0.0, 200.0, 300)[:, None] * jnp.ones(3)  # [mm]
    >>> p = (x[:, 0] > 150.0).astype(jnp.float32)
    >>> res = replay.replay(replay.dan(), s0, x, p, (0, 300), OnlineParams())
    >>> int(res.kept.sum()) > 0, res.snapshots["norm"]["mean"].shape
    (True, (2, 3))
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from dan_jax import network, online
from dan_jax.params import DANConfig


class Learner(NamedTuple):
    """What :func:`replay` needs of an online learner (all pure, one arm).

    Attributes:
      score: ``(state, x (W, m), params) -> (W,)`` the learner's prediction for each row.
      keep: ``(state, x (W, m), p (W,), score (W,), params) -> (W,) bool``: would it
        keep each row, were it the next one (its state unchanged until it keeps one)?
      apply: ``(state, x (m,), p (), score (), key, params) -> state``: keep one datum
        and learn from it; ``key`` is the learner's key before this step.
      model: ``state -> pytree`` copied out at each snapshot.
      finish: ``(state, key) -> state``, given the key after the last step.
    """

    score: Callable
    keep: Callable
    apply: Callable
    model: Callable
    finish: Callable


class Replayed(NamedTuple):
    state: Any  # the learner after the whole stream
    snapshots: Any  # model(state) after each of snapshot_steps, stacked on a leading axis
    kept: jax.Array  # (T,) bool, steps whose datum was kept
    iterations: jax.Array  # () int32 while-loop iterations (windows + kept data + snapshots)


def key_chain(key: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """``(keys, last)``: the key an :class:`~dan_jax.online.OnlineState` holds before each
    of ``n`` closed-loop steps (``online.update_pending`` splits it once per step), and after."""

    def body(k, _):
        return jax.random.split(k)[0], k

    last, keys = jax.lax.scan(body, key, None, length=n)
    return keys, last


def dan(config: DANConfig = DANConfig()) -> Learner:
    """The paper's online learner (:mod:`dan_jax.online`) as a :class:`Learner`."""

    def score(state, x, params):
        return network.predict(state.variables, x, config)

    def keep(state, x, p, s, params):
        return jax.vmap(lambda xi, pi, si: online.should_keep(xi, pi, si, state, params))(x, p, s)

    def apply(state, x, p, s, key, params):
        state, _ = online.accumulate(x, p, state._replace(key=key), params, s)
        state, *_ = online.update_pending(state, params, config)
        return state

    return Learner(
        score=score, keep=keep, apply=apply, model=lambda s: s.variables, finish=lambda s, key: s._replace(key=key)
    )


def _checked_stream(x, p, snapshot_steps, window: int):
    """``(x, p, snaps)`` as float32 arrays and a tuple of ints, or a ValueError naming the bad argument."""
    x = jnp.asarray(x, jnp.float32)
    p = jnp.asarray(p, jnp.float32)
    T = x.shape[0]
    if p.shape != (T,):
        raise ValueError(f"p must have shape ({T},) to match x {x.shape}, got {p.shape}")
    snaps = tuple(int(s) for s in snapshot_steps)
    if list(snaps) != sorted(snaps) or any(not 0 <= s <= T for s in snaps):
        raise ValueError(f"snapshot_steps must be sorted within [0, {T}], got {snapshot_steps}")
    if not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be a positive int, got {window!r}")
    return x, p, snaps


def replay(learner: Learner, state, x, p, snapshot_steps, params, window: int = 256) -> Replayed:
    """Run ``learner`` over the stream ``(x, p)`` of one arm, event by event.

    Args:
      learner: e.g. :func:`dan` or :func:`dan_jax.kernel.learner`.
      state: the learner's initial state (its ``key`` field, if any, seeds :func:`key_chain`).
      x: (T, m) inputs in stream order (the loop's ``l_target`` [mm]).
      p: (T,) labels; NaN where the learner is given no datum (faults).
      snapshot_steps: static, sorted step counts in ``[0, T]``.
      params: the learner's params (traced; vmap over them for a sweep).
      window: static, steps scored per iteration.

    Returns a :class:`Replayed`. ``jax.vmap`` over arms (and params) as usual.
    """
    x, p, snaps = _checked_stream(x, p, snapshot_steps, window)
    T, m = x.shape
    W, n_snap = window, len(snaps)
    has_key = hasattr(state, "key")
    keys, last_key = key_chain(state.key, T) if has_key else (None, None)
    # padding: windows near the end read rows that are never kept (NaN label)
    xp = jnp.concatenate([x, jnp.zeros((W, m), x.dtype)])
    pp = jnp.concatenate([p, jnp.full((W,), jnp.nan, p.dtype)])
    snap_at = jnp.asarray(snaps + (T + 1,), jnp.int32)  # sentinel past the end
    model0 = learner.model(state)
    # one scratch slot past the end takes the writes of iterations that record nothing
    stack = jax.tree.map(lambda a: jnp.zeros((n_snap + 1,) + jnp.shape(a), jnp.result_type(a)), model0)

    def cond(c):
        _, t, i, *_ = c
        return (t < T) | (i < n_snap)

    def body(c):
        st, t, i, stack, kept, n_it = c
        nxt = snap_at[i]
        at_snap = t == nxt
        stack = jax.tree.map(
            lambda s, a: jax.lax.dynamic_update_index_in_dim(s, a, jnp.where(at_snap, i, n_snap), 0),
            stack,
            learner.model(st),
        )
        end = jnp.minimum(jnp.minimum(t + W, nxt), T)
        xw = jax.lax.dynamic_slice_in_dim(xp, t, W)
        pw = jax.lax.dynamic_slice_in_dim(pp, t, W)
        sw = learner.score(st, xw, params)
        live = (t + jnp.arange(W)) < end
        k = learner.keep(st, xw, pw, sw, params) & live & ~at_snap
        hit = jnp.any(k)
        j = jnp.argmax(k)
        s = t + j
        key = keys[jnp.minimum(s, T - 1)] if has_key else None
        new = learner.apply(st, xw[j], pw[j], sw[j], key, params)
        st = jax.tree.map(lambda a, b: jnp.where(hit, a, b), new, st)
        kept = kept.at[jnp.where(hit, s, T)].set(True)
        t = jnp.where(at_snap, t, jnp.where(hit, s + 1, end))
        return st, t, i + at_snap.astype(jnp.int32), stack, kept, n_it + 1

    init = (
        state,
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
        stack,
        jnp.zeros((T + 1,), bool),
        jnp.zeros((), jnp.int32),
    )
    st, _, _, stack, kept, n_it = jax.lax.while_loop(cond, body, init)
    st = learner.finish(st, last_key)
    return Replayed(state=st, snapshots=jax.tree.map(lambda s: s[:n_snap], stack), kept=kept[:T], iterations=n_it)


class AsyncReplayed(NamedTuple):
    state: Any  # the controller's learner after the whole stream (an update still in flight swapped in)
    snapshots: Any  # the network in use after each of snapshot_steps, stacked on a leading axis
    kept: jax.Array  # (T,) bool, steps whose datum was kept
    swapped: jax.Array  # (T,) bool, steps after which an update was swapped in
    iterations: jax.Array  # () int32


def replay_async(
    state: online.OnlineState,
    x,
    p,
    snapshot_steps,
    params,
    lag: int,
    window: int = 256,
    config: DANConfig = DANConfig(),
) -> AsyncReplayed:
    """The paper's learner under the asynchronous schedule, replayed on a recorded stream.

    The schedule of ``ControllerConfig(schedule="async")`` with
    ``dan_jax.driver.AsyncLearner(lag=lag, block=True)``, step for step: the control step
    only buffers; in the period exchange after the step that keeps datum ``i`` (if no
    update is in flight) :func:`dan_jax.online.update_pending` runs on the learner as it is
    then, and its network, optimizer state, key and update count replace the learner's in
    the exchange after datum ``i + lag``, whose next-but-one datum is the first scored by the
    new network (the step after an exchange has already predicted with the old one). Data
    kept while an update is in flight are trained on by the next one, submitted at the swap.
    Tested equal to the host loop of the controller and the :class:`~dan_jax.driver.AsyncLearner`.

    Like :func:`replay`, the stream is scored a window at a time and the loop jumps to the
    next event (a kept datum or a swap), so it runs under ``jax.vmap`` over arms and lags in
    about ``T / window + kept + swaps`` iterations instead of a host loop of ``T`` periods.

    Args:
      state: the learner's initial :class:`~dan_jax.online.OnlineState`.
      x: (T, m) the commands the learner is given, in stream order [mm].
      p: (T,) their labels; NaN where none is given.
      snapshot_steps: static sorted step counts in ``[0, T]``: the learner's network after
        that many data and their period exchanges.
      params: :class:`~dan_jax.params.OnlineParams` (traced).
      lag: traced int >= 0, periods from submit to swap.
      window: static, steps scored per iteration.
      config: network shape.
    """
    x, p, snaps = _checked_stream(x, p, snapshot_steps, window)
    T, m = x.shape
    if isinstance(lag, int) and lag < 0:
        raise ValueError(f"lag must be >= 0 periods, got {lag}")
    lag = jnp.asarray(lag, jnp.int32)
    W, n_snap = window, len(snaps)
    xp = jnp.concatenate([x, jnp.zeros((W, m), x.dtype)])
    pp = jnp.concatenate([p, jnp.full((W,), jnp.nan, p.dtype)])
    snap_at = jnp.asarray(snaps + (T + 1,), jnp.int32)
    stack = jax.tree.map(lambda a: jnp.zeros((n_snap + 1,) + jnp.shape(a), jnp.result_type(a)), state.variables)
    pick = lambda c, a, b: jax.tree.map(lambda u, v: jnp.where(c, u, v), a, b)  # noqa: E731
    updated = lambda s: {k: getattr(s, k) for k in online.UPDATED_FIELDS}  # noqa: E731
    swap_in = lambda c, st, flight: st._replace(**pick(c, flight, updated(st)))  # noqa: E731

    def submit(st, flight):
        new, *_ = online.update_pending(st, params, config)
        return updated(new), st._replace(pending=jnp.zeros((), bool))

    def exchange(st, flight, busy, due, e):
        """The period exchange after datum e: swap a due update, submit a pending one."""
        swap = busy & (e >= due)
        st = swap_in(swap, st, flight)
        busy = busy & ~swap
        go = ~busy & st.pending
        flight, st = jax.lax.cond(go, submit, lambda s, f: (f, s), st, flight)  # one arm: trains only when due
        busy, due = busy | go, jnp.where(go, e + lag, due)
        now = go & (lag == 0)  # block=True, lag 0: waited for at once
        return swap_in(now, st, flight), flight, busy & ~now, due, swap | now

    def cond(c):
        return (c[1] < T) | (c[2] < n_snap)

    def body(c):
        st, t, i, stack, kept, swapped, n_it, flight, busy, due, stale, score_vars = c
        nxt = snap_at[i]
        at_snap = t == nxt
        stack = jax.tree.map(
            lambda s, a: jax.lax.dynamic_update_index_in_dim(s, a, jnp.where(at_snap, i, n_snap), 0),
            stack,
            st.variables,
        )
        # the datum right after a swap was scored before it; later ones by the new network
        end = jnp.minimum(jnp.minimum(t + W, nxt), T)
        end = jnp.where(busy, jnp.minimum(end, due + 1), end)
        end = jnp.where(stale, jnp.minimum(end, t + 1), end)
        xw = jax.lax.dynamic_slice_in_dim(xp, t, W)
        pw = jax.lax.dynamic_slice_in_dim(pp, t, W)
        sw = network.predict(pick(stale, score_vars, st.variables), xw, config)
        live = (t + jnp.arange(W)) < end
        k = jax.vmap(lambda a, b, s: online.should_keep(a, b, s, st, params))(xw, pw, sw) & live & ~at_snap
        hit = jnp.any(k)
        j = jnp.argmax(k)
        due_here = busy & (due < end) & ~at_snap
        e = jnp.where(hit, t + j, due)  # a kept datum comes no later than the swap (end <= due + 1)
        event = hit | due_here
        acc, _ = online.accumulate(xw[j], pw[j], st, params, sw[j])
        st1 = pick(hit, acc, st)
        st2, flight2, busy2, due2, did_swap = exchange(st1, flight, busy, due, e)
        st_n = pick(event, st2, st)
        flight, busy, due = pick(event, flight2, flight), jnp.where(event, busy2, busy), jnp.where(event, due2, due)
        score_vars = pick(event, st.variables, score_vars)
        stale = jnp.where(at_snap, stale, event & did_swap)
        kept = kept.at[jnp.where(hit, e, T)].set(True)
        swapped = swapped.at[jnp.where(event & did_swap, e, T)].set(True)
        t = jnp.where(at_snap, t, jnp.where(event, e + 1, end))
        return (
            st_n,
            t,
            i + at_snap.astype(jnp.int32),
            stack,
            kept,
            swapped,
            n_it + 1,
            flight,
            busy,
            due,
            stale,
            score_vars,
        )

    init = (
        state,
        jnp.zeros((), jnp.int32),
        jnp.zeros((), jnp.int32),
        stack,
        jnp.zeros((T + 1,), bool),
        jnp.zeros((T + 1,), bool),
        jnp.zeros((), jnp.int32),
        updated(state),
        jnp.zeros((), bool),
        jnp.zeros((), jnp.int32),
        jnp.zeros((), bool),
        state.variables,
    )
    st, _, _, stack, kept, swapped, n_it, flight, busy, *_ = jax.lax.while_loop(cond, body, init)
    st = swap_in(busy, st, flight)  # AsyncLearner.finish
    return AsyncReplayed(
        state=st,
        snapshots=jax.tree.map(lambda s: s[:n_snap], stack),
        kept=kept[:T],
        swapped=swapped[:T],
        iterations=n_it,
    )
