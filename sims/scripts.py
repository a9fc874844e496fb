"""Shared setup of the example scripts: arms, initial DAN, device facts, JSON output.

Impure helpers (argument parsing, files, printing) live here, outside every jitted
function. In the package (not in examples/) so benchmarks reuse it without path tricks.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import cli, loop
from sims import cli as sims_cli
from sims.config import ArmConfig

#: [s] control period of the simulated arms (``ArmConfig.control_dt``, whatever the MJCF's
#: own timestep); known before any model is built, so durations are fitted while the
#: command line is read
CONTROL_DT = ArmConfig().control_dt
#: control steps per compiled call unless ``--chunk`` is given or the durations need another
DEFAULT_CHUNK = 250


def parser(description: str, arms: int, seconds: float) -> argparse.ArgumentParser:
    p = cli.ArgumentParser(description=description)
    p.add_argument("--arms", type=cli.arms, default=arms, help="randomized arms run in parallel")
    p.add_argument("--seconds", type=cli.seconds, default=seconds, help="robot time of the learning run [s]")
    p.add_argument("--seed", type=cli.seed, default=0)
    p.add_argument(
        "--model",
        type=sims_cli.model,
        default=None,
        help="MJCF of a tendon-driven arm (default: built-in Musashi-like arm); see python -m sims.inspect",
    )
    p.add_argument(
        "--auto-scale",
        action="store_true",
        help="fit f_thre, C_diff and the noise C_st to --model's muscles (python -m sims.inspect MODEL "
        "shows the suggestion and the rule); a typed value wins",
    )
    p.add_argument(
        "--out", type=cli.out_dir(), required=False, default=None, help="output folder (default: out/<script>)"
    )
    p.add_argument(
        "--chunk",
        type=cli.count(1, 10**6),
        default=None,
        help=f"control steps per compiled call (default: {DEFAULT_CHUNK}, or the largest <= {DEFAULT_CHUNK} "
        "that fits the durations)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide progress bars")
    from sims.config import IMPLS

    p.add_argument(
        "--impl",
        choices=IMPLS,
        default="auto",
        help="physics backend (sims.config.ArmConfig.impl): auto = MuJoCo Warp on a GPU with "
        "warp-lang, else MJX's JAX implementation",
    )
    p.add_argument(
        "--update-slots",
        type=cli.integer(-1, cli.MAX_ARMS),
        default=-1,
        help="learner updates computed per step across the batch: -1 = ceil(arms/64), "
        "0 = every arm's masked update (the paper's timing exactly; slower)",
    )
    return p


def fit_durations(
    p: argparse.ArgumentParser,
    args,
    *,
    eval_fraction: float | None = None,
    snapshot_fractions=(),
    learn: bool = True,
    multiple_of=None,
) -> cli.Durations:
    """Fit ``--seconds`` / ``--eval-seconds`` / ``--chunk`` to whole chunks, print what was
    chosen (one line) and store it in ``args`` (``chunk``, ``seconds``, ``eval_seconds``,
    ``snapshots``); a combination the user typed that cannot fit is a usage error
    (``dan_jax.cli.fit_durations``)."""
    try:
        d = cli.fit_durations(
            args.seconds,
            CONTROL_DT,
            chunk=args.chunk,
            eval_seconds=getattr(args, "eval_seconds", None),
            eval_fraction=eval_fraction,
            snapshot_fractions=snapshot_fractions,
            learn=learn,
            default_chunk=DEFAULT_CHUNK,
            multiple_of=multiple_of,
        )
    except ValueError as e:
        p.error(str(e))
    args.chunk, args.snapshots = d.chunk, list(d.snapshots)
    if learn:
        args.seconds = d.seconds
    if hasattr(args, "eval_seconds"):
        args.eval_seconds = d.eval_seconds
    print(d.describe(CONTROL_DT))
    return d


def auto_scale(p: argparse.ArgumentParser, args, argv, scaled: dict[str, str]) -> dict | None:
    """Apply ``--auto-scale``: ``sims.inspect``'s suggestion for ``--model`` (impure: prints).

    ``scaled`` maps an ``args`` field to what it follows: ``"tension"`` (f_thre-like [N]:
    shifted by the model's tension scale minus the built-in arm's, so it keeps its margin
    above the tensions that hold a posture) or ``"length"`` (C_diff-like [mm]: multiplied
    by the model's length scale over the built-in arm's); the rule: `sims.inspect`. A
    value the user typed is kept. Sets ``args.pretrain_noise`` [mm] (the initial
    training's ``C_st``). Returns the suggestion, or None without ``--auto-scale``.
    """
    args.pretrain_noise = None
    if not args.auto_scale:
        return None
    from sims import inspect

    try:
        s = inspect.suggest(inspect.measure(args.model))
    except ValueError as e:
        p.error(f"argument --model: {e}")
    given = cli.typed(p, argv)
    change = {"tension": lambda x: x + s["tension_shift_N"], "length": lambda x: x * s["length_scale"]}
    done = []
    for dest, kind in scaled.items():
        flag = "--" + dest.replace("_", "-")
        if dest in given:
            done.append(f"{flag} as typed")
            continue
        v = getattr(args, dest)
        new = [change[kind](x) for x in v] if isinstance(v, list) else change[kind](v)
        if any(x <= 0 for x in (new if isinstance(new, list) else [new])):
            p.error(f"--auto-scale makes {flag} {new} (not > 0) on this model: type {flag}")
        setattr(args, dest, new)
        done.append(f"{flag} {' '.join(f'{x:.4g}' for x in new) if isinstance(new, list) else f'{new:.4g}'}")
    args.pretrain_noise = s["noise_std"]
    done.append(f"noise C_st {s['noise_std']:.3g} mm")
    print(
        f"auto-scale ({args.model or 'built-in arm'}: lengths x{s['length_scale']:.3g}, "
        f"tensions {s['tension_shift_N']:+.1f} N): " + ", ".join(done)
    )
    return s


def adopt(p: argparse.ArgumentParser, args) -> int | None:
    """:func:`adopt_dan_population` with its refusals as usage errors (one line, exit 2)."""
    try:
        return adopt_dan_population(args)
    except (ValueError, OSError, KeyError) as e:
        p.error(str(e))


def update_slots(args, n_arms: int | None = None) -> int:
    """``LoopConfig.update_slots`` from ``--update-slots`` [ours]: only arms with a pending
    datum are trained, at most this many per step; another pending arm waits a step."""
    n = args.arms if n_arms is None else n_arms
    return loop.auto_update_slots(n) if args.update_slots == -1 else args.update_slots


def learn_rollout(arm, config, axes, args, params_axes=None, n_arms: int | None = None):
    """The compiled batched learning loop for ``config`` with the ``--update-slots`` choice."""
    if config.learn:
        config = dataclasses.replace(config, update_slots=update_slots(args, n_arms))
    return loop.batched_rollout(arm.plant, arm.geometric, config, model_axes=axes, params_axes=params_axes)


def out_dir(args, name: str) -> Path:
    d = Path(args.out or f"out/{name}")
    d.mkdir(parents=True, exist_ok=True)
    return d


def device_facts() -> dict:
    import mujoco

    from dan_jax.runner import environment

    return environment(mujoco=mujoco.__version__)


def add_dan_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dan",
        type=cli.checkpoint_dir(),
        default=None,
        help="orbax folder of per-arm DANs (online_learning.py's OUT/dan); the arms are those they learned on",
    )
    p.add_argument(
        "--dan-arms",
        type=cli.arms,
        default=None,
        help="use only the first K arms of the --dan population (e.g. a GPU run's DANs on the CPU)",
    )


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
            keep = (
                f"; --dan-arms {args.dan_arms} keeps the first {args.dan_arms}" if k == "arms" and args.dan_arms else ""
            )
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


def initial_dan(
    arm,
    seed: int,
    n_arms: int | None = None,
    joint: bool = False,
    noise_std: float | None = None,
    tension: bool = False,
    wire: bool = False,
):
    """Initial training on the geometric model (one network, or one per arm); ``noise_std``
    [mm] overrides ``PretrainParams.noise_std`` (``C_st``, e.g. from ``--auto-scale``);
    ``tension``: widened to lengths and tensions (:func:`dan_jax.network.with_tension`),
    and with ``wire`` to the wire travel too (:func:`dan_jax.network.with_wire`)."""
    from dan_jax import PretrainParams, network, pretrain
    from dan_jax.plant import GeometricModel

    geo = arm.geometric
    if joint:  # ablation: the DAN sees joint angles, so "muscle length" is the identity
        geo = GeometricModel(geo.joint_lower, geo.joint_upper, lambda th, f: th, geo.n_joints, geo.n_joints)
    pp = PretrainParams() if noise_std is None else PretrainParams(noise_std=noise_std)
    fn = jax.jit(lambda k: pretrain.pretrain(k, geo, pp)[0])
    t = time.perf_counter()
    if n_arms is None:
        v = fn(jax.random.key(seed + 1000))
    else:
        v = jax.jit(jax.vmap(lambda k: pretrain.pretrain(k, geo, pp)[0]))(
            jax.random.split(jax.random.key(seed + 1000), n_arms)
        )
    v = network.widened(v, tension, wire)
    jax.block_until_ready(v)
    return v, time.perf_counter() - t


#: The fleet prior's arms are those of seed ``--seed + PRIOR_SEED_OFFSET``: never the arms learning.
PRIOR_SEED_OFFSET = 7919
#: [ours] a look-ahead-labelled prior (``--prior-label lookahead``) labels one step in this
#: many (0.4 s apart, or the largest divisor of ``--chunk`` below: the look-ahead costs
#: ``--horizon`` plant steps per candidate), with this many random points of the walk
#: beside ``l_ref``, the command already sent and the lengthened copies
LOOKAHEAD_STRIDE = 50
LOOKAHEAD_WALK = 2


def add_wire_args(p: argparse.ArgumentParser) -> None:
    from dan_jax import network

    p.add_argument(
        "--wire-reach",
        type=cli.positive(1e4, inf=True),
        default=network.WIRE_REACH,
        help="[ours] with --dan-input length+tension+wire: the clip of the wire travel the DAN sees, the winding "
        "motor's reach in one control period [mm] (LoopConfig.wire_reach; inf: unclipped)",
    )


def add_prior_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--fleet-prior",
        action="store_true",
        help="[ours] start every arm from a DAN trained on the geometric model plus the labelled streams "
        "of another population of arms (other seed), recorded first",
    )
    p.add_argument(
        "--prior-arms", type=cli.count(1), default=None, help="arms of the prior's population (default: --arms)"
    )
    p.add_argument(
        "--prior-seconds",
        type=cli.seconds,
        default=None,
        help="robot time each prior arm records [s] (default: --seconds; rounded up to whole chunks)",
    )
    p.add_argument(
        "--prior-horizon",
        type=cli.count(1, 250),
        default=1,
        help="[ours] a prior row is dangerous if the safety mechanism relaxes within this many control steps from "
        "it (1: at its step, the paper's label; 10: a learned 80-ms look-ahead)",
    )


def fleet_prior(args, arm, params, chunk: int, tension: bool = False, wire: bool = False):
    """The fleet prior [ours]: record another population's labelled motion, then
    :func:`dan_jax.pretrain.fleet_prior`, and with ``tension`` also
    :func:`dan_jax.pretrain.fleet_prior_tension` on the tension read before each command,
    a 2m-input DAN for ``--dan-input length+tension``, and with ``wire`` also on the wire
    length measured before each command, a 3m-input DAN for ``--dan-input
    length+tension+wire`` (impure: runs the loop, prints).
    With ``args.prior_label == "lookahead"`` [ours] the rows are modification's candidates
    on the other arms' motion labelled by the ``args.horizon``-step look-ahead
    (:func:`dan_jax.judge.lookahead_rows`; the candidates follow ``params.modify``), not
    the commands sent labelled by the safety mechanism. Returns ``(variables, facts)``;
    :func:`prior_recording` and :func:`fit_prior` are its two halves."""
    from dan_jax import network

    t0 = time.perf_counter()
    rec, facts = prior_recording(args, arm, params, chunk, tension, wire)
    reach = getattr(args, "wire_reach", network.WIRE_REACH)
    v, loss, ok, p = fit_prior(arm, rec, facts["prior_seed"], tension, wire, reach)
    facts = {
        "prior_input": "length+tension+wire" if wire else "length+tension" if tension else "length",
        **facts,
        "prior_wire_reach_mm": reach if wire else None,
        "prior_rows": int(ok.sum()),
        "prior_danger_fraction": float(p.mean()) if p.size else None,
        "prior_loss_last": float(loss[-1]),
        "prior_wall_s": time.perf_counter() - t0,
    }
    n, seconds = facts["prior_arms"], facts["prior_seconds"]
    print(f"fleet prior: {n} other arms x {seconds:g} s, {facts['prior_rows']} rows, {facts['prior_wall_s']:.0f} s")
    return v, facts


def prior_recording(args, arm, params, chunk: int, tension: bool = False, wire: bool = False):
    """:func:`fleet_prior`'s rows: another population's motion (seed ``args.seed +
    PRIOR_SEED_OFFSET``) recorded with ``args.prior_label``'s labels (impure: runs the
    loop). With ``wire`` the rows also carry ``w``, so one recording serves the ``[l, f]``
    and the ``[l, f, travel]`` fits. Returns ``(rows, facts)``."""
    from dan_jax import experiments, network
    from dan_jax.loop import LoopConfig

    n = args.prior_arms or args.arms
    horizon = getattr(args, "prior_horizon", 1)
    label = getattr(args, "prior_label", "safety")
    if wire and not tension:
        raise ValueError("a wire prior is a tension prior that also sees the wire travel: wire needs tension")
    dt = arm.plant.dt
    seconds = -(-int(round((args.prior_seconds or args.seconds) / dt)) // chunk) * chunk * dt  # whole chunks
    other = argparse.Namespace(**{**vars(args), "arms": n, "seed": args.seed + PRIOR_SEED_OFFSET})
    other.__dict__.pop("population", None)
    _, models, axes = make_arms(other)
    geometric_dan, _ = initial_dan(arm, other.seed)
    if label == "lookahead":  # [ours] modification's candidates labelled by the look-ahead judge
        from dan_jax import judge

        look_h = args.horizon
        stride = math.gcd(chunk, LOOKAHEAD_STRIDE)
        v_rec = network.with_tension(geometric_dan)
        v_rec = broadcast(network.with_wire(v_rec) if wire else v_rec, n)
        state = init_states(arm, v_rec, models, axes, params, other.seed + 1, n)
        dan_input = "length+tension+wire" if wire else "length+tension"
        rollout = judge.lookahead_rows(arm.plant, arm.geometric, look_h, stride, LOOKAHEAD_WALK, dan_input)
        fn, select = loop.Batched(rollout, model_axes=axes), lambda r: r
    else:
        look_h = None
        state = init_states(arm, broadcast(geometric_dan, n), models, axes, params, other.seed + 1, n)
        stride = 25  # 0.2 s apart: consecutive 8-ms commands are nearly the same datum
        config = LoopConfig(learn=False, record_vectors=True)
        fn = loop.batched_rollout(arm.plant, arm.geometric, config, model_axes=axes)
        select = lambda r: _prior_rows(r, stride, tension, horizon, wire)  # noqa: E731
    rec = experiments.record(fn, state, models, params, seconds, dt, chunk, select, progress=not args.no_progress)
    if label == "lookahead":
        rec = _candidate_rows(rec)
    facts = {
        "prior_arms": n,
        "prior_seconds": seconds,
        "prior_seed": other.seed,
        "prior_horizon_steps": horizon,
        "prior_label": label,
        "prior_lookahead_horizon_steps": look_h,
        "prior_stride_steps": stride,
    }
    return rec, facts


def fit_prior(arm, rec: dict, seed: int, tension: bool, wire: bool, reach: float):
    """:func:`fleet_prior`'s fit of :func:`prior_recording`'s rows (prior seed ``seed``): the
    length prior, widened to ``[l, f]`` with ``tension`` and to ``[l, f, travel]`` with
    ``wire`` (rows whose wire length is not finite left out). Returns ``(variables, loss,
    ok, p)`` with ``ok`` the rows used and ``p`` their labels."""
    from dan_jax import pretrain

    ok = rec["ok"] & np.all(np.isfinite(rec["w"]), -1) if wire else rec["ok"]
    l, p = rec["l"][ok], rec["p"][ok]
    v, loss = jax.jit(lambda k: pretrain.fleet_prior(k, arm.geometric, l, p))(jax.random.key(seed + 1000))
    if tension:
        f = rec["f"][ok]
        w = rec["w"][ok] if wire else None
        v, loss = jax.jit(lambda k: pretrain.fleet_prior_tension(k, v, l, f, p, w=w, reach=reach))(
            jax.random.key(seed + 1001)
        )
    jax.block_until_ready(v)
    return v, loss, ok, p


def _prior_rows(r, stride: int, tension: bool, horizon: int = 1, wire: bool = False) -> dict:
    """Every ``stride``-th step of one recorded chunk: command, label, usable; with ``tension``
    also the reading of the step before (the DAN's tension input), so the rows start at the
    chunk's second step and each pairs with a reading inside the chunk; with ``wire`` also
    that step's measured wire length ``w`` [mm] (:func:`fit_prior` leaves out the rows
    where it is not finite). ``horizon`` [ours]:
    a row's label is the most dangerous of its step and the ``horizon - 1`` after it within
    the chunk (faulted steps' labels ignored)."""
    ok = (r.fault == 0) & r.finite
    label = r.label
    if horizon > 1:  # the max over [t, t + horizon) within the chunk; faulted steps' labels left out
        lab = jnp.where(ok, label, -jnp.inf)
        ahead = jax.lax.reduce_window(lab, -jnp.inf, jax.lax.max, (1, horizon), (1, 1), ((0, 0), (0, horizon - 1)))
        label = jnp.where(ok, ahead, label)
    if not tension:
        return dict(l=r.vectors["l_target"][:, ::stride], p=label[:, ::stride], ok=ok[:, ::stride])
    l, p, ok_l = (a[:, 1::stride] for a in (r.vectors["l_target"], label, ok))
    n = l.shape[1]
    f, ok_f = r.vectors["tension"][:, ::stride][:, :n], r.finite[:, ::stride][:, :n]
    wired = dict(w=r.vectors["length"][:, ::stride][:, :n]) if wire else {}
    return dict(l=l, p=p, f=f, ok=ok_l & ok_f, **wired)


def _candidate_rows(rec: dict) -> dict:
    """:func:`dan_jax.judge.lookahead_rows`' records (arms, steps, K candidates, ...) as flat
    rows: each candidate ``l`` with its step's reading ``f`` beside it, its label ``p``,
    and its step's ``ok``."""
    shape = rec["l"].shape  # (A, S, K, m)
    beside = {k: np.broadcast_to(rec[k][:, :, None, :], shape).reshape(-1, shape[-1]) for k in ("f", "w") if k in rec}
    return {
        "l": rec["l"].reshape(-1, shape[-1]),
        "p": rec["p"].reshape(-1),
        **beside,
        "ok": np.broadcast_to(rec["ok"][:, :, None], shape[:3]).reshape(-1),
    }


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
