"""The calibration protocol of the simulated arms: the batched no-DAN run and its analysis.

Shared by ``benchmarks/sim_calibration.py`` and ``benchmarks/calibration_spreads.py``
(see the former's docstring for the protocol and the danger-cause attribution).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import commands, safety
from dan_jax.params import CommandParams, SafetyParams

CAUSES = ("pulley_jam", "foam", "torso", "joint_limit", "antagonist")


def make_runner(arm, in_axes, chunk: int, cmd_params: CommandParams, safety_params: SafetyParams):
    """Jitted ``(carry, key) -> (carry, per-step records)`` for ``chunk`` control steps."""
    plant, geo = arm.plant, arm.geometric
    dt = plant.dt

    def one_step(carry, key, model):
        cstate, sstate, pstate, f_meas = carry
        k_cmd, k_plant = jax.random.split(key)
        cstate, cmd = commands.step(k_cmd, cstate, geo, cmd_params, dt)
        sstate, sinfo = safety.step(sstate, f_meas, safety_params)
        pstate, meas = plant.step(k_plant, safety.command(cmd.l_ref, sstate), pstate, model)
        e = meas.extras
        over = jnp.any(meas.tension > safety_params.f_thre)
        rec = dict(
            danger=jnp.any(sinfo.active),
            over=over,
            jam=e.pulley_jam,
            foam=e.foam_contact,
            torso=e.torso_contact,
            limit=e.joint_limit,
            finite=e.finite,
            peak=e.peak_tension,
            err=jnp.max(jnp.abs(meas.theta - cmd.theta)),
        )
        return (cstate, sstate, pstate, meas.tension), rec

    def chunk_one(carry, key, model):
        keys = jax.random.split(key, chunk)
        return jax.lax.scan(lambda c, k: one_step(c, k, model), carry, keys)

    return jax.jit(jax.vmap(chunk_one, in_axes=(0, 0, in_axes)))


def init_carry(arm, keys, models, in_axes, cmd_params):
    def one(key, model):
        k1, k2 = jax.random.split(key)
        cstate = commands.init(k1, arm.geometric, cmd_params, theta0=arm.theta0)
        return (
            cstate,
            safety.init(arm.plant.n_muscles),
            arm.plant.init(k2, model),
            jnp.zeros((arm.plant.n_muscles,), jnp.float32),
        )

    return jax.jit(jax.vmap(one, in_axes=(0, in_axes)))(keys, models)


def episodes(danger: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of each run of True in a 1-D bool array (end exclusive)."""
    d = np.concatenate([[False], danger.astype(bool), [False]])
    edges = np.flatnonzero(d[1:] != d[:-1])
    return list(zip(edges[0::2], edges[1::2]))


def attribute(rec: dict, arm_i: int, start: int, end: int) -> str:
    sl = slice(start, end)
    over = rec["over"][arm_i, sl]
    pick = over if over.any() else np.ones_like(over)
    for cause, key in (("pulley_jam", "jam"), ("foam", "foam"), ("torso", "torso"), ("joint_limit", "limit")):
        if rec[key][arm_i, sl][pick].any():
            return cause
    return "antagonist"


def summary(x) -> dict:
    x = np.asarray(x, np.float64)
    return dict(
        mean=float(x.mean()),
        p10=float(np.percentile(x, 10)),
        median=float(np.median(x)),
        p90=float(np.percentile(x, 90)),
        min=float(x.min()),
        max=float(x.max()),
    )


def analyse(rec: dict, dt: float) -> dict:
    n_arms, n_steps = rec["danger"].shape
    seconds = n_steps * dt
    frac, eps, peak = [], [], []
    cause_frac = {c: [] for c in CAUSES}
    cause_count = {c: 0 for c in CAUSES}
    for i in range(n_arms):
        ep = episodes(rec["danger"][i])
        frac.append(rec["danger"][i].mean())
        eps.append(len(ep) * 300.0 / seconds)
        peak.append(rec["peak"][i].max())
        labels = [attribute(rec, i, s, e) for s, e in ep]
        for c in CAUSES:
            k = labels.count(c)
            cause_count[c] += k
            cause_frac[c].append(k / len(labels) if labels else 0.0)
    total = max(sum(cause_count.values()), 1)
    return dict(
        danger_fraction=summary(frac),
        episodes_per_300s=summary(eps),
        peak_tension=summary(peak),
        causes={
            c: dict(summary(cause_frac[c]), episodes=cause_count[c], share_of_all_episodes=cause_count[c] / total)
            for c in CAUSES
        },
        tracking_error_deg=summary(np.degrees(np.median(rec["err"], axis=1))),
        non_finite_arms=[int(i) for i in np.flatnonzero(~rec["finite"].all(axis=1))],
        arms=n_arms,
        seconds=seconds,
        control_dt=dt,
    )
