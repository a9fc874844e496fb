"""Shared plumbing of the benchmark scripts (benchmarks/): device facts, timing, JSON output,
and the reliability benchmarks' population of arms, faults, DAN and on-device reductions.

Impure helpers (timing, printing, files, building the population) plus jitted on-device
reductions of one chunk's records, so only a few numbers per chunk reach the host. Lives
in the package (not in benchmarks/) so every script, wherever it sits, imports it the
same way.
"""

from __future__ import annotations

import ctypes
import json
import os
import resource
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import PretrainParams, faults, loop, metrics, pretrain

#: overshoot histogram: 1 N bins from 0 to OVERSHOOT_MAX N (anything above lands in the last bin)
OVERSHOOT_MAX = 5000


def facts() -> dict:
    import mujoco

    from dan_jax.runner import environment

    return environment(mujoco=mujoco.__version__)


def timed(fn, *args, repeats: int = 3):
    """Median wall time [s] of ``fn(*args)`` (blocked), after one warm-up call."""
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)), ts


def peak_memory_bytes():
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # CPU backends may not report
        return None
    return None if not stats else stats.get("peak_bytes_in_use")


def write(out: str | None, name: str, obj) -> Path | None:
    if out is None:
        return None
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    p = d / name
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=lambda o: o.item() if hasattr(o, "item") else str(o)))
    os.replace(tmp, p)
    return p


class Population(NamedTuple):
    plant: Any  # dan_jax.plant.Plant (wrapped by faults.with_faults when faults are on)
    geometric: Any
    model: Any  # per-arm model pytree (batched leaves)
    axes: Any  # in_axes of model
    peak: Any  # batched extras -> (...) [N] true peak tension of each step (for overshoot); None without faults
    name: str
    impl: str = "jax"  # physics backend of a "sims" population (sims.config.ArmConfig.impl, resolved)


def sims_payload(model, load_kg):
    """``faults.with_faults`` payload hook for a `sims` arm: add ``load_kg`` [kg] to the
    end-effector body's mass (``body_mass`` is a traced mjx field)."""
    mx = model.mjx
    return model.replace(mjx=mx.tree_replace({"body_mass": mx.body_mass.at[model.info.ee_body].add(load_kg)}))


def population(kind: str, n_arms: int, seed: int, fault_params=None, impl: str = "auto") -> Population:
    """``n_arms`` randomized arms of ``kind`` ("sims": the Musashi-like MJX arm, physics
    backend ``impl``; "toy": the pure-JAX test plant), wrapped with faults if
    ``fault_params`` (per-arm :class:`dan_jax.faults.FaultParams`, or a callable
    ``(n_muscles) -> FaultParams``) is given."""
    keys = jax.random.split(jax.random.key(seed), n_arms)
    if kind == "sims":
        from sims import arm as arm_lib
        from sims import randomize as rnd
        from sims.config import ArmConfig

        arm = arm_lib.make_arm(config=ArmConfig(impl=impl, warp_max_arms=max(ArmConfig().warp_max_arms, n_arms)))
        impl = arm.impl
        plant, geo = arm.plant, arm.geometric
        model, axes = rnd.randomize(arm.nominal, keys)
        payload = sims_payload
        inner_peak = lambda e: e.peak_tension  # noqa: E731  noise-free max over substeps and muscles
    elif kind == "toy":
        from dan_jax import testing as tp

        plant, geo = tp.PLANT, tp.GEOMETRIC
        model, axes = tp.models(jax.random.key(seed), n_arms), 0
        payload = tp.payload
        inner_peak = None
        impl = "jax"
    else:
        raise ValueError(f"plant must be 'sims' or 'toy', got {kind!r}")
    if fault_params is None:
        return Population(plant, geo, model, axes, None, kind, impl)
    fp = fault_params(plant.n_muscles) if callable(fault_params) else fault_params
    wrapped = faults.with_faults(plant, payload=payload)
    peak = (lambda e: jnp.max(e.tension_true, axis=-1)) if inner_peak is None else (lambda e: inner_peak(e.inner))
    return Population(wrapped, geo, faults.FaultModel(model, fp), faults.FaultModel(axes, 0), peak, kind, impl)


def initial_dan(pop: Population, seed: int, quick: bool):
    """One initially trained DAN (paper's settings; fewer samples and epochs with ``quick``)."""
    p = PretrainParams(n_samples=3000, epochs=20) if quick else PretrainParams()
    return jax.jit(lambda k: pretrain.pretrain(k, pop.geometric, p)[0])(jax.random.key(seed + 1000))


