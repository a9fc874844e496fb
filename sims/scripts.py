"""Shared setup of the example scripts: arms, initial DAN, device facts, JSON output.

Impure helpers (argument parsing, files, printing) live here, outside every jitted
function.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import loop


def parser(description: str, arms: int, seconds: float) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--arms", type=int, default=arms, help="randomized arms run in parallel")
    p.add_argument("--seconds", type=float, default=seconds, help="robot time of the learning run [s]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", type=str, default=None, help="MJCF of a tendon-driven arm (default: built-in Musashi-like arm)")
    p.add_argument("--out", type=str, required=False, default=None, help="output folder (default: out/<script>)")
    p.add_argument("--chunk", type=int, default=250, help="control steps per compiled call")
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    from sims.config import IMPLS

    p.add_argument("--impl", choices=IMPLS, default="auto",
                   help="physics backend (sims.config.ArmConfig.impl): auto = MuJoCo Warp on a GPU with "
                        "warp-lang, else MJX's JAX implementation")
    p.add_argument("--update-slots", type=int, default=-1,
                   help="learner updates computed per step across the batch: -1 = ceil(arms/64), "
                        "0 = every arm's masked update (the paper's timing exactly; slower)")
    return p


def update_slots(args, n_arms: int | None = None) -> int:
    """``LoopConfig.update_slots`` from ``--update-slots`` [ours]: only arms with a pending
    datum are trained, at most this many per step; another pending arm waits a step."""
    n = args.arms if n_arms is None else n_arms
    if args.update_slots < -1:
        raise ValueError(f"--update-slots must be -1 (auto), 0 or a positive count, got {args.update_slots}")
    return loop.auto_update_slots(n) if args.update_slots == -1 else args.update_slots


def learn_rollout(arm, config, axes, args, params_axes=None, n_arms: int | None = None):
    """The compiled batched learning loop for ``config`` with the ``--update-slots`` choice."""
    if config.learn:
        config = dataclasses.replace(config, update_slots=update_slots(args, n_arms))
    return loop.batched_rollout(arm.plant, arm.geometric, config, model_axes=axes, params_axes=params_axes)


def check_durations(p: argparse.ArgumentParser, dt: float, chunk: int, durations: dict[str, float]) -> None:
    """Refuse, before anything runs, a duration that is not whole chunks of control steps.

    ``durations`` maps what the user set (``"--eval-seconds"``, or e.g. ``"--seconds / 3"``
    for snapshot times) to its value [s]. The runner needs whole chunks; checking here
    spares a GPU run that would learn for minutes and then stop at the evaluation.
    """
    if chunk < 1:
        p.error(f"--chunk must be >= 1, got {chunk}")
    for label, s in durations.items():
        n = s / dt
        if not (n > 0 and abs(n - round(n)) < 1e-6 and round(n) % chunk == 0):
            p.error(f"{label} {s:g} s is {n:g} control steps of {dt * 1e3:g} ms, not a multiple of "
                    f"--chunk {chunk} ({chunk * dt:g} s): use a multiple of {chunk * dt:g} s or another --chunk")


def out_dir(args, name: str) -> Path:
    d = Path(args.out or f"out/{name}")
    d.mkdir(parents=True, exist_ok=True)
    return d


def device_facts() -> dict:
    import mujoco

    from dan_jax.runner import environment

    return environment(mujoco=mujoco.__version__)


def add_dan_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dan", type=str, default=None,
                   help="orbax folder of per-arm DANs (online_learning.py's OUT/dan); the arms are those they learned on")
    p.add_argument("--dan-arms", type=int, default=None,
                   help="use only the first K arms of the --dan population (e.g. a GPU run's DANs on the CPU)")


def adopt_dan_population(args) -> int | None:
    """Match ``args`` to the arms the ``--dan`` networks learned on (impure: reads files).

    The saved count and seed identify the arms (arm ``i`` is the ``i``-th key of
    ``split(key(seed), count)``), so they override ``--arms`` / ``--seed``;
    ``--dan-arms K`` then keeps the first K of them. Returns the saved count (the
    population to restore before slicing), or None without ``--dan``.
    """
    from dan_jax import checkpoint

    if not args.dan:
        if args.dan_arms is not None:
            raise ValueError("--dan-arms needs --dan")
        return None
    meta = checkpoint.metadata(args.dan)
    for k in ("arms", "seed"):
        if k in meta and meta[k] != getattr(args, k):
            keep = f"; --dan-arms {args.dan_arms} keeps the first {args.dan_arms}" if k == "arms" and args.dan_arms else ""
            print(f"--dan was learned with {k}={meta[k]}: using it (not {getattr(args, k)}){keep}")
            setattr(args, k, int(meta[k]))
    saved = args.arms
    if args.dan_arms is not None:
        if not 1 <= args.dan_arms <= saved:
            raise ValueError(f"--dan-arms must be in [1, {saved}] (the saved population), got {args.dan_arms}")
        args.arms = args.dan_arms
    args.population = saved
    return saved


def restore_dans(args, like_one, saved: int):
    """The first ``args.arms`` of the ``saved`` per-arm DANs in ``--dan`` (latest step)."""
    from dan_jax import checkpoint

    step, v = checkpoint.restore(args.dan, broadcast(like_one, saved))
    return step, jax.tree.map(lambda x: x[: args.arms], v)


def make_arms(args, randomize_params=None, max_batch: int | None = None):
    """The arm type, its randomized population and the matching ``in_axes``.

    With ``args.population`` set (``adopt_dan_population``), the arms are the first
    ``args.arms`` of that population: the same arms whatever the slice. ``max_batch`` is
    the most arms one compiled program will step (default ``4 * args.arms``: the
    snapshot evaluation runs four snapshots as one batch); MuJoCo Warp sizes its shared
    contact buffer for it (``ArmConfig.warp_max_arms``).
    """
    from sims import arm as arm_lib
    from sims import randomize as rnd
    from sims.config import ArmConfig

    batch = 4 * args.arms if max_batch is None else max_batch
    config = ArmConfig(impl=getattr(args, "impl", "auto"), warp_max_arms=max(ArmConfig().warp_max_arms, batch))
    arm = arm_lib.make_arm(args.model, config)
    population = getattr(args, "population", args.arms)  # >= args.arms (adopt_dan_population)
    keys = jax.random.split(jax.random.key(args.seed), population)[: args.arms]
    params = rnd.RandomizeParams() if randomize_params is None else randomize_params
    models, axes = rnd.randomize(arm.nominal, keys, params)
    return arm, models, axes


def initial_dan(arm, seed: int, n_arms: int | None = None, joint: bool = False):
    """Initial training on the geometric model (one network, or one per arm)."""
    from dan_jax import pretrain
    from dan_jax.plant import GeometricModel

    geo = arm.geometric
    if joint:  # ablation: the DAN sees joint angles, so "muscle length" is the identity
        geo = GeometricModel(geo.joint_lower, geo.joint_upper, lambda th, f: th, geo.n_joints, geo.n_joints)
    fn = jax.jit(lambda k: pretrain.pretrain(k, geo)[0])
    t = time.perf_counter()
    if n_arms is None:
        v = fn(jax.random.key(seed + 1000))
    else:
        v = jax.jit(jax.vmap(lambda k: pretrain.pretrain(k, geo)[0]))(jax.random.split(jax.random.key(seed + 1000), n_arms))
    jax.block_until_ready(v)
    return v, time.perf_counter() - t


def broadcast(tree, n: int):
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), tree)


def init_states(arm, variables, models, axes, params, seed: int, n: int, repeat: int = 1):
    """Initial loop states of ``n`` arms; ``variables`` carry a leading arm axis.

    ``repeat = C`` (a sweep's configs, config-major) gives arm ``j`` of every config
    the same key — the same motions and noise — so configs are compared on paired
    runs, not on different random motions.
    """
    if n % repeat:
        raise ValueError(f"init_states: n={n} is not a multiple of repeat={repeat}")
    keys = jnp.tile(jax.random.split(jax.random.key(seed), n // repeat), repeat)
    fn = jax.jit(jax.vmap(lambda k, v, m: loop.init(k, arm.plant, arm.geometric, v, m, params), in_axes=(0, 0, axes)))
    return fn(keys, variables, models)


def write_json(path: Path, obj) -> None:
    def default(o):
        if isinstance(o, (np.floating, np.integer)):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        return str(o)

    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=default))
    os.replace(tmp, path)
