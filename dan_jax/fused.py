"""The online learner's update as one fused kernel per arm [ours].

:func:`dan_jax.online.update` is the paper's 3 epochs x 10 mini-batches of momentum SGD
on the DAN: 30 steps in sequence, each a forward pass, a backward pass through BatchNorm
and a masked parameter update. XLA runs every step as about 22 small kernels, so one
update is a chain of some 660 launches, about 1 ms per control step on an H200 whatever
the number of arms updated (``benchmarks/tools/profile_loop.py``). :func:`update` runs the
same arithmetic with the whole chain inside one Pallas kernel per arm: the weights, the
momentum and the BatchNorm statistics stay on chip for the 30 steps, and the backward
pass is written out by hand (it is the gradient :func:`jax.grad` takes of
:func:`dan_jax.network.loss_fn`, up to float rounding).

What stays in XLA, batched over arms and identical to :func:`online.update`: the shuffled
mini-batches and their noise (same keys), the input normalisation, and the final
``loss``. Shapes are padded to powers of two (at least 16, as GPU kernels tile them);
padded rows and units are masked out and stay zero.

Scope: the paper's DAN shape, two hidden layers (``DANConfig.hidden`` of length 2), with
:class:`~dan_jax.params.OnlineParams` shared by the arms. On a GPU the kernel is compiled
through Triton; elsewhere it runs in Pallas' interpreter (correct, slow: for tests).

Example::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import OnlineParams, fused, network, online
    >>> p = OnlineParams(n_max=8, batch_size=2, epochs=1)
    >>> s = online.init(jax.random.key(1), network.init(jax.random.key(0), 3), p)
    >>> for i in range(4):
    ...     s = online.push(jnp.full(3, 100.0 + 10 * i), jnp.float32(i % 2), s, p)
    >>> batch = jax.tree.map(lambda x: x[None], s)  # a batch of one arm
    >>> v, o, loss = fused.update(jax.random.key(2)[None], batch, p)
    >>> loss.shape
    (1,)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pl_triton

from dan_jax import network, online
from dan_jax.params import DANConfig, OnlineParams

#: the variables' leaves the kernel trains, in its argument order
_PARAMS = (
    ("Dense_0", "kernel"),
    ("Dense_0", "bias"),
    ("BatchNorm_0", "scale"),
    ("BatchNorm_0", "bias"),
    ("Dense_1", "kernel"),
    ("Dense_1", "bias"),
    ("BatchNorm_1", "scale"),
    ("BatchNorm_1", "bias"),
    ("Dense_2", "kernel"),
    ("Dense_2", "bias"),
)
_STATS = (("BatchNorm_0", "mean"), ("BatchNorm_0", "var"), ("BatchNorm_1", "mean"), ("BatchNorm_1", "var"))


def _pow2(n: int) -> int:
    return max(16, 1 << (int(n) - 1).bit_length())


def interpreted() -> bool:
    """Whether :func:`update` runs in Pallas' interpreter by default: unless JAX's default
    backend is a GPU (correct there, far slower than XLA's update)."""
    return jax.default_backend() != "gpu"


def check_config(config: DANConfig, precision: str = "highest", num_warps: int = 4) -> None:
    """Raise unless ``config`` is a DAN shape the kernel implements (two hidden layers) and
    ``precision`` and ``num_warps`` are choices :func:`update` takes."""
    if len(config.hidden) != 2:
        raise ValueError(f"fused.update implements DANConfig.hidden of length 2, got {config.hidden!r}")
    if precision not in ("highest", "default"):
        raise ValueError(f"fused precision must be 'highest' or 'default', got {precision!r}")
    if isinstance(num_warps, bool) or num_warps not in (1, 2, 4, 8, 16, 32):
        raise ValueError(f"fused num_warps must be a power of two from 1 to 32, got {num_warps!r}")


def _kernel(n_steps: int, bs: int, bn_momentum: float, eps: float, precision: str):
    """The per-arm kernel: ``n_steps`` masked momentum-SGD steps on batches ``x`` (T, B, M),
    ``T >= n_steps`` (the rows past ``n_steps`` pad the block to a power of two)."""
    inv_b = 1.0 / bs
    hi = jax.lax.Precision.HIGHEST if precision == "highest" else jax.lax.Precision.DEFAULT

    def bn(z, g, be, r):
        # Flax BatchNorm in train mode: biased batch variance as E[z^2] - E[z]^2
        mu = jnp.sum(z * r, axis=0) * inv_b
        mu2 = jnp.sum(z * z * r, axis=0) * inv_b
        var = jnp.maximum(mu2 - mu * mu, 0.0)
        rstd = jax.lax.rsqrt(var + eps)
        zhat = (z - mu[None, :]) * rstd[None, :]
        y = (z - mu[None, :]) * (rstd * g)[None, :] + be[None, :]
        return y, zhat, rstd, mu, var

    def bn_back(dy, zhat, rstd, g, r):
        dxhat = dy * g[None, :]
        m1 = jnp.sum(dxhat * r, axis=0) * inv_b
        m2 = jnp.sum(dxhat * zhat * r, axis=0) * inv_b
        dz = rstd[None, :] * (dxhat - m1[None, :] - zhat * m2[None, :]) * r
        return dz, jnp.sum(dy * zhat * r, axis=0), jnp.sum(dy * r, axis=0)

    def kernel(x_ref, y_ref, live_ref, hyper_ref, *refs):
        n = len(_PARAMS)
        p_in, t_in, s_in = refs[:n], refs[n : 2 * n], refs[2 * n : 2 * n + 4]
        p_out, t_out, s_out = refs[2 * n + 4 : 3 * n + 4], refs[3 * n + 4 : 4 * n + 4], refs[4 * n + 4 : 4 * n + 8]
        loss_ref = refs[4 * n + 8]
        lr, mom = hyper_ref[0], hyper_ref[1]
        n_rows = x_ref.shape[1]
        # real rows, as a column and as a vector (no value slicing: GPU kernels tile whole blocks)
        r = (jax.lax.broadcasted_iota(jnp.int32, (n_rows, 1), 0) < bs).astype(jnp.float32)
        r1 = (jax.lax.broadcasted_iota(jnp.int32, (n_rows,), 0) < bs).astype(jnp.float32)

        def step(t, carry):
            p, tr, st, loss_sum = carry
            w0, b0, g0, be0, w1, b1, g1, be1, w2, b2 = p
            x, y, live = x_ref[t], y_ref[t], live_ref[t] > 0.5
            # forward (Flax DAN, train mode)
            y0, zh0, rs0, mu0, var0 = bn(jnp.dot(x, w0, precision=hi) + b0[None, :], g0, be0, r)
            h0 = jnp.maximum(y0, 0.0)
            y1, zh1, rs1, mu1, var1 = bn(jnp.dot(h0, w1, precision=hi) + b1[None, :], g1, be1, r)
            h1 = jnp.maximum(y1, 0.0)
            logit = jnp.sum(h1 * w2[None, :], axis=1) + jnp.sum(b2)
            # mean binary cross-entropy over the real rows, and its gradient
            bce = jnp.maximum(logit, 0.0) - logit * y + jnp.log(1.0 + jnp.exp(-jnp.abs(logit)))
            loss = jnp.sum(bce * r1) * inv_b
            dlogit = (1.0 / (1.0 + jnp.exp(-logit)) - y) * r1 * inv_b
            dw2 = jnp.sum(h1 * dlogit[:, None], axis=0)
            db2 = jnp.sum(dlogit[:, None], axis=0)
            dz1, dg1, dbe1 = bn_back(dlogit[:, None] * w2[None, :] * (y1 > 0.0), zh1, rs1, g1, r)
            dw1 = jnp.dot(h0.T, dz1, precision=hi)
            dh0 = jnp.dot(dz1, w1.T, precision=hi)
            dz0, dg0, dbe0 = bn_back(dh0 * (y0 > 0.0), zh0, rs0, g0, r)
            dw0 = jnp.dot(x.T, dz0, precision=hi)
            grads = (dw0, jnp.sum(dz0, axis=0), dg0, dbe0, dw1, jnp.sum(dz1, axis=0), dg1, dbe1, dw2, db2)
            # optax.sgd(lr, momentum): trace <- g + momentum * trace; params <- params - lr * trace
            new_tr = tuple(g + mom * a for g, a in zip(grads, tr))
            new_p = tuple(a - lr * b for a, b in zip(p, new_tr))
            m0, v0, m1, v1 = st
            new_st = (
                bn_momentum * m0 + (1.0 - bn_momentum) * mu0,
                bn_momentum * v0 + (1.0 - bn_momentum) * var0,
                bn_momentum * m1 + (1.0 - bn_momentum) * mu1,
                bn_momentum * v1 + (1.0 - bn_momentum) * var1,
            )
            pick = lambda new, old: tuple(jnp.where(live, a, b) for a, b in zip(new, old))  # noqa: E731
            return pick(new_p, p), pick(new_tr, tr), pick(new_st, st), loss_sum + jnp.where(live, loss, 0.0)

        init = (
            tuple(ref[...] for ref in p_in),
            tuple(ref[...] for ref in t_in),
            tuple(ref[...] for ref in s_in),
            jnp.zeros((), jnp.float32),
        )
        p, tr, st, loss_sum = jax.lax.fori_loop(0, n_steps, step, init)
        for ref, v in zip(p_out + t_out + s_out, p + tr + st):
            ref[...] = v
        loss_ref[...] = jnp.full(loss_ref.shape, loss_sum, jnp.float32)

    return kernel


def _batches(key, state, params: OnlineParams):
    """One arm's mini-batches as :func:`dan_jax.online.update` draws them: lengths
    ``(epochs, n_batches, batch_size, m)`` [mm] (noise added), labels, and which batches run."""
    keys = jax.random.split(key, params.epochs)
    l, p = jax.vmap(lambda k: online.epoch_batches(k, state, params))(keys)
    return l, p, jnp.broadcast_to(online.trained_batches(state, params), l.shape[:2])


def update(
    keys,
    states,
    params: OnlineParams,
    config: DANConfig = DANConfig(),
    interpret: bool | None = None,
    num_warps: int = 4,
    precision: str = "highest",
):
    """``jax.vmap(online.update)(keys, states, params, config)``, one fused kernel per arm.

    Args:
      keys: (S,) the arms' update keys.
      states: :class:`~dan_jax.online.OnlineState` with a leading arm axis ``S``.
      params: online params shared by the arms.
      interpret: run Pallas' interpreter; default: unless JAX's default backend is a GPU.
      num_warps: GPU warps per arm's kernel (static). On an H200, 4 are the fastest at
        full float32 and 8 with TF32 (``benchmarks/tools/fused_update.py --num-warps``).
      precision: the kernel's float32 matmuls (static): ``"highest"`` (full float32:
        on an H200 its error against a float64 update is 1.9e-6, XLA's own at
        ``highest``) or ``"default"`` (TF32 inputs on NVIDIA GPUs, as XLA takes for
        :func:`online.update` at JAX's default precision: error 5.5e-2; faster).

    Returns ``(variables, opt_state, loss)`` with a leading axis ``S``, as the vmapped
    :func:`online.update` does (equal up to float32 rounding to the exact update; see
    ``precision``).
    """
    check_config(config, precision, num_warps)
    if interpret is None:
        interpret = interpreted()
    variables, opt_state = states.variables, states.opt_state
    trace_state = opt_state[0]
    if not hasattr(trace_state, "trace"):
        raise ValueError("fused.update needs the optax.sgd(momentum) state of online.optimizer")
    S = keys.shape[0]
    l, y, live = jax.vmap(lambda k, s: _batches(k, s, params))(keys, states)
    E, NB, bs, m = l.shape[1:]
    norm = variables["norm"]
    x = jnp.clip(
        (l - norm["mean"][:, None, None, None, :]) / norm["scale"][:, None, None, None, :],
        -network.X_CLIP,
        network.X_CLIP,
    )
    T, Tp, Bp, Mp = E * NB, _pow2(E * NB), _pow2(bs), _pow2(m)
    H0, H1 = config.hidden
    H0p, H1p = _pow2(H0), _pow2(H1)
    x = jnp.pad(x.reshape(S, T, bs, m), ((0, 0), (0, Tp - T), (0, Bp - bs), (0, Mp - m)))
    y = jnp.pad(y.reshape(S, T, bs).astype(jnp.float32), ((0, 0), (0, Tp - T), (0, Bp - bs)))
    live = jnp.pad(live.reshape(S, T).astype(jnp.float32), ((0, 0), (0, Tp - T)))
    hyper = jnp.stack([jnp.asarray(params.learning_rate, jnp.float32), jnp.asarray(params.momentum, jnp.float32)])

    widths = {"Dense_0": H0p, "BatchNorm_0": H0p, "Dense_1": H1p, "BatchNorm_1": H1p, "Dense_2": 1}
    shapes = {("Dense_0", "kernel"): (Mp, H0p), ("Dense_1", "kernel"): (H0p, H1p), ("Dense_2", "kernel"): (H1p,)}

    def padded(tree, names):
        """``[(array, shape)]``: each leaf zero-padded to its kernel shape (Dense_2's kernel as a vector)."""
        out = []
        for a, b in names:
            leaf = tree[a][b][..., 0] if (a, b) == ("Dense_2", "kernel") else tree[a][b]
            shape = shapes.get((a, b), (widths[a],))
            out.append((jnp.pad(leaf, [(0, 0)] + [(0, t - s) for s, t in zip(leaf.shape[1:], shape)]), shape))
        return out

    p_in = padded(variables["params"], _PARAMS)
    t_in = padded(trace_state.trace, _PARAMS)
    s_in = padded(variables["batch_stats"], _STATS)

    def spec(shape):
        return pl.BlockSpec((None, *shape), lambda i, n=len(shape): (i,) + (0,) * n)

    ins = [x, y, live, hyper] + [a for a, _ in p_in + t_in + s_in]
    in_specs = [spec((Tp, Bp, Mp)), spec((Tp, Bp)), spec((Tp,)), pl.BlockSpec((2,), lambda i: (0,))]
    in_specs += [spec(s) for _, s in p_in + t_in + s_in]
    outs = [jax.ShapeDtypeStruct((S, *s), jnp.float32) for _, s in p_in + t_in + s_in]
    outs.append(jax.ShapeDtypeStruct((S, 1), jnp.float32))
    out_specs = [spec(s) for _, s in p_in + t_in + s_in] + [spec((1,))]
    res = pl.pallas_call(
        _kernel(T, bs, config.bn_momentum, config.bn_epsilon, precision),
        grid=(S,),
        in_specs=in_specs,
        out_specs=out_specs,
        out_shape=outs,
        interpret=interpret,
        compiler_params=pl_triton.CompilerParams(num_warps=num_warps, num_stages=1),  # Triton, not Mosaic GPU
    )(*ins)
    n = len(_PARAMS)
    p_new, t_new, s_new, loss_sum = res[:n], res[n : 2 * n], res[2 * n : 2 * n + 4], res[-1][:, 0]

    def unpad(tree, names, arrays):
        out = dict(tree)
        for (a, b), new in zip(names, arrays):
            old = tree[a][b]
            if (a, b) == ("Dense_2", "kernel"):
                new = new[:, : old.shape[1], None]
            else:
                new = new[(slice(None),) + tuple(slice(0, s) for s in old.shape[1:])]
            out[a] = {**out[a], b: new.astype(old.dtype)}
        return out

    new_vars = {
        **variables,
        "params": unpad(variables["params"], _PARAMS, p_new),
        "batch_stats": unpad(variables["batch_stats"], _STATS, s_new),
    }
    new_opt = (trace_state._replace(trace=unpad(trace_state.trace, _PARAMS, t_new)),) + tuple(opt_state[1:])
    n_live = jax.vmap(lambda s: online.live_batches(s, params))(states)
    loss = jnp.where(states.count > 0, loss_sum / (n_live * params.epochs), jnp.nan)
    return new_vars, new_opt, loss
