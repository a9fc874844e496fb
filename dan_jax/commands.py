"""The paper's random-motion command generator (Sec. IV-B).

Random joint targets uniform within the geometric model's limits, converted to
target muscle lengths by the geometric model with a random target tension. The
paper does not say how targets are reached; we move the joint target from the
previous one to the next along a minimum-jerk profile over ``period`` seconds
(``s(u) = 10u^3 - 15u^4 + 6u^5``), and interpolate the target tension the same way
[ours]. The controller never sees the true joint angles: only ``l_ref`` is sent.

Example::

    >>> import jax, jax.numpy as jnp
    >>> from dan_jax import commands, CommandParams
    >>> from dan_jax.plant import GeometricModel
    >>> geo = GeometricModel(jnp.full(2, -1.0), jnp.full(2, 1.0),
    ...                      lambda th, f: 300.0 + 20.0 * jnp.concatenate([th, -th]) - f / 10, 4, 2)
    >>> s = commands.init(jax.random.key(0), geo, CommandParams())
    >>> s, cmd = commands.step(jax.random.key(1), s, geo, CommandParams(), dt=0.008)
    >>> cmd.l_ref.shape
    (4,)
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dan_jax.params import CommandParams
from dan_jax.plant import GeometricModel


class CommandState(NamedTuple):
    theta_from: jax.Array  # (n,) [rad]
    theta_to: jax.Array  # (n,) [rad]
    f_from: jax.Array  # (m,) [N]
    f_to: jax.Array  # (m,) [N]
    t: jax.Array  # () [s] time since the current segment began


class Command(NamedTuple):
    theta: jax.Array  # (n,) [rad] joint target this step (not sent: evaluation only)
    f_target: jax.Array  # (m,) [N]
    l_ref: jax.Array  # (m,) [mm] the command
    new_target: jax.Array  # () bool, a new random target was drawn this step


def _draw(key, geometric: GeometricModel, params: CommandParams):
    k_th, k_f = jax.random.split(key)
    lo = jnp.asarray(geometric.joint_lower, jnp.float32) + params.margin
    hi = jnp.asarray(geometric.joint_upper, jnp.float32) - params.margin
    theta = lo + jax.random.uniform(k_th, lo.shape) * (hi - lo)
    f = params.f_low + jax.random.uniform(k_f, (geometric.n_muscles,)) * (params.f_high - params.f_low)
    return theta, f


def init(key: jax.Array, geometric: GeometricModel, params: CommandParams, theta0=None) -> CommandState:
    """Start at ``theta0`` (default: mid-range) heading to a first random target."""
    lo = jnp.asarray(geometric.joint_lower, jnp.float32)
    hi = jnp.asarray(geometric.joint_upper, jnp.float32)
    theta0 = 0.5 * (lo + hi) if theta0 is None else jnp.asarray(theta0, jnp.float32)
    theta1, f1 = _draw(key, geometric, params)
    f0 = jnp.full((geometric.n_muscles,), 0.5 * (params.f_low + params.f_high), jnp.float32)
    return CommandState(theta0, theta1, f0, f1, jnp.zeros((), jnp.float32))


def min_jerk(u):
    u = jnp.clip(u, 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u**2)


def step(key, state: CommandState, geometric: GeometricModel, params: CommandParams, dt: float):
    """Advance ``dt`` seconds; returns ``(state, Command)``."""
    t = state.t + dt
    new = t >= params.period
    theta_next, f_next = _draw(key, geometric, params)
    state = CommandState(
        theta_from=jnp.where(new, state.theta_to, state.theta_from),
        theta_to=jnp.where(new, theta_next, state.theta_to),
        f_from=jnp.where(new, state.f_to, state.f_from),
        f_to=jnp.where(new, f_next, state.f_to),
        t=jnp.where(new, t - params.period, t),
    )
    s = min_jerk(state.t / params.period)
    theta = state.theta_from + s * (state.theta_to - state.theta_from)
    f = state.f_from + s * (state.f_to - state.f_from)
    return state, Command(theta=theta, f_target=f, l_ref=geometric.muscle_length(theta, f), new_target=new)
