"""Online learning of DAN from the robot's own danger labels (paper Sec. III-D).

Each control step, with the command ``l`` currently sent (before the safety
mechanism's relaxation), ``p_pred = h(l)`` and the measured label ``p``:

* keep ``(l, p)`` if ``(p = 1 and p_pred < p_high)`` or ``(p = 0 and p_pred > p_low)``
  — a wrong or ambiguous prediction — and only if ``||l - l_prev_kept||_2 > c_diff``;
* the buffer holds at most ``n_max`` rows, oldest dropped first (a ring buffer
  with a count, so shapes are fixed); with ``OnlineParams(balance=1)`` [ours] the
  oldest row of the majority class is dropped instead;
* once it holds more than ``n_thre`` rows, every kept datum triggers an update on
  the whole buffer: ``epochs`` passes in shuffled mini-batches of ``batch_size``
  with momentum SGD (optax).

Fixed shapes and no Python branching: :func:`step` runs under ``jax.vmap`` over
arms (each arm its own state) and over stacked :class:`OnlineParams` (sweeps).
Every update is computed and masked in, so its cost is paid every step; the
closed loop can instead run :func:`update_pending` once every few steps
(``LoopConfig.update_every``), as an asynchronous learner on a real robot would.

Fail-safe: a non-finite command or label, or a length beyond ``l_max``, is never
buffered, and an update whose loss or weights come out non-finite is discarded (the
previous network is kept).

Example::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import network, online, OnlineParams
    >>> v = network.init(jax.random.key(0), 3)
    >>> s = online.init(jax.random.key(1), v, OnlineParams())
    >>> s, info = online.step(jnp.full(3, 100.0), 1.0, s, OnlineParams())
    >>> bool(info.added), int(s.count)
    (True, 1)
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from dan_jax import network
from dan_jax.params import DANConfig, OnlineParams


class OnlineState(NamedTuple):
    variables: Any  # DAN {"params", "batch_stats", "norm"}
    opt_state: Any  # momentum-SGD state
    buffer_l: jax.Array  # (n_max, m) [mm]
    buffer_p: jax.Array  # (n_max,)
    count: jax.Array  # () int32, valid rows (<= n_max)
    head: jax.Array  # () int32, next row to write
    last_l: jax.Array  # (m,) [mm] last kept command
    has_last: jax.Array  # () bool
    key: jax.Array  # PRNG key for shuffling and noise
    n_updates: jax.Array  # () int32
    pending: jax.Array  # () bool, a datum was kept past n_thre and no update has run since
    stamp: jax.Array  # (n_max,) int32, insertion order of each row (0 = never written)


#: the fields :func:`update_pending` produces (besides clearing ``pending``); the buffer fields
#: belong to :func:`accumulate`. An update run elsewhere (a worker thread, a replay) swaps in these.
UPDATED_FIELDS = ("variables", "opt_state", "key", "n_updates")


class OnlineInfo(NamedTuple):
    p_pred: jax.Array  # () prediction for the command, before this step's update
    added: jax.Array  # () bool
    updated: jax.Array  # () bool, an update was applied (and accepted)
    rejected: jax.Array  # () bool, an update ran but came out non-finite
    loss: jax.Array  # () mean training loss of the update (nan if none)


def optimizer(params: OnlineParams) -> optax.GradientTransformation:
    """Momentum SGD; built from (possibly traced) params inside the step."""
    return optax.sgd(params.learning_rate, momentum=params.momentum)


def init(key: jax.Array, variables, params: OnlineParams = OnlineParams()) -> OnlineState:
    """Empty buffer around the given (e.g. initially trained) DAN variables."""
    m = int(variables["norm"]["mean"].shape[-1])
    return OnlineState(
        variables=variables,
        opt_state=optimizer(params).init(variables["params"]),
        buffer_l=jnp.zeros((params.n_max, m), jnp.float32),
        buffer_p=jnp.zeros((params.n_max,), jnp.float32),
        count=jnp.zeros((), jnp.int32),
        head=jnp.zeros((), jnp.int32),
        last_l=jnp.zeros((m,), jnp.float32),
        has_last=jnp.zeros((), bool),
        key=key,
        n_updates=jnp.zeros((), jnp.int32),
        pending=jnp.zeros((), bool),
        stamp=jnp.zeros((params.n_max,), jnp.int32),
    )


def prefill(state: OnlineState, l, p) -> OnlineState:
    """The buffer filled with ``k`` given rows before any data of the arm's own [ours].

    Rehearsal for a prior: the paper's rule keeps only the rows the DAN got wrong, so
    its first updates fit a handful of the prior's mistakes and forget what the prior
    knew. Rows labelled on *other* arms (e.g. those a :func:`dan_jax.pretrain.fleet_prior`
    was trained on) keep that evidence in every update until the arm's own rows replace
    them (oldest first, or with ``balance`` the majority class's oldest).

    Args:
      state: a fresh learner (:func:`init`); its buffer is overwritten.
      l: (k, m) [mm] rows (or the DAN's inputs), ``1 <= k <= n_max``.
      p: (k,) their labels in [0, 1].

    The buffer then holds ``k`` rows, with no last kept command (``c_diff`` starts fresh)
    and no update pending; :func:`update_pending` will not run before the arm keeps a
    datum of its own.
    """
    n_max, m = state.buffer_l.shape
    l = jnp.asarray(l, jnp.float32)
    p = jnp.asarray(p, jnp.float32)
    if l.ndim != 2 or l.shape[1] != m or not 1 <= l.shape[0] <= n_max or p.shape != l.shape[:1]:
        raise ValueError(f"l must be (k, {m}) with 1 <= k <= n_max={n_max} and p (k,), got {l.shape}, {p.shape}")
    k = l.shape[0]
    return state._replace(
        buffer_l=state.buffer_l.at[:k].set(l),
        buffer_p=state.buffer_p.at[:k].set(p),
        stamp=state.stamp.at[:k].set(jnp.arange(1, k + 1, dtype=jnp.int32)),
        count=jnp.asarray(k, jnp.int32),
        head=jnp.asarray(k % n_max, jnp.int32),
        has_last=jnp.zeros((), bool),
        pending=jnp.zeros((), bool),
    )


def should_keep(l, p, p_pred, state: OnlineState, params: OnlineParams) -> jax.Array:
    """The paper's accumulation rule (both mismatch conditions and ``c_diff``)."""
    danger = p > 0.5
    mismatch = (danger & (p_pred < params.p_high)) | (~danger & (p_pred > params.p_low))
    moved = ~state.has_last | (jnp.linalg.norm(l - state.last_l) > params.c_diff)
    finite = jnp.all(jnp.isfinite(l)) & jnp.isfinite(p) & jnp.isfinite(p_pred)
    plausible = jnp.all(jnp.abs(l) <= params.l_max)
    return mismatch & moved & finite & plausible


def _slot(p, state: OnlineState, params: OnlineParams) -> jax.Array:
    """Row to write: the ring's head (FIFO), or once full with ``balance``, the oldest
    row of the class holding more rows (ties: the incoming row's class)."""
    danger = state.buffer_p > 0.5  # every row is valid once full
    n_d = jnp.sum(danger)
    n_s = state.count - n_d
    drop_danger = jnp.where(n_d == n_s, p > 0.5, n_d > n_s)
    oldest = jnp.argmin(jnp.where(danger == drop_danger, state.stamp, jnp.iinfo(jnp.int32).max))
    full = state.count >= params.n_max
    return jnp.where(full & (params.balance > 0.5), oldest, state.head)


def push(l, p, state: OnlineState, params: OnlineParams) -> OnlineState:
    """Append one row, dropping the oldest (or, with ``balance``, the majority class's
    oldest) when full."""
    i = _slot(p, state, params)
    return state._replace(
        buffer_l=state.buffer_l.at[i].set(l),
        buffer_p=state.buffer_p.at[i].set(p),
        stamp=state.stamp.at[i].set(jnp.max(state.stamp) + 1),
        head=(state.head + 1) % params.n_max,
        count=jnp.minimum(state.count + 1, params.n_max),
        last_l=l,
        has_last=jnp.ones((), bool),
    )


def epoch_batches(key, state: OnlineState, params: OnlineParams):
    """One epoch's shuffled mini-batches: lengths ``(n_batches, batch_size, m)`` [mm], noise
    added, and labels ``(n_batches, batch_size)``. Valid rows first, in random order; the
    last, partial batch wraps around them, so BatchNorm never sees an empty slot."""
    n_max, bs = params.n_max, params.batch_size
    n_slots = -(-n_max // bs)
    count = jnp.maximum(state.count, 1)
    valid = jnp.arange(n_max) < state.count
    k_perm, k_noise = jax.random.split(key)
    # float32 draws whatever the default dtype, so a float64 check replays the same batches
    order = jnp.argsort(jnp.where(valid, jax.random.uniform(k_perm, (n_max,), jnp.float32), 2.0))
    slots = order[jnp.arange(n_slots * bs) % count].reshape(n_slots, bs)
    noise = params.noise_std * jax.random.normal(k_noise, (n_slots, bs, state.buffer_l.shape[-1]), jnp.float32)
    return state.buffer_l[slots] + noise, state.buffer_p[slots]


def live_batches(state: OnlineState, params: OnlineParams) -> jax.Array:
    """How many of an epoch's ``ceil(n_max / batch_size)`` batches are trained on: ``ceil(count / batch_size)``."""
    bs = params.batch_size
    return (jnp.maximum(state.count, 1) + bs - 1) // bs


def trained_batches(state: OnlineState, params: OnlineParams) -> jax.Array:
    """``(ceil(n_max / batch_size),)`` bool: which of an epoch's batches are trained on (none
    on an empty buffer, which has no real row)."""
    n_batches = -(-params.n_max // params.batch_size)
    return (jnp.arange(n_batches) < live_batches(state, params)) & (state.count > 0)


def update(key, state: OnlineState, params: OnlineParams, config: DANConfig = DANConfig()):
    """``epochs`` shuffled passes of mini-batch momentum SGD over the valid rows.

    Shapes are fixed at ``ceil(n_max / batch_size)`` batches per epoch; only the
    first ``ceil(count / batch_size)`` are applied (:func:`epoch_batches`).
    :func:`dan_jax.fused.update` is the same for a batch of arms in one kernel each.

    Returns ``(variables, opt_state, mean_loss)``; on an empty buffer nothing is
    trained (the inputs come back unchanged, loss NaN).
    """
    n_live, trained = live_batches(state, params), trained_batches(state, params)
    tx = optimizer(params)

    def epoch(carry, k):
        ls, ps = epoch_batches(k, state, params)

        def batch(carry, xs):
            variables, opt_state, loss_sum = carry
            live, l, p = xs
            new_v, new_o, loss = network.train_step(variables, opt_state, l, p, tx, config)
            pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(live, x, y), a, b)  # noqa: E731
            return (pick(new_v, variables), pick(new_o, opt_state), loss_sum + jnp.where(live, loss, 0.0)), None

        carry, _ = jax.lax.scan(batch, carry, (trained, ls, ps))
        return carry, None

    init = (state.variables, state.opt_state, jnp.zeros((), state.buffer_l.dtype))
    (variables, opt_state, loss_sum), _ = jax.lax.scan(epoch, init, jax.random.split(key, params.epochs))
    return variables, opt_state, jnp.where(state.count > 0, loss_sum / (n_live * params.epochs), jnp.nan)


def _all_finite(tree) -> jax.Array:
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def accumulate(l, p, state: OnlineState, params: OnlineParams, p_pred) -> tuple[OnlineState, jax.Array]:
    """The cheap half of a step: buffer ``(l, p)`` if the rule says so.

    Marks the state ``pending`` when the kept datum should trigger an update
    (buffer above ``n_thre``); returns ``(state, added)``.
    """
    keep = should_keep(l, p, p_pred, state, params)
    pushed = push(l, p, state, params)
    state = jax.tree.map(lambda a, b: jnp.where(keep, a, b), pushed, state)
    return state._replace(pending=state.pending | (keep & (state.count > params.n_thre))), keep


def update_pending(state: OnlineState, params: OnlineParams, config: DANConfig = DANConfig()):
    """The expensive half: one update on the whole buffer if ``pending``.

    Returns ``(state, updated, rejected, loss)``; an update whose loss or weights
    are non-finite is rejected and the previous network kept.
    """
    key, k_upd = jax.random.split(state.key)
    wants = state.pending
    # cond skips the update on a single arm; under vmap it becomes a select (both run).
    variables, opt_state, loss = jax.lax.cond(
        wants,
        lambda: update(k_upd, state, params, config),
        lambda: (state.variables, state.opt_state, jnp.full((), jnp.nan, jnp.float32)),
    )
    ok = jnp.isfinite(loss) & _all_finite(variables)
    apply = wants & ok
    pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(apply, x, y), a, b)  # noqa: E731
    state = state._replace(
        variables=pick(variables, state.variables),
        opt_state=pick(opt_state, state.opt_state),
        key=key,
        n_updates=state.n_updates + apply.astype(jnp.int32),
        pending=jnp.zeros((), bool),
    )
    return state, apply, wants & ~ok, jnp.where(wants, loss, jnp.nan)


def update_some(
    states: OnlineState,
    params: OnlineParams,
    slots: int,
    config: DANConfig = DANConfig(),
    params_batched: bool = False,
    fused: bool = False,
    fused_precision: str = "highest",
    fused_warps: int = 4,
):
    """:func:`update_pending` for a batch of learners, computing at most ``slots`` updates [ours].

    Under ``vmap``, :func:`update_pending` trains *every* arm and discards the result
    where nothing is pending; since few arms have a pending datum on any one step, most
    of that work is wasted. This batch-level version gathers up to ``slots`` pending
    arms (lowest index first), updates only those, and scatters the results back;
    pending arms beyond ``slots`` stay pending and are served on a later call. With
    ``slots >=`` the number of pending arms the result equals ``vmap(update_pending)``.

    Args:
      states: learners with a leading arm axis ``N``.
      params: online params, shared or (``params_batched``) with a leading axis ``N``.
      slots: static number of updates computed per call (1 <= slots <= N).
      fused: compute the slots' updates with :func:`dan_jax.fused.update` (one kernel each;
        shared ``params`` only) [ours], with its ``precision`` and ``num_warps``.

    Returns ``(states, updated, rejected, loss)``, each of the last three of shape ``(N,)``.
    """
    n = states.pending.shape[0]
    if not 1 <= slots <= n:
        raise ValueError(f"slots must be in [1, {n}] (the number of arms), got {slots}")
    if fused and params_batched:
        raise ValueError("update_some(fused=True) needs params shared by the arms (params_batched=False)")
    keys = jax.vmap(jax.random.split)(states.key)  # every arm's key advances, as under vmap
    key, k_upd = keys[:, 0], keys[:, 1]
    wants = states.pending
    idx = jnp.argsort(~wants, stable=True)[:slots]  # pending arms first, in index order
    chosen = wants[idx]
    take = lambda tree: jax.tree.map(lambda x: x[idx], tree)  # noqa: E731
    sub_params = take(params) if params_batched else params
    p_axes = 0 if params_batched else None
    if fused:
        from dan_jax import fused as fused_lib  # imports online

        variables, opt_state, loss = fused_lib.update(
            k_upd[idx], take(states), params, config, precision=fused_precision, num_warps=fused_warps
        )
    else:
        variables, opt_state, loss = jax.vmap(lambda k, st, pr: update(k, st, pr, config), in_axes=(0, 0, p_axes))(
            k_upd[idx], take(states), sub_params
        )
    ok = jnp.isfinite(loss) & jax.vmap(_all_finite)(variables)
    apply = chosen & ok

    def put(new, old):
        def one(x, y):
            a = apply.reshape(apply.shape + (1,) * (x.ndim - 1))
            return y.at[idx].set(jnp.where(a, x, y[idx]))

        return jax.tree.map(one, new, old)

    served = jnp.zeros((n,), bool).at[idx].set(chosen)
    applied = jnp.zeros((n,), bool).at[idx].set(apply)
    losses = jnp.full((n,), jnp.nan, jnp.float32).at[idx].set(jnp.where(chosen, loss, jnp.nan))
    states = states._replace(
        variables=put(variables, states.variables),
        opt_state=put(opt_state, states.opt_state),
        key=key,
        n_updates=states.n_updates + applied.astype(jnp.int32),
        pending=wants & ~served,
    )
    return states, applied, served & ~applied, losses


def _check(l, p, state):
    l = jnp.asarray(l, jnp.float32)
    p = jnp.asarray(p, jnp.float32)
    if l.shape != state.last_l.shape:
        raise ValueError(f"l must have shape {state.last_l.shape}, got {l.shape}")
    if p.shape != ():
        raise ValueError(f"p must be a scalar label, got shape {p.shape}")
    return l, p


def step(
    l: jax.Array,
    p: jax.Array,
    state: OnlineState,
    params: OnlineParams = OnlineParams(),
    config: DANConfig = DANConfig(),
    p_pred: jax.Array | None = None,
) -> tuple[OnlineState, OnlineInfo]:
    """One online-learning step for one arm: :func:`accumulate` then :func:`update_pending`.

    Args:
      l: (m,) [mm] command currently sent (before safety relaxation).
      p: () measured danger label in [0, 1].
      state: learner state.
      params: thresholds and optimizer settings (traced, so vmappable).
      p_pred: the prediction for ``l`` if the caller already computed it with
        ``state.variables`` (saves a forward pass); computed here otherwise.
    """
    l, p = _check(l, p, state)
    if p_pred is None:
        p_pred = network.predict(state.variables, l, config)
    state, added = accumulate(l, p, state, params, p_pred)
    state, updated, rejected, loss = update_pending(state, params, config)
    return state, OnlineInfo(p_pred=p_pred, added=added, updated=updated, rejected=rejected, loss=loss)
