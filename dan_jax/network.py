"""Danger Avoidance Network ``p = h(l_ref)`` (paper Sec. III-A).

Fully connected ``m -> 64 -> 64 -> 1``; BatchNorm after every layer but the last,
ReLU in the middle, Sigmoid out. Inputs are target muscle lengths [mm], first
shifted and scaled by fixed constants (collection ``"norm"``, set from the
geometric model's range) so the same learning rates work for any robot [ours].

Variables are a plain dict ``{"params", "batch_stats", "norm"}``:

* :func:`predict` runs in eval mode (BatchNorm running statistics);
* :func:`loss_fn` / :func:`train_step` run in train mode (batch statistics, and the
  running averages are updated).

Beyond the paper [ours]: :func:`with_tension` widens a length DAN to
``h(l, f)`` on the commanded lengths *and* the tension measured before the command
(``LoopConfig(dan_input="length+tension")``), starting from exactly the length DAN's
predictions.

Example::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import network
    >>> v = network.init(jax.random.key(0), n_muscles=10)
    >>> p = network.predict(v, jnp.zeros((4, 10)))
    >>> p.shape
    (4,)
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from dan_jax.params import DANConfig

Variables = dict[str, Any]

#: Normalised inputs are clipped to +-X_CLIP (a million normalisation scales: far past
#: where the piecewise-linear network's prediction has saturated).
X_CLIP = 1e6


class DAN(nn.Module):
    """The network; returns the danger *logit* (``sigmoid`` of it is ``p``)."""

    n_muscles: int
    config: DANConfig = DANConfig()

    @nn.compact
    def __call__(self, l: jax.Array, train: bool = False) -> jax.Array:
        mean = self.variable("norm", "mean", jnp.zeros, (self.n_muscles,))
        scale = self.variable("norm", "scale", jnp.ones, (self.n_muscles,))
        # Clip absurd inputs (far beyond anything the body produces) so a finite
        # input can never overflow to inf - inf = NaN inside the layers [ours].
        x = jnp.clip((l - mean.value) / scale.value, -X_CLIP, X_CLIP)
        for width in self.config.hidden:
            x = nn.Dense(width)(x)
            x = nn.BatchNorm(
                use_running_average=not train,
                momentum=self.config.bn_momentum,
                epsilon=self.config.bn_epsilon,
            )(x)
            x = nn.relu(x)
        return nn.Dense(1)(x)[..., 0]


def init(
    key: jax.Array,
    n_muscles: int,
    config: DANConfig = DANConfig(),
    l_mean: jax.Array | None = None,
    l_scale: jax.Array | None = None,
) -> Variables:
    """Fresh DAN variables; ``l_mean``/``l_scale`` [mm] normalise the input."""
    if not isinstance(n_muscles, int) or n_muscles < 1:
        raise ValueError(f"n_muscles must be a positive int, got {n_muscles!r}")
    variables = dict(DAN(n_muscles, config).init(key, jnp.zeros((1, n_muscles)), train=False))
    norm = dict(variables["norm"])
    if l_mean is not None:
        norm["mean"] = _vector(l_mean, n_muscles, "l_mean")
    if l_scale is not None:
        s = _vector(l_scale, n_muscles, "l_scale")
        norm["scale"] = jnp.where(s > 1e-6, s, 1.0)
    variables["norm"] = norm
    return variables


def _vector(x, n: int, name: str) -> jax.Array:
    x = jnp.asarray(x, jnp.float32)
    if x.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {x.shape}")
    if not isinstance(x, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(x))):
        raise ValueError(f"{name} must be finite")
    return x


def module_of(variables: Variables, config: DANConfig = DANConfig()) -> DAN:
    """The module matching ``variables`` (its input size is read from them)."""
    return DAN(int(variables["norm"]["mean"].shape[-1]), config)


def _check_input(variables: Variables, l) -> jax.Array:
    l = jnp.asarray(l)
    m = int(variables["norm"]["mean"].shape[-1])
    if l.ndim < 1 or l.shape[-1] != m:
        # never broadcast a wrong-sized command against the m-muscle normalisation
        raise ValueError(f"l must have shape (..., {m}), one input per DAN feature (lengths [mm]), got {l.shape}")
    return l


def logit(variables: Variables, l: jax.Array, config: DANConfig = DANConfig()) -> jax.Array:
    """Danger logit in eval mode for ``l`` of shape (..., m) [mm]."""
    l = _check_input(variables, l)
    return module_of(variables, config).apply(variables, l, train=False)


def predict(variables: Variables, l: jax.Array, config: DANConfig = DANConfig()) -> jax.Array:
    """Danger probability ``p = h(l)`` in [0, 1], eval mode, for ``l`` (..., m) [mm]."""
    return jax.nn.sigmoid(logit(variables, l, config))


def loss_fn(
    params,
    variables: Variables,
    l: jax.Array,
    p: jax.Array,
    weight: jax.Array | None = None,
    config: DANConfig = DANConfig(),
):
    """Binary cross-entropy in train mode; returns ``(loss, new_batch_stats)``.

    ``weight`` (B,) masks samples out of the loss (their rows still pass through
    BatchNorm, so callers fill masked rows with real samples).
    """
    l = _check_input(variables, l)
    v = {**variables, "params": params}
    z, updates = module_of(variables, config).apply(v, l, train=True, mutable=["batch_stats"])
    bce = optax.sigmoid_binary_cross_entropy(z, p)
    if weight is None:
        loss = jnp.mean(bce)
    else:
        loss = jnp.sum(bce * weight) / jnp.maximum(jnp.sum(weight), 1.0)
    return loss, updates["batch_stats"]


def train_step(
    variables: Variables,
    opt_state,
    l: jax.Array,
    p: jax.Array,
    tx: optax.GradientTransformation,
    config: DANConfig = DANConfig(),
):
    """One optimizer step on a batch; returns ``(variables, opt_state, loss)``."""
    (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
        variables["params"], variables, l, p, None, config
    )
    updates, opt_state = tx.update(grads, opt_state, variables["params"])
    params = optax.apply_updates(variables["params"], updates)
    return {**variables, "params": params, "batch_stats": batch_stats}, opt_state, loss


#: [N] default scale of the tension inputs of :func:`with_tension` (about half the paper's f_thre).
F_SCALE = 100.0
#: [mm] default scale of the wire-travel inputs of :func:`with_wire`.
W_SCALE = 5.0
#: [mm] default reach of :func:`wire_travel`: the simulated arm's winding motor in one
#: 8-ms control period (200 mm/s); set your motor's (``LoopConfig.wire_reach``).
WIRE_REACH = 1.6


def wire_travel(l, w, reach=WIRE_REACH):
    """The wire travel a DAN on ``[l, f, travel]`` sees for command ``l`` [mm] from the
    measured wire length ``w`` [mm]: ``clip(l - w, -reach, reach)`` [ours].

    A command farther than the motor's ``reach`` [mm] in one control period is judged by
    the period's move toward it, which is all the arm will feel before the next reading
    and the next judgement. Unclipped, a command many millimetres away is outside
    anything a DAN learned from recorded motion (whose commands move smoothly), and a
    DAN extrapolates there.

    >>> import jax.numpy as jnp
    >>> wire_travel(jnp.array([300.0, 310.0, 290.0]), jnp.array([300.5, 300.0, 300.0])).tolist()
    [-0.5, 1.600000023841858, -1.600000023841858]
    """
    return jnp.clip(l - w, -reach, reach)


def with_tension(variables: Variables, f_scale: float = F_SCALE) -> Variables:
    """A DAN on ``x = [l, f]`` (2m inputs: lengths [mm], then tensions [N]) that predicts
    exactly what ``variables`` predicts on ``l``, for any ``f`` [ours].

    The tension inputs are normalised by ``(f - 0) / f_scale`` and enter the first layer
    with zero weights, so a pretrained length DAN keeps its judgement until the online
    learner (which sees ``[l, f]``) gives the tension a weight. Works on one network or
    a stack of them (leading axes are kept).

    >>> import jax, jax.numpy as jnp
    >>> v = init(jax.random.key(0), 3, l_mean=jnp.full(3, 300.0), l_scale=jnp.full(3, 20.0))
    >>> w = with_tension(v)
    >>> l = jnp.array([290.0, 300.0, 310.0])
    >>> bool(predict(w, jnp.concatenate([l, jnp.array([0.0, 250.0, 9.0])])) == predict(v, l))
    True
    """
    if not (isinstance(f_scale, (int, float)) and f_scale > 0):
        raise ValueError(f"f_scale must be a positive number [N], got {f_scale!r}")
    return _widen(variables, n_inputs(variables), f_scale)


def _widen(variables: Variables, k: int, scale: float) -> Variables:
    """``variables`` with ``k`` more inputs, normalised by ``(x - 0) / scale``, entering the
    first layer with zero weights (so every prediction is unchanged)."""
    norm, params = variables["norm"], variables["params"]
    first = params.get("Dense_0")
    if first is None:
        raise ValueError("variables are not a DAN's (no first Dense layer 'Dense_0')")
    lead = norm["mean"].shape[:-1]
    kernel = first["kernel"]  # (..., inputs, width)
    new_norm = {
        **norm,
        "mean": jnp.concatenate([norm["mean"], jnp.zeros(lead + (k,), norm["mean"].dtype)], -1),
        "scale": jnp.concatenate([norm["scale"], jnp.full(lead + (k,), scale, norm["scale"].dtype)], -1),
    }
    pad = jnp.zeros(kernel.shape[:-2] + (k, kernel.shape[-1]), kernel.dtype)
    new_first = {**first, "kernel": jnp.concatenate([kernel, pad], -2)}
    return {**variables, "norm": new_norm, "params": {**params, "Dense_0": new_first}}


def with_wire(variables: Variables, w_scale: float = W_SCALE) -> Variables:
    """A DAN on ``x = [l, f, travel]`` (3m inputs: lengths [mm], tensions [N], then the wire
    travel [mm] from the measured wire length, :func:`wire_travel`) that predicts exactly what the
    ``[l, f]`` DAN ``variables`` (:func:`with_tension`) predicts, for any travel [ours].

    The travel inputs are normalised by ``(travel - 0) / w_scale`` and enter the first layer
    with zero weights. Works on one network or a stack of them.

    >>> import jax, jax.numpy as jnp
    >>> v = with_tension(init(jax.random.key(0), 3, l_mean=jnp.full(3, 300.0), l_scale=jnp.full(3, 20.0)))
    >>> x = jnp.array([290.0, 300.0, 310.0, 0.0, 250.0, 9.0])
    >>> bool(predict(with_wire(v), jnp.concatenate([x, jnp.array([1.0, -2.0, 0.5])])) == predict(v, x))
    True
    """
    if not (isinstance(w_scale, (int, float)) and w_scale > 0):
        raise ValueError(f"w_scale must be a positive number [mm], got {w_scale!r}")
    width = n_inputs(variables)
    if width % 2:
        raise ValueError(f"with_wire widens an [l, f] DAN (2m inputs, network.with_tension), got {width} inputs")
    return _widen(variables, width // 2, w_scale)


def widened(variables: Variables, tension: bool = False, wire: bool = False) -> Variables:
    """A length DAN widened for ``dan_input="length+tension"`` (``tension``: :func:`with_tension`)
    or ``"length+tension+wire"`` (``wire``: then :func:`with_wire` too); unchanged otherwise."""
    if tension or wire:
        variables = with_tension(variables)
    return with_wire(variables) if wire else variables


def n_inputs(variables: Variables) -> int:
    """The DAN's input size (``m`` for a length DAN, ``2m`` after :func:`with_tension`,
    ``3m`` after :func:`with_wire`)."""
    return int(variables["norm"]["mean"].shape[-1])
