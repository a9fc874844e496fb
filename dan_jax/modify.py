"""Muscle-length modification: steer a command around predicted danger (paper Sec. III-E).

If ``h(l_ref) > p_threshold``, find ``l_safe`` minimising::

    L(l_safe) = h(l_safe) + C_loss * ||l_ref - l_safe||_2          (lengths in length_unit)

starting from the command currently sent, ``l_ref_current``. Each of ``n_iter``
iterations computes ``g = dL/dl_safe``, tries the ``n_batch`` steps
``l_safe - gamma_k g`` with ``gamma_k = gamma_max k / n_batch`` (each move clipped
to ``max_step`` mm [ours]) and keeps the candidate with the smallest ``L`` — or
stays put if none is lower [ours], so ``L`` never increases. Hence ``l_safe``
walks from ``l_ref_current`` toward ``l_ref`` while that is safe and stops where
the danger term would grow. Otherwise ``l_ref`` is returned unchanged.

Options [ours] (``ModifyParams``): ``method="approach"`` walks the segment toward
``l_ref`` and stops before predicted danger (the paper's prose), ``method="hold"``
resends the current command while ``l_ref`` is flagged, ``slew`` bounds how far the
command sent moves per step, and ``n_relax`` adds lengthened copies of a flagged current
command to the approach's candidates (the way out when no point toward ``l_ref`` is
safe). A CPU study (benchmarks/results/modification_study_cpu.md) found the default
gradient search never lowered danger on our arms, while ``approach`` or ``hold`` with
``slew = 2`` mm did; lengthened candidates lifted the look-ahead ceiling of ``approach``
on 256 arms from 1.13x to 1.85x (docs/experiments/modification.md).

NaN-safe: non-finite candidates are never chosen, a non-finite gradient means
"stay", and non-finite inputs return the last finite command available.

Example::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import modify, ModifyParams
    >>> h = lambda l: jax.nn.sigmoid((l[0] - 110.0) / 2.0)   # danger above 110 mm
    >>> l_safe, info = modify.modify(h, jnp.array([120.0]), jnp.array([80.0]), ModifyParams())
    >>> bool(80.0 < l_safe[0] < 110.0), bool(info.p_safe < 0.1)
    (True, True)
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax

from dan_jax.params import ModifyParams


class ModifyInfo(NamedTuple):
    p_ref: jax.Array  # () h(l_ref)
    p_safe: jax.Array  # () h(l_out)
    modified: jax.Array  # () bool, the line search ran (h(l_ref) > p_threshold)
    loss: jax.Array  # () L at the returned command
    finite: jax.Array  # () bool, False only if both inputs were non-finite (nothing safe to send)


def loss(h: Callable, l_safe, l_ref, params: ModifyParams) -> jax.Array:
    """``h(l_safe) + C_loss * ||l_ref - l_safe|| / length_unit``; smooth at l_safe = l_ref."""
    dist = optax.safe_norm((l_ref - l_safe) / params.length_unit, 1e-12)
    return jnp.abs(h(l_safe)) + params.c_loss * dist


def descend(
    objective: Callable,
    x_start,
    step_scale,
    max_step,
    params: ModifyParams,
    active=True,
    project: Callable = lambda x: x,
    normalized=False,
) -> jax.Array:
    """Up to ``n_iter`` best-of-``n_batch`` gradient steps on ``objective`` from ``x_start``.

    The search behind :func:`line_search` and :func:`modify_joint`, public so that studies
    of its variants run this code rather than a copy. Candidates are
    ``project(x - gamma_k * step_scale * g)``, ``gamma_k = gamma_max k / n_batch``, each
    move clipped to norm ``max_step``; ``normalized`` (may be traced) makes candidate ``k``
    move ``k / n_batch * max_step`` along ``-g / |g|`` instead, so the ``n_batch`` moves
    span the trust region even where every ``gamma_k`` move would be clipped to it. Stops
    once an iteration finds no lower objective: the next one would compute the same
    gradient and the same candidates from the same point, so stopping returns exactly
    what the remaining iterations would [ours, a latency lever]. ``active=False`` runs no
    iteration. Under ``vmap`` the ``while_loop`` runs while *any* arm is still improving,
    so a batch with no flagged arm skips the search. ``params`` needs ``gamma_max``,
    ``n_batch`` (static) and ``n_iter`` (may be traced).
    """
    gammas = params.gamma_max * jnp.arange(1, params.n_batch + 1) / params.n_batch
    value_and_grad = jax.value_and_grad(objective)

    def body(carry):
        i, x, _ = carry
        L0, g = value_and_grad(x)
        g = jnp.where(jnp.all(jnp.isfinite(g)), g, 0.0)
        moves = -gammas[:, None] * g[None, :] * step_scale
        norms = jnp.linalg.norm(moves, axis=-1, keepdims=True)
        moves = moves * jnp.minimum(1.0, max_step / jnp.maximum(norms, 1e-12))
        if normalized is not False:  # the library's own searches never trace this branch
            frac = jnp.arange(1, params.n_batch + 1)[:, None] / params.n_batch
            unit = -g[None, :] / jnp.maximum(jnp.linalg.norm(g), 1e-12)
            moves = jnp.where(normalized, frac * max_step * unit, moves)
        cands = jax.vmap(project)(x[None, :] + moves)
        Ls = jax.vmap(objective)(cands)
        Ls = jnp.where(jnp.isfinite(Ls), Ls, jnp.inf)
        best = jnp.argmin(Ls)
        better = Ls[best] < jnp.where(jnp.isfinite(L0), L0, jnp.inf)
        return i + 1, jnp.where(better, cands[best], x), better

    def cond(carry):
        i, _, improving = carry
        return (i < params.n_iter) & improving

    init = (jnp.zeros((), jnp.int32), jnp.asarray(x_start), jnp.asarray(active, bool))
    _, x, _ = jax.lax.while_loop(cond, body, init)
    return x


def line_search(h: Callable, l_ref, l_start, params: ModifyParams, active=True) -> jax.Array:
    """The paper's search in muscle-length space from ``l_start`` (see :func:`descend`).

    The gradient is per ``length_unit``; a step of gamma in those units is
    ``gamma * length_unit`` mm, hence the ``length_unit**2`` scale.
    """
    return descend(lambda x: loss(h, x, l_ref, params), l_start, params.length_unit**2, params.max_step, params, active)


def approach_points(l_ref, l_start, params: ModifyParams) -> jax.Array:
    """(n_iter + 1 + n_relax, m) [mm]: the segment ``l_start -> l_ref`` in ``n_iter`` equal
    steps, then ``l_start`` with every muscle lengthened by ``relax * k / n_relax``,
    ``k = 1..n_relax`` (none when ``n_relax = 0``)."""
    s = jnp.arange(params.n_iter + 1) / max(params.n_iter, 1)
    walk = l_start[None, :] + s[:, None] * (l_ref - l_start)[None, :]
    if not params.n_relax:
        return walk
    k = jnp.arange(1, params.n_relax + 1) / params.n_relax
    return jnp.concatenate([walk, l_start[None, :] + (params.relax * k)[:, None]])


def approach(h: Callable, l_ref, l_start, params: ModifyParams, hs=None) -> jax.Array:
    """The paper's prose [ours as an option]: ``l_safe`` approaches ``l_ref`` from ``l_start``
    and stops when ``p_pred`` would pass ``p_threshold``.

    Walks the segment ``l_start -> l_ref`` in ``n_iter`` equal steps and returns the last
    point of the safe prefix. If ``l_start`` itself is flagged: the least-lengthened
    relaxed candidate judged safe (``n_relax > 0`` [ours]), else the candidate with the
    smallest predicted danger. ``hs``: ``h`` of :func:`approach_points`, if already
    evaluated.
    """
    pts = approach_points(l_ref, l_start, params)
    hs = jax.vmap(h)(pts) if hs is None else hs
    hs = jnp.where(jnp.isfinite(hs), hs, jnp.inf)
    n_walk = params.n_iter + 1
    safe_prefix = jnp.cumprod(hs[:n_walk] <= params.p_threshold)
    k_last = jnp.maximum(jnp.sum(safe_prefix) - 1, 0)
    flagged_start = jnp.argmin(hs)  # the least predicted danger among all candidates
    if params.n_relax:
        relaxed_safe = hs[n_walk:] <= params.p_threshold
        flagged_start = jnp.where(jnp.any(relaxed_safe), n_walk + jnp.argmax(relaxed_safe), flagged_start)
    return pts[jnp.where(safe_prefix[0] > 0, k_last, flagged_start)]


def _within(x, center, radius):
    """``x`` moved onto the ball of ``radius`` (norm) around ``center`` if outside it; applied
    only where it binds, so an infinite radius is exact."""
    d = x - center
    n = jnp.linalg.norm(d)
    return jnp.where(n > radius, center + d * (radius / jnp.maximum(n, 1e-12)), x)


def modify(h: Callable, l_ref, l_current, params: ModifyParams = ModifyParams(), fused: bool = False):
    """The command to send instead of ``l_ref`` [mm], and a :class:`ModifyInfo`.

    Args:
      h: ``l[m] -> p`` danger probability (e.g. a closure over DAN variables).
      l_ref: (m,) [mm] desired command.
      l_current: (m,) [mm] command currently sent (start of the search).
      params: modification parameters.
      fused: with ``method="approach"``, evaluate ``h`` on ``l_ref`` and on the whole walk
        in one ``vmap``-ed call, and always (static) [ours]. The same result (to float
        rounding); for a judge whose cost is its latency (:func:`dan_jax.judge.lookahead`
        steps the plant), one call instead of two in sequence. Without it a single arm
        skips the walk when ``l_ref`` is not flagged.
    """
    l_ref = jnp.asarray(l_ref, jnp.float32)
    l_current = jnp.asarray(l_current, jnp.float32)
    if l_ref.ndim != 1 or l_ref.shape != l_current.shape:
        raise ValueError(f"l_ref and l_current must be equal (m,) vectors, got {l_ref.shape}, {l_current.shape}")
    ref_ok = jnp.all(jnp.isfinite(l_ref))
    cur_ok = jnp.all(jnp.isfinite(l_current))
    # Search from the current command; fall back to the other if one is poisoned.
    start = jnp.where(cur_ok, l_current, l_ref)
    target = jnp.where(ref_ok, l_ref, start)
    if fused and params.method == "approach":
        hs = jax.vmap(h)(jnp.concatenate([target[None], approach_points(target, start, params)]))
        p_ref, hs = hs[0], hs[1:]
    else:
        p_ref, hs = h(target), None
    run = (~(p_ref <= params.p_threshold)) & (ref_ok | cur_ok)
    if hs is not None:
        searched = approach(h, target, start, params, hs=hs)
    elif params.method == "approach":
        # cond skips the walk on a single arm; under vmap it becomes a select.
        searched = jax.lax.cond(run, lambda: approach(h, target, start, params), lambda: target)
    elif params.method == "hold":
        searched = start
    else:  # The while_loop runs no iteration when not flagged, on one arm and under vmap alike.
        searched = line_search(h, target, start, params, active=run)
    out = jnp.where(run, searched, target)
    out = jnp.where(jnp.all(jnp.isfinite(out)), out, start)
    # Leash [ours]: at most params.leash from l_ref.
    out = _within(out, target, params.leash)
    # Slew limit [ours]: on every step, flagged or not, so the return to l_ref after a
    # flag clears cannot jump either.
    out = _within(out, start, params.slew)
    p_safe = h(out)
    dist = optax.safe_norm((target - out) / params.length_unit, 1e-12)
    info = ModifyInfo(
        p_ref=p_ref,
        p_safe=p_safe,
        modified=run,
        loss=jnp.abs(p_safe) + params.c_loss * dist,
        finite=jnp.all(jnp.isfinite(out)),
    )
    return out, info


def modify_joint(
    h: Callable,
    muscle_length: Callable,
    l_ref,
    theta_ref,
    f_target,
    lower,
    upper,
    params: ModifyParams = ModifyParams(),
):
    """Modification on the geometric model's manifold [ours]: search joint angles, not lengths.

    The paper searches ``l_safe`` freely in muscle-length space. A free search can leave
    the set of lengths ``g(theta, f)`` that any posture gives, where the DAN has never
    seen data (it extrapolates, often to low danger) and where the arm's antagonists
    fight each other. Here the same loss and line search run over ``theta``::

        L(theta) = h(g(theta, f)) + C_loss * ||l_ref - g(theta, f)||_2 / length_unit

    from ``theta_ref`` (the posture behind ``l_ref``), with ``f`` the step's target
    tension held, candidates clipped to the joint limits and each move to
    ``max_step_joint`` rad. The command sent is ``g(theta_safe, f)``.

    Args:
      h: ``l[mm] -> p`` danger probability.
      muscle_length: the geometric model's ``(theta [rad], f [N]) -> l [mm]``.
      l_ref: (m,) [mm] desired command (``g(theta_ref, f_target)`` for the built-in generator).
      theta_ref: (n,) [rad] the posture behind ``l_ref``.
      f_target: (m,) [N] target tension behind ``l_ref``.
      lower, upper: (n,) [rad] joint limits of the geometric model.
      params: modification parameters (``max_step_joint`` bounds one move).
    Returns:
      ``(l_out, info)`` as :func:`modify`.
    """
    l_ref = jnp.asarray(l_ref, jnp.float32)
    theta_ref = jnp.asarray(theta_ref, jnp.float32)
    if l_ref.ndim != 1 or theta_ref.ndim != 1:
        raise ValueError(f"l_ref and theta_ref must be vectors, got {l_ref.shape}, {theta_ref.shape}")
    lower = jnp.asarray(lower, jnp.float32)
    upper = jnp.asarray(upper, jnp.float32)
    ok = jnp.all(jnp.isfinite(l_ref)) & jnp.all(jnp.isfinite(theta_ref)) & jnp.all(jnp.isfinite(f_target))
    p_ref = h(l_ref)
    run = (~(p_ref <= params.p_threshold)) & ok
    length = lambda th: muscle_length(th, f_target)  # noqa: E731
    objective = lambda th: loss(h, length(th), l_ref, params)  # noqa: E731
    theta0 = jnp.where(ok, theta_ref, jnp.clip(jnp.zeros_like(theta_ref), lower, upper))
    theta = descend(
        objective, theta0, 1.0, params.max_step_joint, params, active=run, project=lambda th: jnp.clip(th, lower, upper)
    )
    l_new = length(theta)
    out = jnp.where(run & jnp.all(jnp.isfinite(l_new)), l_new, l_ref)
    p_safe = h(out)
    dist = optax.safe_norm((l_ref - out) / params.length_unit, 1e-12)
    info = ModifyInfo(
        p_ref=p_ref,
        p_safe=p_safe,
        modified=run,
        loss=jnp.abs(p_safe) + params.c_loss * dist,
        finite=jnp.all(jnp.isfinite(out)),
    )
    return out, info