def init_states(pop: Population, variables, params, seed: int, n_arms: int):
    fn = jax.jit(
        jax.vmap(lambda k, m: loop.init(k, pop.plant, pop.geometric, variables, m, params), in_axes=(0, pop.axes))
    )
    return fn(jax.random.split(jax.random.key(seed), n_arms), pop.model)


def malloc_trim() -> bool:
    """Hand the C heap's free pages back to the OS (glibc ``malloc_trim(0)``; impure).

    RSS counts pages that ``free`` kept for reuse; after a trim it is closer to the
    memory actually held. False where there is no glibc (the call is then skipped)."""
    try:
        return bool(ctypes.CDLL("libc.so.6").malloc_trim(0))
    except (OSError, AttributeError):
        return False


def memory_bytes() -> dict:
    """Device memory in use (JAX memory_stats, GPU) and this process's resident set size [bytes]."""
    out = {}
    try:
        stats = jax.devices()[0].memory_stats() or {}
    except Exception:  # CPU backends may not report
        stats = {}
    if "bytes_in_use" in stats:
        out["device_bytes_in_use"] = int(stats["bytes_in_use"])
        out["device_peak_bytes"] = int(stats.get("peak_bytes_in_use", 0))
    try:
        with open("/proc/self/statm") as f:
            out["rss_bytes"] = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        out["rss_bytes"] = int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024
    return out


def percentiles_from_hist(hist: np.ndarray, top: float, qs=(50, 90, 99, 99.9)) -> dict:
    """Percentiles [N] of a 1 N-bin histogram (upper bin edge, at most the exact max ``top``; None if empty)."""
    total = hist.sum()
    if total == 0:
        return {f"p{q}": None for q in qs}
    cum = np.cumsum(hist)
    return {f"p{q}": min(float(np.searchsorted(cum, q / 100.0 * total) + 1), round(float(top), 1)) for q in qs}


def bn_stats(variables) -> dict:
    """Bounds of the BatchNorm running statistics over all arms and layers, and the
    median arm's (leaves carry a leading arm axis): the maximum is one arm's, the median
    tells whether the population drifts or a few arms do."""
    means = [np.asarray(v["mean"]) for v in variables["batch_stats"].values()]
    vars_ = [np.asarray(v["var"]) for v in variables["batch_stats"].values()]
    per_arm = lambda xs, f: np.max(np.stack([f(x.reshape(x.shape[0], -1)).max(axis=1) for x in xs]), axis=0)  # noqa: E731
    arm_var = per_arm(vars_, lambda x: x) if vars_[0].ndim > 1 else None
    arm_mean = per_arm(means, np.abs) if means[0].ndim > 1 else None
    out = {
        "finite": bool(all(np.all(np.isfinite(x)) for x in means + vars_)),
        "max_abs_mean": float(max(np.nanmax(np.abs(x)) for x in means)),
        "max_var": float(max(np.nanmax(x) for x in vars_)),
        "min_var": float(min(np.nanmin(x) for x in vars_)),
    }
    if arm_var is not None:
        out.update(
            {
                "median_arm_max_var": float(np.nanmedian(arm_var)),
                "max_var_arm": int(np.nanargmax(arm_var)),
                "median_arm_max_abs_mean": float(np.nanmedian(arm_mean)),
            }
        )
    return out


def all_finite(tree) -> np.ndarray:
    """Per arm (leading axis): every leaf finite."""
    leaves = [np.asarray(x).reshape(np.shape(x)[0], -1) for x in jax.tree.leaves(tree)]
    return np.all(np.stack([np.all(np.isfinite(x), axis=1) for x in leaves]), axis=0)


@jax.jit
def chunk_sums(rec):
    """A chunk's records -> a few sums (on device): what the long run keeps per window."""
    c = metrics.counts(rec.p_pred, rec.label)
    h_pos, h_neg = metrics.histogram(rec.p_pred.ravel(), rec.label.ravel())  # pooled over arms: ROC-AUC, PR-AUC
    up = rec.updated
    loss = jnp.where(up, rec.loss, 0.0)
    return dict(
        tp=c.tp.sum(),
        fp=c.fp.sum(),
        tn=c.tn.sum(),
        fn=c.fn.sum(),
        danger=jnp.sum(rec.label > 0.5),
        added=jnp.sum(rec.added),
        updates=jnp.sum(up),
        loss_sum=jnp.sum(loss),
        loss_max=jnp.max(jnp.where(up, rec.loss, -jnp.inf)),
        loss_nonfinite=jnp.sum(up & ~jnp.isfinite(rec.loss)),
        tension_max=jnp.max(rec.tension_max),
        nonfinite_physics=jnp.sum(~rec.finite),
        steps=jnp.asarray(rec.label.size),
        hist_pos=h_pos,
        hist_neg=h_neg,
    )
