"""Initial training of DAN on the geometric model, no robot needed (paper Sec. III-C).

1. Sample joint angles uniformly over the geometric model's limits widened by
   ``widen`` (10 deg) on each side.
2. Label ``p = 1`` if any joint is outside its limits, else 0.
3. Map angles to target muscle lengths with the joint -> muscle mapping at target
   tension ``f_target`` (10 N).
4. Train with Adam: ``n_samples`` (12000), ``batch_size`` (100), ``epochs`` (100),
   Gaussian noise of std ``noise_std`` (3 mm) added to ``l_ref`` at every use.

Everything is one jittable function of ``(key, params)``; ``jax.vmap`` over keys
gives every arm its own initial network.

Beyond the paper [ours]: :func:`fit` trains a DAN on any labelled commands (the
offline ceiling of what a DAN can learn from a stream), and :func:`fleet_prior` trains
the initial DAN on the geometric model's samples *and* the labelled streams of other
arms, for a new arm to start its online learning from.

Example::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import pretrain, PretrainParams
    >>> from dan_jax.plant import GeometricModel
    >>> geo = GeometricModel(jnp.full(2, -1.0), jnp.full(2, 1.0),
    ...                      lambda th, f: 300.0 + 20.0 * jnp.concatenate([th, -th]), 4, 2)
    >>> v, info = pretrain.pretrain(jax.random.key(0), geo, PretrainParams(n_samples=1000, epochs=5))
    >>> info.loss.shape
    (5,)
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from dan_jax import network
from dan_jax.params import DANConfig, FitParams, PretrainParams
from dan_jax.plant import GeometricModel


class Dataset(NamedTuple):
    theta: jax.Array  # (N, n) [rad]
    l: jax.Array  # (N, m) [mm], noise-free
    p: jax.Array  # (N,) {0, 1}


class PretrainInfo(NamedTuple):
    loss: jax.Array  # (epochs,) mean training loss per epoch
    accuracy: jax.Array  # () accuracy of p > 0.5 on the noise-free training set


def make_dataset(key: jax.Array, geometric: GeometricModel, params: PretrainParams, n: int | None = None) -> Dataset:
    """Joint-limit-labelled samples mapped to muscle space."""
    n = params.n_samples if n is None else n
    lo = jnp.asarray(geometric.joint_lower, jnp.float32)
    hi = jnp.asarray(geometric.joint_upper, jnp.float32)
    u = jax.random.uniform(key, (n, geometric.n_joints))
    theta = (lo - params.widen) + u * (hi - lo + 2.0 * params.widen)
    p = jnp.any((theta < lo) | (theta > hi), axis=-1).astype(jnp.float32)
    f = jnp.full((geometric.n_muscles,), params.f_target, jnp.float32)
    l = jax.vmap(lambda th: geometric.muscle_length(th, f))(theta)
    return Dataset(theta=theta, l=l, p=p)


def pretrain(
    key: jax.Array,
    geometric: GeometricModel,
    params: PretrainParams = PretrainParams(),
    config: DANConfig = DANConfig(),
) -> tuple[network.Variables, PretrainInfo]:
    """Initial DAN variables trained on ``geometric``; pure and jittable."""
    k_data, k_init, k_train = jax.random.split(key, 3)
    data = make_dataset(k_data, geometric, params)
    variables = network.init(
        k_init, geometric.n_muscles, config, l_mean=jnp.mean(data.l, 0), l_scale=jnp.std(data.l, 0)
    )
    tx = optax.adam(params.learning_rate)
    opt_state = tx.init(variables["params"])
    n_batches = params.n_samples // params.batch_size

    def epoch(carry, k):
        variables, opt_state = carry
        k_perm, k_noise = jax.random.split(k)
        idx = jax.random.permutation(k_perm, params.n_samples)[: n_batches * params.batch_size]
        idx = idx.reshape(n_batches, params.batch_size)
        noise = params.noise_std * jax.random.normal(k_noise, (n_batches, params.batch_size, geometric.n_muscles))

        def batch(carry, xs):
            variables, opt_state = carry
            i, eps = xs
            variables, opt_state, loss = network.train_step(
                variables, opt_state, data.l[i] + eps, data.p[i], tx, config
            )
            return (variables, opt_state), loss

        (variables, opt_state), losses = jax.lax.scan(batch, (variables, opt_state), (idx, noise))
        return (variables, opt_state), jnp.mean(losses)

    (variables, _), losses = jax.lax.scan(epoch, (variables, opt_state), jax.random.split(k_train, params.epochs))
    acc = jnp.mean((network.predict(variables, data.l, config) > 0.5) == (data.p > 0.5))
    return variables, PretrainInfo(loss=losses, accuracy=acc)


def fit(
    key: jax.Array,
    variables: network.Variables,
    l: jax.Array,
    p: jax.Array,
    params: FitParams = FitParams(),
    config: DANConfig = DANConfig(),
    noise_std: jax.Array | float = 0.0,
) -> tuple[network.Variables, jax.Array]:
    """Train ``variables`` on rows ``(l, p)`` with Adam (cosine-decayed), pure and vmappable.

    Args:
      variables: the starting network (its ``"norm"`` collection is kept).
      l: (N, m) [mm] commands; p: (N,) labels in [0, 1] (finite: drop unlabelled rows first).
      noise_std: [mm] std of Gaussian noise added at every use, scalar or (N,) per row
        (the geometric samples' ``C_st``; recorded commands need none).

    Returns ``(variables, loss)`` with ``loss`` (epochs,) the mean training loss per epoch.
    """
    n, m = jnp.shape(l)
    bs = min(params.batch_size, n)
    n_batches = n // bs
    steps = n_batches * params.epochs
    tx = optax.adam(optax.cosine_decay_schedule(params.learning_rate, max(steps, 1)))
    opt_state = tx.init(variables["params"])
    sigma = jnp.broadcast_to(jnp.asarray(noise_std, jnp.float32), (n,))

    def epoch(carry, k):
        k_perm, k_noise = jax.random.split(k)
        idx = jax.random.permutation(k_perm, n)[: n_batches * bs].reshape(n_batches, bs)
        eps = jax.random.normal(k_noise, (n_batches, bs, m))

        def batch(carry, xs):
            variables, opt_state = carry
            i, e = xs
            variables, opt_state, loss = network.train_step(
                variables, opt_state, l[i] + sigma[i, None] * e, p[i], tx, config
            )
            return (variables, opt_state), loss

        carry, losses = jax.lax.scan(batch, carry, (idx, eps))
        return carry, jnp.mean(losses)

    (variables, _), losses = jax.lax.scan(epoch, (variables, opt_state), jax.random.split(key, params.epochs))
    return variables, losses


def fleet_prior(
    key: jax.Array,
    geometric: GeometricModel,
    l: jax.Array,
    p: jax.Array,
    params: PretrainParams = PretrainParams(),
    fit_params: FitParams = FitParams(),
    config: DANConfig = DANConfig(),
) -> tuple[network.Variables, jax.Array]:
    """Initial DAN from the geometric model plus other arms' labelled streams [ours].

    The paper's initial training set (joint-limit labels, ``C_st`` noise) is joined by
    ``(l, p)``: commands [mm] and danger labels recorded on *other* arms (never the arm
    that will start from this prior). Input normalisation comes from the geometric
    samples, as in :func:`pretrain`, so the prior is a drop-in initial DAN.

    Returns ``(variables, loss)`` (loss per epoch of :func:`fit`).
    """
    if jnp.ndim(l) != 2 or jnp.shape(l)[1] != geometric.n_muscles or jnp.shape(p) != (jnp.shape(l)[0],):
        raise ValueError(f"l must be (N, {geometric.n_muscles}) [mm] and p (N,), got {jnp.shape(l)}, {jnp.shape(p)}")
    if not isinstance(p, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(p))):
        raise ValueError("p must be finite: drop steps without a label (faults) before fleet_prior")
    l = jnp.asarray(l, jnp.float32)
    p = jnp.asarray(p, jnp.float32)
    k_data, k_init, k_fit = jax.random.split(key, 3)
    geo = make_dataset(k_data, geometric, params)
    variables = network.init(k_init, geometric.n_muscles, config, l_mean=jnp.mean(geo.l, 0), l_scale=jnp.std(geo.l, 0))
    rows_l = jnp.concatenate([geo.l, l])
    rows_p = jnp.concatenate([geo.p, p])
    noise = jnp.concatenate([jnp.full((geo.l.shape[0],), params.noise_std, jnp.float32), jnp.zeros((l.shape[0],))])
    return fit(k_fit, variables, rows_l, rows_p, fit_params, config, noise_std=noise)


def fleet_prior_tension(
    key: jax.Array,
    prior: network.Variables,
    l: jax.Array,
    f: jax.Array,
    p: jax.Array,
    fit_params: FitParams = FitParams(),
    config: DANConfig = DANConfig(),
    w: jax.Array | None = None,
    reach: float = network.WIRE_REACH,
) -> tuple[network.Variables, jax.Array]:
    """A fleet prior on ``x = [l, f]`` [ours]: the length prior widened, then fitted on the tensions.

    ``prior`` is a length DAN (:func:`fleet_prior`); :func:`dan_jax.network.with_tension`
    gives it ``m`` tension inputs with zero weights, and :func:`fit` trains all of it on the
    other arms' rows ``[l, f] -> p``: ``l`` (N, m) [mm] the commands, ``f`` (N, m) [N] the
    tension measured *before* each command (what ``LoopConfig(dan_input="length+tension")``
    feeds the DAN), ``p`` (N,) their labels. The result is an initial DAN for that loop.
    With ``w`` (N, m) [mm], the wire length measured before each command, the prior is a
    3m-input DAN on ``x = [l, f, wire_travel(l, w, reach)]`` (:func:`dan_jax.network.with_wire`,
    :func:`dan_jax.network.wire_travel`), for ``LoopConfig(dan_input="length+tension+wire",
    wire_reach=reach)``.
    On the 256 learnability arms (``benchmarks/learnability.py``), kept frozen, it scores
    a balanced accuracy of 0.919 on a held-out motion against 0.887 for a DAN trained
    offline on 1500 s of the arm's own motion.

    Returns ``(variables, loss)`` (loss per epoch of :func:`fit`).

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import network
    >>> v = network.init(jax.random.key(0), 3, l_mean=jnp.full(3, 300.0), l_scale=jnp.full(3, 20.0))
    >>> l, f = jnp.full((8, 3), 300.0), jnp.zeros((8, 3))
    >>> w, loss = fleet_prior_tension(jax.random.key(1), v, l, f, jnp.zeros(8), FitParams(epochs=2))
    >>> network.n_inputs(w), loss.shape
    (6, (2,))
    """
    n, m = jnp.shape(l)[0], network.n_inputs(prior)
    if (
        jnp.ndim(l) != 2
        or jnp.shape(l)[1] != m
        or jnp.shape(f) != jnp.shape(l)
        or jnp.shape(p) != (n,)
        or (w is not None and jnp.shape(w) != jnp.shape(l))
    ):
        raise ValueError(
            f"l, f (and w) must be (N, {m}) [mm] / [N] / [mm] and p (N,) for a prior on {m} lengths, got "
            f"{jnp.shape(l)}, {jnp.shape(f)}, {None if w is None else jnp.shape(w)}, {jnp.shape(p)}"
        )
    # checked where the values are known (under jit a traced argument is the caller's to clean)
    known = [a for a in (p, f, w) if a is not None and not isinstance(a, jax.core.Tracer)]
    if not all(np.all(np.isfinite(np.asarray(a))) for a in known):
        raise ValueError(
            "p, f and w must be finite: drop steps without a label or a reading before fleet_prior_tension"
        )
    l = jnp.asarray(l, jnp.float32)
    x = jnp.concatenate([l, jnp.asarray(f, jnp.float32)], -1)
    start = network.with_tension(prior)
    if w is not None:
        x = jnp.concatenate([x, network.wire_travel(l, jnp.asarray(w, jnp.float32), reach)], -1)
        start = network.with_wire(start)
    return fit(key, start, x, jnp.asarray(p, jnp.float32), fit_params, config)
