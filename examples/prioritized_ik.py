"""Prioritized IK that avoids postures the DAN predicts dangerous (paper Sec. III-E, Fig. IK).

Every arm gets a DAN that has learned danger online (``--dan DIR``: the networks
saved by ``online_learning.py``; else a short online-learning run here, with the
IK experiment's ``f_thre = 150 N``; ``--fleet-prior`` [ours]: one DAN trained on the geometric
model and another population's labelled motion, recorded first, never updated; ``--posture-prior``
[ours]: one DAN trained on the geometric model and another population's *executed reaching
postures*, the questions the IK asks, recorded first, never updated). Then, for ``--targets`` random reachable
targets per arm (``x_ref = FK(theta)`` of random joint angles within the
geometric model's limits, random start postures), :func:`dan_jax.ik.solve_avoiding`
runs with two level-2 variants:

* ``posture`` (the paper): a posture predicted dangerous (``p_pred > 0.1``) becomes
  an avoidance posture (``|theta - theta_a| > d``, one level below the target) and
  the target is solved again;
* ``gradient`` [ours]: level 2 also bounds the DAN's danger itself, linearised
  through ``theta -> l -> logit p``;
* ``posture_restarts`` [ours]: the paper's loop, but each re-solve starts from a new
  random posture (``solve_avoiding(..., retry_starts=...)``), so it can reach another
  branch of the target's solutions (the same compiled solver as ``posture``).

* ``executed`` [ours]: the paper's avoidance postures, but a posture is stored when
  it was dangerous *when executed* (no DAN): solve, execute, and while danger
  happened re-solve away from every executed-dangerous posture, at most
  ``--exec-resolves`` times. It measures the posture mechanism with a perfect
  danger judge, and is what a real robot can do by trying a posture;
  ``executed_restarts`` re-solves from a new random start each time.

``--no-restarts`` skips the two restart variants.

``--multistart K`` [ours]: plain IK from ``theta0`` and ``K`` random starts solved at once
(:func:`dan_jax.ik.solve_multistart`, vmapped over the starts), keeping the reaching
posture of lowest predicted danger: no re-solve, the DAN only chooses. Its random starts
are the safe-posture search's (below), so with ``--search-starts K`` too the search's IK
candidates are the same postures judged by execution instead of by the DAN.

With ``--exec-resolves R`` too, ``multistart_executed`` [ours] executes those candidates
in order of predicted danger (:attr:`dan_jax.ik.MultiStartInfo.order`) until one is safe,
at most ``R`` of them: the DAN ranks, execution decides, as ``executed_restarts`` does;
``multistart_avoiding`` [ours] tries next the best-ranked candidate farther than ``--d``
from every posture found dangerous so far (the paper's avoidance postures, applied to the
choice among the candidates); ``--avoid-grid RAD ...`` [ours] repeats it at other
distances (``multistart_avoiding_d<RAD>`` in the metrics), a sensitivity study of ``d``;
``--avoid-grid-mm MM ...`` [ours] measures that distance between the postures' muscle
lengths instead (``multistart_avoiding_l<MM>mm``); ``--relearn`` [ours] re-trains each
arm's DAN before every try on the postures executed on that arm so far and re-ranks the
untried candidates with it (``multistart_relearning``); ``--tension-judge`` [ours] ranks
them by the judge's ``p`` plus each candidate's peak hold tension predicted from what the
arm's tension sensors read on the postures executed so far (``multistart_tension``).

``--search-starts K`` [ours] puts them in perspective: for every target it
executes the joint angles the target was made from and plain IK from ``K`` random
starts, and reports how many dangerous first solutions have *some* safe posture
reaching the target, and each variant's made-safe fraction among those.

``--target-slack S`` [ours] lets every variant reach within ``S`` [m] of the target
(``IKParams(level1="box")``) instead of exactly, so level 2 may use that freedom; on an
arm whose hand lies on the forearm axis an exact 3-D target fixes the elbow flexion.

Each posture is checked by *executing* it: from the arm's rest state the command
moves linearly in muscle length to ``l = g(theta, f_target)`` over ``--ramp``
seconds and holds it until ``--hold`` seconds, through the randomized arm's plant
and the safety mechanism (``f_thre``); danger happened when the safety mechanism
relaxed some muscle (``dl > 0``, the paper's label) during the hold.

The baseline "first solution" is plain prioritized IK without avoidance (the
``posture`` variant's first solve: no avoidance postures yet), the same for both
variants. Among first solutions that are dangerous when executed, we report the
fraction whose final posture is safe when executed, the re-solves used, the
end-effector error of the final posture and the predicted danger.

    python examples/prioritized_ik.py --dan out/online_learning/dan      # CPU: a few minutes
    python examples/prioritized_ik.py --arms 64 --targets 64 --seconds 300   # GPU
    python examples/prioritized_ik.py --fleet-prior --prior-arms 64 --prior-seconds 60 \
        --no-gradient --search-starts 8 --multistart 8    # [ours] the frozen prior ranks, execution decides
    python examples/prioritized_ik.py --posture-prior --no-gradient --search-starts 8 --multistart 8  # [ours]

Writes ``OUT/metrics.json`` and ``OUT/ik.png`` (the paper's case: p / p_pred
timeline of the first and the re-solved posture, executed, and the two postures).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import (
    CommandParams,
    OnlineParams,
    SafetyParams,
    checkpoint,
    cli,
    experiments,
    ik,
    labels,
    network,
    online,
    pretrain,
    safety,
)
from dan_jax.loop import LoopConfig, LoopParams
from sims import scripts as common

# --------------------------------------------------------------------------- DAN per arm


def get_dan(args, arm, models, axes, safety_params, saved):
    """Per-arm DAN variables (leading arm axis) and where they came from."""
    m = arm.geometric.n_muscles
    if saved is not None:
        step, v = common.restore_dans(args, network.init(jax.random.key(0), m), saved)
        return v, {"source": str(args.dan), "step": step, "used_arms": args.arms, **checkpoint.metadata(args.dan, step)}
    params = LoopParams(safety=safety_params, online=OnlineParams(), commands=CommandParams())
    if args.fleet_prior:  # [ours] one frozen DAN from another population's labelled motion, never updated
        v, facts = common.fleet_prior(args, arm, params, args.chunk)
        return common.broadcast(v, args.arms), {"source": "the fleet prior, frozen", **facts}
    variables, t_pre = common.initial_dan(arm, args.seed, noise_std=args.pretrain_noise)
    print(f"initial training: {t_pre:.1f} s")
    variables = common.broadcast(variables, args.arms)
    learn_fn = common.learn_rollout(arm, LoopConfig(learn=True), axes, args)
    state = common.init_states(arm, variables, models, axes, params, args.seed + 1, args.arms)
    dt = arm.plant.dt
    n = max(args.chunk, int(round(args.seconds / dt)) // args.chunk * args.chunk)  # whole chunks
    t0 = time.perf_counter()
    _, snaps, tally, _ = experiments.learn(
        learn_fn, state, models, params, n * dt, [n * dt], dt, args.chunk, progress=not args.no_progress
    )
    t_learn = time.perf_counter() - t0
    summary = experiments.summarize(tally, n * dt)
    print(
        f"online learning {n * dt:.0f} s x {args.arms} arms: {t_learn:.1f} s wall, "
        f"danger fraction {summary['danger_fraction']['mean']:.3f}"
    )
    v = jax.tree.map(jnp.asarray, snaps[n * dt])
    return v, {
        "source": "learned here",
        "seconds": n * dt,
        "pretrain_s": t_pre,
        "learn_wall_s": t_learn,
        "danger_fraction": summary["danger_fraction"],
    }


def posture_prior(args, arm, solver, executor, f_target, lengths_mm):
    """[ours] A judge of postures: one frozen DAN fitted on other arms' executed reaching postures.

    The motion prior (``--fleet-prior``) learns from random motion; the IK asks about
    postures held still. So the rows here are what the IK asks: on ``--prior-arms`` arms
    of another population (the fleet prior's seed offset, never the arms tested),
    ``--targets`` random reachable targets each, plain IK from ``theta0`` and
    ``--multistart`` random starts (``solver``: the candidates the tries choose among),
    every reaching candidate executed as the tested postures are (``executor``) and
    labelled 1 if the safety mechanism relaxed during the hold. Then
    :func:`dan_jax.pretrain.fleet_prior` on their muscle lengths at ``f_target`` [mm]
    (``lengths_mm``) with the geometric model's samples. With as many prior arms as arms
    tested, the solver and executor compiled here are the ones the test reuses.
    Returns ``(variables (args.arms, ...), facts)``. Impure (runs, prints).
    """
    n = args.prior_arms or args.arms
    other = argparse.Namespace(**{**vars(args), "arms": n, "seed": args.seed + common.PRIOR_SEED_OFFSET})
    other.__dict__.pop("population", None)
    t0 = time.perf_counter()
    _, models, _ = common.make_arms(other, max_batch=3 * n * args.targets)
    geo = arm.geometric
    lo, hi = jnp.asarray(geo.joint_lower), jnp.asarray(geo.joint_upper)
    k_goal, k_start, k_exec = run_keys(other.seed)
    shape = (n, args.targets, geo.n_joints)
    x_ref = jax.jit(jax.vmap(jax.vmap(geo.forward_kinematics)))(lo + jax.random.uniform(k_goal, shape) * (hi - lo))
    starts = search_starts(k_start, 1 + args.multistart, lo, hi, shape)
    v0 = common.broadcast(network.init(jax.random.key(other.seed), geo.n_muscles), n)  # its p is not used
    _, info = solver(v0, starts, x_ref)
    keys = jax.random.split(k_exec, n * args.targets).reshape(n, args.targets)
    usable, danger, _ = posture_rows(executor, models, v0, np.asarray(info.thetas), np.asarray(info.ik_status), keys)
    th = np.asarray(info.thetas)[usable]
    l, p = np.asarray(lengths_mm(jnp.asarray(th))), danger[usable].astype(np.float32)
    v, loss = jax.jit(lambda k: pretrain.fleet_prior(k, geo, l, p))(jax.random.key(other.seed + 1000))
    jax.block_until_ready(v)
    facts = {
        "source": "the posture prior, frozen",
        "prior_input": "length",
        "prior_arms": n,
        "prior_targets": args.targets,
        "prior_candidates": 1 + args.multistart,
        "prior_seed": other.seed,
        "prior_rows": int(usable.sum()),
        "prior_danger_fraction": float(p.mean()) if p.size else None,
        "prior_loss_last": float(loss[-1]),
        "prior_wall_s": time.perf_counter() - t0,
    }
    print(
        f"posture prior: {n} other arms x {args.targets} targets x {1 + args.multistart} candidates, "
        f"{facts['prior_rows']} rows ({facts['prior_danger_fraction']:.3f} dangerous), {facts['prior_wall_s']:.0f} s"
    )
    return common.broadcast(v, args.arms), facts


def run_keys(seed: int):
    """``(k_goal, k_start, k_exec)``: the keys of a run of ``--seed seed`` for its targets, starts and executions."""
    return jax.random.split(jax.random.key(seed + 7), 3)


def execution_keys(k_exec, A: int, T: int) -> dict:
    """(A, T) noise keys per group of executed postures, fixed by name so that adding a variant
    leaves the others' draws unchanged; ``"first"`` also executes every multistart candidate."""
    k3 = jax.random.split(k_exec, A * 3 * T).reshape(A, 3, T)
    return {
        "first": k3[:, 0],
        "posture": k3[:, 1],
        "gradient": k3[:, 2],
        "posture_restarts": jax.random.split(jax.random.fold_in(k_exec, 3), A * T).reshape(A, T),
    }


def posture_rows(executor, models, variables, thetas, ik_status, keys):
    """``(usable, danger, hold_tension)``: every candidate ``thetas`` (A, T, K, n) [rad]
    executed with its pair's key; usable (A, T, K) = it reaches the target and its
    execution stayed finite, danger (A, T, K) = the safety mechanism relaxed during the
    hold, hold_tension (A, T, K, m) = each muscle's peak tension during the hold [N]."""
    reached = ik_status != ik.Status.LEVEL1_INFEASIBLE
    ex = [executor(models, variables, jnp.asarray(thetas[:, :, k]), keys) for k in range(thetas.shape[2])]
    danger = np.stack([np.asarray(e["danger_hold"]) for e in ex], -1)
    finite = np.stack([np.asarray(e["finite"]) for e in ex], -1)
    tension = np.stack([np.asarray(e["hold_tension"]) for e in ex], 2)
    return reached & finite, danger, tension


# --------------------------------------------------------------------------- IK and execution


def make_solver(geo, f_target, ikp: ik.IKParams):
    """``jit(vmap_arms(vmap_targets(solve_avoiding)))`` for one level-2 variant.

    Called as ``solver(variables, theta0, x_ref, known, mask, retry)`` with per-pair
    known-dangerous postures ``(A, T, K0, n)`` / ``(A, T, K0)`` (``K0 = 0`` for none)
    and re-solve starts ``(A, T, max_tries - 1, n)`` (``theta0`` repeated: the paper).
    """

    def one(v, theta0, x_ref, known, mask, retry):
        danger = lambda l: network.predict(v, l)  # noqa: E731
        logit = (lambda l: network.logit(v, l)) if ikp.level2 == "gradient" else None  # noqa: E731
        return ik.solve_avoiding(
            theta0,
            x_ref,
            geo,
            danger,
            f_target,
            ikp,
            logit_fn=logit,
            known_avoid=known,
            known_mask=mask,
            retry_starts=retry,
        )

    return jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0, 0, 0, 0))))


def make_multistart(geo, f_target, ikp: ik.IKParams):
    """``jit(vmap_arms(vmap_targets(solve_multistart)))``: ``(variables, starts (A, T, K, n), x_ref)``."""

    def one(v, starts, x_ref):
        return ik.solve_multistart(starts, x_ref, geo, lambda l: network.predict(v, l), f_target, ikp)

    return jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0))))


def search_starts(key, k: int, lo, hi, shape) -> jax.Array:
    """(A, T, k, n) random start postures within the limits; start ``s`` from ``fold_in(key, s)``."""
    u = jax.vmap(lambda s: jax.random.uniform(jax.random.fold_in(key, s), shape))(jnp.arange(k))
    return jnp.moveaxis(lo + u * (hi - lo), 0, 2)


def ranked_tries(
    executor,
    models,
    variables,
    info,
    keys,
    dangerous,
    rounds: int,
    avoid: float | None = None,
    embed=None,
    rule: str = "judge",
    seed: int = 0,
    label: str = "ranked tries",
    relearn=None,
    danger_weight: float = 0.0,
    tension=None,
) -> dict:
    """[ours] Try the multistart candidates in the judge's order, checking each by executing it.

    For every pair whose first solution was dangerous when executed (``dangerous``),
    the reaching candidates other than row 0 (plain IK from ``theta0``: the first
    solution itself) are executed in ``info.order`` (least predicted danger first)
    until one is safe, at most ``rounds`` of them: the DAN ranks, execution decides,
    as a robot can do by trying a posture. Each execution uses the pair's key of the
    first one (``keys``), so a posture gets the label the safe-posture search gives it.
    ``avoid`` [rad]: the next try is the best-ranked untried candidate farther than
    ``avoid`` (Euclidean, joint space) from every posture that was dangerous when
    executed, the first solution included (the paper's avoidance postures, ``d``,
    applied to the choice among candidates); the best-ranked untried one if none is.
    ``embed`` [ours]: ``(..., n) joint angles -> (..., q)`` features in which that
    distance is measured instead (e.g. the muscle lengths [mm] of the postures).
    ``rule`` [ours]: ``"judge"`` (``info.order``); the judge-free baselines ``"random"``
    (each pair's candidates in a random order, ``seed``) and ``"farthest"`` (the untried
    candidate farthest from every posture found dangerous so far, the first solution
    included). ``danger_weight`` [ours, rad per unit of ``p``]: with ``"farthest"``, the
    next try maximises that distance minus ``danger_weight * p`` (``p``: ``info.p_all``,
    the judge's predicted danger of each candidate, or ``relearn``'s), a trade between
    diversity and the judge; 0 is the judge-free rule. ``label``: the name its progress
    lines print.
    ``relearn`` [ours]: ``(theta (A, T, R, n), danger (A, T, R), mask (A, T, R)) -> p (A, T, K)``,
    called before every try with every posture executed so far on each arm (the first
    solutions of all its pairs, then its tries; ``mask`` marks the executed ones) and
    returning each candidate's predicted danger (``info.thetas``' rows): the next try is
    the untried candidate of least ``p`` (with ``avoid``, among the far ones first), so
    the judge learns from the arm's own executions between tries. ``tension`` [ours]
    (A, T, m) [N]: each muscle's peak hold tension of the first solutions; given, relearn
    is called with a fourth argument, ``tension (A, T, R, m)`` [N], those and the tries'
    (the executor's ``hold_tension``): what the arm's tension sensors read
    (:func:`make_tension_judge`). Impure driver (a host loop over compiled calls).
    """
    if rule not in ("judge", "random", "farthest"):
        raise ValueError(f"rule must be 'judge', 'random' or 'farthest', got {rule!r}")
    if relearn is not None and not (rule == "judge" or (rule == "farthest" and danger_weight)):
        raise ValueError(
            f"relearn re-ranks by the judge: rule 'judge', or 'farthest' with danger_weight > 0; got {rule!r}"
        )
    if not (np.isfinite(danger_weight) and danger_weight >= 0):
        raise ValueError(f"danger_weight must be a finite number >= 0 [rad], got {danger_weight!r}")
    if danger_weight and rule != "farthest":
        raise ValueError(f"danger_weight trades the judge against distance: it needs rule='farthest', got {rule!r}")
    order, reached = np.asarray(info.order), np.asarray(info.ik_status) != ik.Status.LEVEL1_INFEASIBLE
    if rule == "random":
        order = np.random.default_rng(seed).permuted(order, axis=-1)
    usable = (order != 0) & np.take_along_axis(reached, order, -1)
    pos = np.argsort(~usable, axis=-1, kind="stable")  # usable rows first, in the judge's order
    rows, valid = np.take_along_axis(order, pos, -1), np.take_along_axis(usable, pos, -1)
    thetas = np.asarray(info.thetas)
    ranked = np.take_along_axis(thetas, rows[..., None], 2)  # (A, T, K, n) in the order tried
    pending = dangerous.copy()
    theta = thetas[:, :, 0].copy()  # row 0: the first solution
    ee = np.asarray(info.ee_all)[..., 0].copy()
    ee_ranked = np.take_along_axis(np.asarray(info.ee_all), rows, -1)
    safe, tries = np.zeros(dangerous.shape, bool), np.zeros(dangerous.shape, np.int32)
    untried = valid.copy()
    thetas_f = thetas if embed is None else np.asarray(embed(thetas))  # embedded once, every candidate
    ranked_f = np.take_along_axis(thetas_f, rows[..., None], 2)
    # each candidate's distance to the nearest posture executed dangerous so far [rad, or embed's unit]
    near = np.linalg.norm(ranked_f - thetas_f[:, :, :1], axis=-1)
    # every posture executed on each arm so far: the first solutions of all its pairs, then its tries
    seen_th, seen_d, seen_m = [thetas[:, :, 0]], [dangerous.copy()], [np.ones(dangerous.shape, bool)]
    seen_t = None if tension is None else [np.asarray(tension, np.float32)]
    if seen_t is not None and seen_t[0].shape[:2] != dangerous.shape:
        raise ValueError(f"tension must be ({dangerous.shape[0]}, {dangerous.shape[1]}, m) [N], got {seen_t[0].shape}")
    p_judge = np.asarray(info.p_all) if danger_weight else None  # the candidates' danger, unless relearn re-judges
    for r in range(min(rounds, rows.shape[-1])):
        go = pending & untried.any(-1)
        if not go.any():
            break
        rank = np.broadcast_to(np.arange(rows.shape[-1], dtype=np.float32), untried.shape)  # the judge's order
        p = p_judge
        if relearn is not None:  # the danger each candidate is predicted now
            seen = (np.stack(seen_th, 2), np.stack(seen_d, 2), np.stack(seen_m, 2))
            p = np.asarray(relearn(*seen) if seen_t is None else relearn(*seen, np.stack(seen_t, 2)))
            rank = np.take_along_axis(p, rows, -1)
        score = np.where(untried, rank, np.inf)
        pick = np.argmin(score, -1)  # the best-ranked untried candidate
        if rule == "farthest":
            p_r = (
                np.take_along_axis(np.asarray(ik.avoid.judged(p)), rows, -1) if danger_weight else 0.0
            )  # NaN: dangerous
            trade = near - danger_weight * p_r
            pick = np.argmax(np.where(untried, trade, -np.inf), -1)
        elif avoid is not None:
            far = np.where(near > avoid, score, np.inf)
            pick = np.where(np.isfinite(far).any(-1), np.argmin(far, -1), pick)
        th = np.take_along_axis(ranked, pick[..., None, None], 2)[:, :, 0]
        ex = jax.tree.map(np.asarray, executor(models, variables, jnp.asarray(th), keys))
        ok = go & ~ex["danger_hold"]
        theta = np.where(go[..., None], th, theta)
        ee = np.where(go, np.take_along_axis(ee_ranked, pick[..., None], -1)[..., 0], ee)
        np.put_along_axis(
            untried, pick[..., None], np.take_along_axis(untried, pick[..., None], -1) & ~go[..., None], -1
        )
        failed = go & ~ok
        th_f = np.take_along_axis(ranked_f, pick[..., None, None], 2)
        near = np.where(failed[..., None], np.minimum(near, np.linalg.norm(ranked_f - th_f, axis=-1)), near)
        tries += go
        safe |= ok
        pending &= ~ok
        seen_th.append(th)
        seen_d.append(np.asarray(ex["danger_hold"]))
        seen_m.append(go)
        if seen_t is not None:
            seen_t.append(np.asarray(ex["hold_tension"], np.float32))
        print(f"{label}, try {r + 1}: {int(go.sum())} executed, {int(pending.sum())} still dangerous")
    return {"theta": theta, "ee_error": ee, "safe": safe, "tries": tries, "candidates": valid.sum(-1)}


def make_relearn(variables, lengths, thetas, params: OnlineParams, key):
    """[ours] ``relearn`` for :func:`ranked_tries`: the DAN learns from the arm's own executions.

    Before each try every arm's DAN is trained again from ``variables`` (the judge the
    tries started with) on every posture executed on that arm so far, labelled as it
    executed (1: the safety mechanism relaxed during the hold): the first solutions of
    all its targets, as a robot that tried each target's plain solution first would
    have, then its tries. One :func:`dan_jax.online.update` (the paper's ``epochs`` of
    mini-batch momentum SGD, ``params``) over the newest ``params.n_max`` of those rows;
    then each candidate (``thetas`` (A, T, K, n) [rad], at its muscle lengths
    ``lengths(theta)`` [mm]) is judged by the arm's new DAN. Impure (host packing
    between compiled calls).
    """
    A, T, K, _ = thetas.shape
    l_cand = jnp.asarray(lengths(thetas)).reshape(A, T * K, -1)  # (A, T K, m) [mm]
    keys = jax.random.split(key, A)

    def fit(v, k, buf_l, buf_p, count):
        state = online.init(k, v, params)._replace(buffer_l=buf_l, buffer_p=buf_p, count=count)
        return online.update(k, state, params)[0]

    fit_all = jax.jit(jax.vmap(fit))
    judge_all = jax.jit(jax.vmap(network.predict))

    def relearn(theta, danger, mask):
        l = np.asarray(lengths(theta))  # (A, T, R, m) [mm]
        m = l.shape[-1]
        buf_l = np.zeros((A, params.n_max, m), np.float32)
        buf_p = np.zeros((A, params.n_max), np.float32)
        count = np.zeros((A,), np.int32)
        for a in range(A):  # round-major, so the newest rows come last
            rows = np.swapaxes(mask[a], 0, 1).reshape(-1)
            la = np.swapaxes(l[a], 0, 1).reshape(-1, m)[rows][-params.n_max :]
            pa = np.swapaxes(danger[a], 0, 1).reshape(-1)[rows][-params.n_max :]
            count[a] = len(la)
            buf_l[a, : len(la)], buf_p[a, : len(la)] = la, pa
        v = fit_all(variables, keys, jnp.asarray(buf_l), jnp.asarray(buf_p), jnp.asarray(count))
        return np.asarray(judge_all(v, l_cand)).reshape(A, T, K)

    return relearn


#: joint angles enter the tension model's features as this many mm per rad (about a
#: moment arm), so that one ridge penalty weighs them like the muscle lengths [mm]
TENSION_RAD_MM = 30.0


def make_tension_judge(p, lengths, thetas, f_thre: float, ridge: float = 100.0, weight: float = 3.0):
    """[ours] ``relearn`` for :func:`ranked_tries` (with ``tension``): judge by the tension sensors.

    Before each try, each arm's :func:`dan_jax.ik.tension.fit` (ridge ``ridge``) learns
    every muscle's peak hold tension [N] from the postures executed on it so far (the
    first solutions of all its targets, then its tries), at features ``[l(theta) [mm],
    TENSION_RAD_MM * theta]``; each candidate (``thetas`` (A, T, K, n) [rad]) is
    predicted there, corrected by the residual of its target's nearest executed posture
    (:func:`dan_jax.ik.tension.corrected`). The rank is the judge's ``p`` (A, T, K)
    plus ``weight`` times the predicted peak over ``f_thre`` [N]
    (:func:`dan_jax.ik.tension.score`): the DAN says what is dangerous on arms like
    this one, the tensions what this arm and this target did. Lower is safer; a rank,
    not a probability. Impure (host packing between compiled calls).
    """
    if not (np.isfinite(weight) and weight >= 0 and np.isfinite(ridge) and ridge >= 0 and f_thre > 0):
        raise ValueError(f"weight and ridge must be finite and >= 0, f_thre > 0; got {weight}, {ridge}, {f_thre}")
    A, T, K, n = thetas.shape
    p = np.asarray(p, np.float32)
    if p.shape != (A, T, K):
        raise ValueError(f"p must be ({A}, {T}, {K}), got {p.shape}")

    def features(th):
        return np.concatenate([np.asarray(lengths(th), np.float32), TENSION_RAD_MM * np.asarray(th, np.float32)], -1)

    x_cand = jnp.asarray(features(thetas))  # (A, T, K, q)
    fit_all = jax.jit(jax.vmap(lambda x, t, m: ik.tension.fit(x, t, m, ridge)))
    # per arm (its model), per target (its candidates and its executed postures)
    pair = jax.vmap(ik.tension.corrected, in_axes=(None, 0, 0, 0, 0))
    judge_all = jax.jit(jax.vmap(pair))

    def relearn(theta, danger, mask, tension):
        x = features(theta)  # (A, T, R, q)
        R = x.shape[2]
        model = fit_all(
            jnp.asarray(x.reshape(A, T * R, -1)),
            jnp.asarray(tension.reshape(A, T * R, -1)),
            jnp.asarray(mask.reshape(A, T * R)),
        )
        t_hat = judge_all(model, x_cand, jnp.asarray(x), jnp.asarray(tension), jnp.asarray(mask))
        return p + weight * np.asarray(ik.tension.score(t_hat, f_thre))

    return relearn


def execution_feedback(
    solver,
    executor,
    models,
    variables,
    theta0,
    x_ref,
    keys,
    first,
    ee_first,
    ex_first,
    rounds: int,
    starts=None,
    name: str = "executed",
) -> dict:
    """[ours] The paper's avoidance postures, judged by executing instead of predicting.

    Round 0 is the plain first solution, already executed (``ex_first``). While a
    pair's executed posture was dangerous (the safety mechanism relaxed during the
    hold), it joins that pair's known-dangerous set and the target is solved again
    (one solve, ``|theta - theta_a| > d`` from every posture in the set) and
    executed, at most ``rounds`` times. Pairs that are safe stop moving. Each
    execution uses the pair's key of the first one, so a posture's label does not
    change with the round. ``starts`` (A, T, rounds, n) [ours]: round ``r`` solves
    from ``starts[..., r, :]`` instead of ``theta0``. Impure driver (a host loop over
    compiled calls).
    """
    A, T, n = first.shape
    no_retry = jnp.zeros((A, T, 0, n))
    known = np.full((A, T, rounds, n), np.nan, np.float32)
    mask = np.zeros((A, T, rounds), bool)
    theta, ee = first.copy(), ee_first.copy()
    ex = {f: x.copy() for f, x in ex_first.items()}
    resolves = np.zeros((A, T), np.int32)
    for r in range(rounds):
        dang = ex["danger_hold"]
        if not dang.any():
            break
        known[:, :, r] = np.where(dang[..., None], theta, np.nan)
        mask[:, :, r] = dang
        start = theta0 if starts is None else starts[:, :, r]
        th, info = solver(variables, start, x_ref, jnp.asarray(known), jnp.asarray(mask), no_retry)
        ex_r = jax.tree.map(np.asarray, executor(models, variables, th, keys))
        th, info = np.asarray(th), jax.tree.map(np.asarray, info)
        theta = np.where(dang[..., None], th, theta)
        ee = np.where(dang, info.ee_error, ee)
        for f, x in ex_r.items():
            ex[f] = np.where(dang.reshape(dang.shape + (1,) * (x.ndim - 2)), x, ex[f])
        resolves += dang
        print(
            f"{name} feedback, round {r + 1}: {int(dang.sum())} re-solved, "
            f"{int(ex['danger_hold'].sum())} still dangerous when executed"
        )
    return {"theta": theta, "ee_error": ee, "ex": ex, "n_resolves": resolves}


def safe_posture_search(
    solver, executor, models, variables, x_ref, keys, lo, hi, theta_goal, starts: int, rounds: int, key
) -> dict:
    """[ours] Is there any posture reaching the target that executes safely?

    A reference for methods that only choose the posture (what ``1 + starts``
    candidates find; more candidates may find more): candidates are
    the joint angles the target was made from (``x_ref = FK(theta_goal)``) and plain
    IK (no avoidance) from ``starts`` random start postures; a candidate counts when
    it reaches the target (IK status not ``LEVEL1_INFEASIBLE``) and its execution (the pair's
    key, as for every other posture) is safe. ``solver`` is the one-try solver of the
    executed-feedback variant (known-posture capacity ``rounds``, all empty here),
    so nothing new is compiled. Impure driver (a host loop over compiled calls).
    """
    A, T, n = theta_goal.shape
    known = jnp.full((A, T, rounds, n), jnp.nan, jnp.float32)
    mask = jnp.zeros((A, T, rounds), bool)
    cands = [(np.asarray(theta_goal), np.ones((A, T), bool))]  # x_ref = FK(theta_goal): reached
    all_starts = search_starts(key, starts, lo, hi, (A, T, n))
    for s in range(starts):
        th, info = solver(variables, all_starts[:, :, s], x_ref, known, mask, jnp.zeros((A, T, 0, n)))
        cands.append((np.asarray(th), np.asarray(info.status) != ik.AvoidStatus.LEVEL1_INFEASIBLE))
    reached, safe = [], []
    for th, ok in cands:
        ex = jax.tree.map(np.asarray, executor(models, variables, jnp.asarray(th), keys))
        reached.append(ok)
        safe.append(ok & ~ex["danger_hold"])
    reached, safe = np.stack(reached), np.stack(safe)  # (1 + starts, A, T)
    return {
        "safe_any": safe.any(axis=0),
        "ik_safe_any": safe[1:].any(axis=0),  # among the plain-IK candidates only
        "goal_safe": safe[0],
        "n_safe": safe.sum(axis=0),
        "n_reached": reached.sum(axis=0),
    }


def make_executor(arm, axes, f_target, safety_params, n_ramp: int, n_steps: int, n_hold_from: int):
    """``jit(vmap_arms(vmap_postures(execute)))``: hold each posture on the actual arm.

    Returns per posture: the label and p_pred timelines (T,), danger during the
    hold and over the whole run, peak tension [N], each muscle's peak tension during
    the hold (m,) [N], and the reached hand position (nominal FK of the measured joint
    angles) [m].
    """
    plant, geo = arm.plant, arm.geometric
    l_rest = jnp.asarray(arm.wire0, jnp.float32)

    def execute(model, v, theta, key):
        l_goal = geo.muscle_length(theta, f_target)
        ps = plant.init(key, model)
        ss = safety.init(geo.n_muscles)

        def body(c, t):
            ps, ss = c
            u = jnp.clip((t + 1.0) / n_ramp, 0.0, 1.0)
            l_cmd = l_rest + u * (l_goal - l_rest)
            sent = safety.command(l_cmd, ss)  # relaxation from the last tension
            ps, meas = plant.step(jax.random.fold_in(key, t), sent, ps, model)
            ss, sinfo = safety.step(ss, meas.tension, safety_params)
            p = labels.safety_active(sinfo, meas)
            rec = (
                p,
                network.predict(v, l_cmd).reshape(()),
                sinfo.tension,
                jnp.asarray(meas.extras.finite, bool),
            )
            return (ps, ss), (rec, meas.theta)

        (_, _), ((p, p_pred, ten_m, finite), thetas) = jax.lax.scan(body, (ps, ss), jnp.arange(n_steps))
        hold = jnp.arange(n_steps) >= n_hold_from
        ten = jnp.max(ten_m, axis=-1)
        return dict(
            label=p,
            p_pred=p_pred,
            danger_hold=jnp.any((p > 0.5) & hold),
            danger_any=jnp.any(p > 0.5),
            peak_tension=jnp.max(ten),
            # each muscle's peak during the hold [N]: what a robot's tension sensors saw (m,)
            hold_tension=jnp.max(jnp.where(hold[:, None], ten_m, -jnp.inf), axis=0),
            finite=jnp.all(finite),
            hand=geo.forward_kinematics(thetas[-1]),
            theta_end=thetas[-1],
        )

    inner = jax.vmap(execute, in_axes=(None, None, 0, 0))
    return jax.jit(jax.vmap(inner, in_axes=(axes, 0, 0, 0)))


# --------------------------------------------------------------------------- metrics


def variant_metrics(info, ex_first, ex_final, p_thre: float, max_tries: int) -> dict:
    """Metrics of one variant over (arm, target) pairs (NumPy inputs)."""
    dang_first = ex_first["danger_hold"]
    dang_final = ex_final["danger_hold"]
    nres = info.n_resolves
    ee = info.ee_error
    p_first = info.p_history[..., 0]
    pred_first = p_first > p_thre
    D = dang_first
    nD = int(D.sum())

    def mean(x, mask):
        return float(np.mean(x[mask])) if mask.any() else None

    def mx(x, mask):
        return float(np.max(x[mask])) if mask.any() else None

    safe_final = ~dang_final
    status = {s.name: int((info.status == s.value).sum()) for s in ik.AvoidStatus}
    return {
        "pairs": int(D.size),
        "dangerous_first": nD,
        "dangerous_first_fraction": float(D.mean()),
        "made_safe_fraction": mean(safe_final, D),
        "made_safe_within_3": mean(safe_final & (nres <= 3), D),
        "resolves_mean": mean(nres, D),
        "resolves_within_3_fraction": mean(nres <= 3, D),
        "resolves_max": int(nres[D].max()) if nD else None,
        "ee_error_mean_m": mean(ee, D),
        "ee_error_max_m": mx(ee, D),
        "ee_error_within_1cm_fraction": mean(ee <= 0.01, D),
        "p_pred_first_mean": mean(p_first, D),
        "p_pred_final_mean": mean(info.p_pred, D),
        "predicted_safe_final_fraction": mean(info.p_pred <= p_thre, D),
        "executed_danger_any_final_fraction": mean(ex_final["danger_any"], D),
        # The avoidance loop can only act on what the DAN flags: split the dangerous first
        # solutions into those it predicted (p_pred > p_thre) and those it missed.
        "caught": {
            "dangerous_first_predicted": int((D & pred_first).sum()),
            "made_safe_fraction": mean(safe_final, D & pred_first),
            "made_safe_within_3": mean(safe_final & (nres <= 3), D & pred_first),
            "missed_made_safe_fraction": mean(safe_final, D & ~pred_first),
        },
        "all_pairs": {
            "executed_dangerous_final_fraction": float(dang_final.mean()),
            "newly_dangerous": int((~dang_first & dang_final).sum()),
            "predicted_dangerous_first": int(pred_first.sum()),
            "resolves_mean": float(nres.mean()),
            "ee_error_mean_m": float(ee.mean()),
            "ee_error_max_m": float(ee.max()),
            "ee_error_p95_m": float(np.percentile(ee, 95)),
            "p_pred_first_mean": float(p_first.mean()),
            "p_pred_final_mean": float(info.p_pred.mean()),
            "status": status,
            "executed_hand_error_mean_m": None,  # filled by the caller
            "max_tries": max_tries,
        },
    }


def prediction_quality(p_first, dang_first, p_thre) -> dict:
    pred = p_first > p_thre
    tp, fp = int((pred & dang_first).sum()), int((pred & ~dang_first).sum())
    fn, tn = int((~pred & dang_first).sum()), int((~pred & ~dang_first).sum())
    return {"tp": tp, "fp": fp, "fn": fn, "tn": tn, "agreement": (tp + tn) / max(tp + fp + fn + tn, 1)}


def pick_paper_case(info, dang_first, dang_final, p_thre):
    """(arm, target, tier): highest first p_pred among the best tier of cases."""
    p_first = info.p_history[..., 0]
    pred = p_first > p_thre
    tiers = [
        (
            "predicted+executed dangerous first, re-solved safe (predicted and executed)",
            pred & dang_first & ~dang_final & (info.p_pred <= p_thre) & (info.n_resolves >= 1),
        ),
        ("predicted+executed dangerous first, re-solved", pred & dang_first & (info.n_resolves >= 1)),
        ("predicted dangerous first, re-solved", pred & (info.n_resolves >= 1)),
        ("highest first p_pred (no predicted-dangerous first solution)", np.ones_like(pred)),
    ]
    for name, mask in tiers:
        if mask.any():
            score = np.where(mask, p_first, -np.inf)
            a, t = np.unravel_index(np.argmax(score), score.shape)
            return int(a), int(t), name
    raise AssertionError


# --------------------------------------------------------------------------- main


def build_parser():
    p = common.parser(__doc__.splitlines()[0], arms=4, seconds=60.0)
    common.add_dan_args(p)
    common.add_prior_args(p)
    p.add_argument("--targets", type=cli.count(1, 10**5), default=16, help="random reachable targets per arm")
    p.add_argument(
        "--f-thre", type=cli.positive(1e5), default=150.0, help="safety threshold [N] (the paper's IK experiment: 150)"
    )
    p.add_argument(
        "--f-target", type=cli.nonnegative(1e5), default=20.0, help="target tension of the joint -> muscle mapping [N]"
    )
    p.add_argument("--max-tries", type=cli.count(1, 1000), default=6, help="solves per target (1 + re-solves)")
    p.add_argument("--ramp", type=cli.positive(3600.0), default=0.5, help="execution: linear move in muscle length [s]")
    p.add_argument("--hold", type=cli.positive(3600.0), default=1.5, help="execution: total time incl. the ramp [s]")
    p.add_argument(
        "--exec-resolves",
        type=cli.count(0, 1000),
        default=3,
        help="[ours] executed-feedback variant: re-solves after executed danger (0: skip it)",
    )
    p.add_argument(
        "--d", type=cli.nonnegative(10.0), default=0.2, help="distance kept from avoidance postures [rad] (paper: 0.2)"
    )
    p.add_argument(
        "--target-slack",
        type=cli.nonnegative(10.0),
        default=0.0,
        help="[m] reach within this distance of the target (IKParams level1='box') so level 2 can use it; "
        "0: exact, the paper [ours]",
    )
    p.add_argument("--no-gradient", action="store_true", help="skip the gradient level-2 variant [ours]")
    p.add_argument(
        "--no-restarts",
        action="store_true",
        help="skip the restart variants [ours] (re-solves from random starts: posture_restarts, executed_restarts)",
    )
    p.add_argument(
        "--search-starts",
        type=cli.count(0, 10**4),
        default=0,
        help="[ours] also search for any safe posture reaching each target: the target's own joint "
        "angles and plain IK from this many random starts, each executed (an upper bound for "
        "posture-choosing methods; 0: skip)",
    )
    p.add_argument(
        "--multistart",
        type=cli.count(0, 10**4),
        default=0,
        help="[ours] also solve plain IK from theta0 and this many random starts at once and keep the reaching "
        "posture of lowest predicted danger (0: skip)",
    )
    p.add_argument(
        "--avoid-grid",
        type=cli.nonnegative(10.0),
        nargs="+",
        default=None,
        metavar="RAD",
        help="[ours] with --multistart and --exec-resolves: also run multistart_avoiding at each of these distances "
        "[rad] (a sensitivity study of its d; each as metrics' multistart_avoiding_d<RAD>)",
    )
    p.add_argument(
        "--avoid-grid-mm",
        type=cli.nonnegative(1000.0),
        nargs="+",
        default=None,
        metavar="MM",
        help="[ours] like --avoid-grid, with the distance measured between the postures' muscle lengths [mm] "
        "(each as metrics' multistart_avoiding_l<MM>mm)",
    )
    p.add_argument(
        "--rank-baselines",
        action="store_true",
        help="[ours] with --multistart and --exec-resolves: also try the candidates without a judge, in a random "
        "order (multistart_random) and farthest-first from the postures found dangerous (multistart_farthest)",
    )
    p.add_argument(
        "--relearn",
        action="store_true",
        help="[ours] with --multistart and --exec-resolves: also run multistart_relearning, multistart_avoiding "
        "with each arm's DAN trained before every try on the postures executed on it so far (make_relearn)",
    )
    p.add_argument(
        "--tension-judge",
        action="store_true",
        help="[ours] with --multistart and --exec-resolves: also run multistart_tension, multistart_avoiding "
        "ranked by the judge's p plus the tensions each arm's tension sensors read on the postures executed on "
        "it so far (make_tension_judge)",
    )
    p.add_argument(
        "--relearn-epochs",
        type=cli.count(1, 1000),
        default=OnlineParams().epochs,
        help="[ours] epochs of the --relearn update (the paper's online update: 3)",
    )
    p.add_argument(
        "--save-candidates",
        action="store_true",
        help="[ours] with --multistart: execute every multistart candidate and write OUT/candidates.npz, each "
        "with its predicted danger and executed label, for orders of the tries replayed offline "
        "(benchmarks/tools/ik_rankings.py)",
    )
    p.add_argument(
        "--posture-prior",
        action="store_true",
        help="[ours] the judge: one frozen DAN fitted on the geometric model and on another population's executed "
        "reaching postures (--prior-arms arms x --targets targets x the 1 + --multistart candidates), recorded first",
    )
    p.add_argument("--render", action="store_true", help="also render the two postures offscreen (MuJoCo)")
    return p


def parse_args(argv=None):
    """Flags checked, the --dan population adopted and durations fitted, before anything is built."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.ramp > args.hold:
        p.error(f"--ramp {args.ramp:g} s must be <= --hold {args.hold:g} s (the hold includes the ramp)")
    if args.dan is not None and args.fleet_prior:
        p.error("--dan brings learned DANs: not with --fleet-prior (the frozen prior judges)")
    if args.posture_prior and (args.dan is not None or args.fleet_prior):
        p.error("--posture-prior is the judge: not with --dan or --fleet-prior (one judge per run)")
    if args.posture_prior and args.multistart == 0:
        p.error("--posture-prior records the multistart candidates of other arms: it needs --multistart K > 0")
    # flags that add variants of the ranked multistart tries
    for flag, given in (
        ("--avoid-grid", args.avoid_grid is not None),
        ("--avoid-grid-mm", args.avoid_grid_mm is not None),
        ("--rank-baselines", args.rank_baselines),
        ("--relearn", args.relearn),
        ("--tension-judge", args.tension_judge),
    ):
        if given and (args.multistart == 0 or args.exec_resolves == 0):
            p.error(f"{flag} varies the ranked multistart tries: it needs --multistart K > 0 and --exec-resolves R > 0")
    if args.save_candidates and args.multistart == 0:
        p.error("--save-candidates writes the multistart candidates: it needs --multistart K > 0")
    args.saved = common.adopt(p, args)  # the DANs belong to the arms they learned on
    if args.saved is None:
        common.fit_durations(p, args, snapshot_fractions=(1.0,))
    elif args.chunk is None:
        args.chunk = common.DEFAULT_CHUNK
    common.auto_scale(p, args, argv, {"f_thre": "tension"})
    return args


def main(argv=None):
    args = parse_args(argv)
    saved = args.saved
    out = common.out_dir(args, "prioritized_ik")
    facts = common.device_facts()
    print(f"device {facts['device']}, {args.arms} arms x {args.targets} targets, f_thre {args.f_thre:g} N")

    arm, models, axes = common.make_arms(args, max_batch=3 * args.arms * args.targets)  # postures executed at once
    facts["physics"] = arm.impl
    geo = arm.geometric
    dt = arm.plant.dt
    sp = SafetyParams(f_thre=args.f_thre, f_fault=max(400.0, 2 * args.f_thre))
    f_t = jnp.full((geo.n_muscles,), args.f_target, jnp.float32)
    level1 = {"level1": "box", "target_slack": args.target_slack} if args.target_slack > 0 else {}
    n_steps = int(round(args.hold / dt))
    n_ramp = max(1, int(round(args.ramp / dt)))
    # built once: the posture prior's recording compiles them for the test's shapes
    executor = make_executor(arm, axes, f_t, sp, n_ramp, n_steps, n_ramp)
    ms_solver = make_multistart(geo, f_t, ik.IKParams(d=args.d, **level1))
    # (..., n) [rad] -> (..., m) [mm]: the postures' muscle lengths at f_target
    lengths_mm = jax.jit(jnp.vectorize(lambda th: geo.muscle_length(th, f_t), signature="(n)->(m)"))
    timing = {}
    t0 = time.perf_counter()
    if args.posture_prior:
        variables, dan_info = posture_prior(args, arm, ms_solver, executor, f_t, lengths_mm)
    else:
        variables, dan_info = get_dan(args, arm, models, axes, sp, saved)
    timing["dan_s"] = time.perf_counter() - t0

    # Random reachable targets and random starts (the search for the paper's case too).
    A, T, n = args.arms, args.targets, geo.n_joints
    lo, hi = jnp.asarray(geo.joint_lower), jnp.asarray(geo.joint_upper)
    k_goal, k_start, k_exec = run_keys(args.seed)
    theta_goal = lo + jax.random.uniform(k_goal, (A, T, n)) * (hi - lo)
    theta0 = lo + jax.random.uniform(k_start, (A, T, n)) * (hi - lo)
    x_ref = jax.jit(jax.vmap(jax.vmap(geo.forward_kinematics)))(theta_goal)

    variants = (
        ["posture"] + ([] if args.no_gradient else ["gradient"]) + ([] if args.no_restarts else ["posture_restarts"])
    )
    K = args.max_tries
    same_start = jnp.broadcast_to(theta0[:, :, None], (A, T, K - 1, n))  # the paper: re-solve from theta0
    random_starts = lambda key, k: lo + jax.random.uniform(key, (A, T, k, n)) * (hi - lo)  # noqa: E731
    retry = {v: same_start for v in variants}
    retry["posture_restarts"] = random_starts(jax.random.fold_in(k_start, 2), K - 1)
    solvers, infos = {}, {}
    for variant in variants:
        level2 = "posture" if variant == "posture_restarts" else variant
        if level2 not in solvers:  # posture_restarts reuses the posture solver: only its inputs differ
            solvers[level2] = make_solver(geo, f_t, ik.IKParams(level2=level2, max_tries=K, d=args.d, **level1))
        t0 = time.perf_counter()
        _, info = solvers[level2](
            variables, theta0, x_ref, jnp.zeros((A, T, 0, n)), jnp.zeros((A, T, 0), bool), retry[variant]
        )
        info = jax.tree.map(np.asarray, jax.block_until_ready(info))
        timing[f"solve_{variant}_s"] = time.perf_counter() - t0  # incl. compile
        infos[variant] = info
        print(
            f"{variant:9s}: solve {timing[f'solve_{variant}_s']:.1f} s (incl. compile), "
            f"first p_pred > 0.1: {(info.p_history[..., 0] > 0.1).mean():.2f}, "
            f"re-solves mean {info.n_resolves.mean():.2f}, ee max {info.ee_error.max() * 1e3:.2f} mm"
        )

    # Execute: plain first solution, every variant's final posture.
    first = infos["posture"].thetas[:, :, 0]
    final = {v: infos[v].thetas[np.arange(A)[:, None], np.arange(T)[None, :], infos[v].chosen] for v in infos}
    keys = execution_keys(k_exec, A, T)
    t0 = time.perf_counter()
    # T postures per arm per call: the one shape every later stage executes, so one compile.
    groups = {"first": first, **final}
    ex_all = {
        g: jax.tree.map(np.asarray, executor(models, variables, jnp.asarray(th), keys[g])) for g, th in groups.items()
    }
    timing["execute_s"] = time.perf_counter() - t0
    print(f"execution: {A * len(groups) * T} postures x {n_steps} steps, {timing['execute_s']:.1f} s (incl. compile)")
    ex_first, ex_final = ex_all["first"], {v: ex_all[v] for v in infos}

    metrics = {}
    for v in infos:
        m = variant_metrics(infos[v], ex_first, ex_final[v], 0.1, args.max_tries)
        hand_err = np.linalg.norm(ex_final[v]["hand"] - np.asarray(x_ref), axis=-1)
        m["all_pairs"]["executed_hand_error_mean_m"] = float(hand_err.mean())
        m["all_pairs"]["first_solve_p_pred_mean"] = float(infos[v].p_history[..., 0].mean())
        metrics[v] = m
        print(
            f"{v:9s}: dangerous first {m['dangerous_first']}/{m['pairs']}, made safe {m['made_safe_fraction']}, "
            f"within 3 {m['made_safe_within_3']}, of those predicted {m['caught']['made_safe_fraction']}, "
            f"re-solves {m['resolves_mean']}, ee max {m['ee_error_max_m']}"
        )
    dang_first = ex_first["danger_hold"]
    p_first = infos["posture"].p_history[..., 0]
    metrics["first_solution"] = {
        "executed_dangerous": int(dang_first.sum()),
        "executed_dangerous_per_arm": dang_first.sum(axis=1).tolist(),  # danger is often a property of the arm
        "executed_dangerous_any_phase": int(ex_first["danger_any"].sum()),
        "predicted_dangerous": int((p_first > 0.1).sum()),
        "prediction_vs_execution": prediction_quality(p_first, dang_first, 0.1),
        "peak_tension_mean_N": float(ex_first["peak_tension"].mean()),
        "nonfinite_executions": sum(int((~e["finite"]).sum()) for e in ex_all.values()),
    }

    metrics["config"] = {
        "arms": A,
        "targets": T,
        "seed": args.seed,
        "seconds": args.seconds,
        "f_thre": args.f_thre,
        "f_target": args.f_target,
        "max_tries": args.max_tries,
        "exec_resolves": args.exec_resolves,
        "ramp_s": args.ramp,
        "hold_s": args.hold,
        "danger_label": "safety dl > 0 during the hold (after the ramp)",
        "ik_params": {
            k: getattr(ik.IKParams(d=args.d, **level1), k)
            for k in ("tolerance", "d", "p_threshold", "p_target", "max_step", "iterations", "level1", "target_slack")
        },
        "dan": dan_info,
        "model": args.model or "built-in",
    }
    metrics["timing"] = timing  # the same dict: later stages add to it
    metrics.update(facts)
    # Written after every stage, so a run cut off (a time limit) keeps what it measured.
    metrics["stage"] = "solved and executed"
    common.write_json(out / "metrics.json", metrics)
    fb_params = ik.IKParams(level2="posture", max_tries=1, d=args.d, **level1)
    fb_solver = make_solver(geo, f_t, fb_params)  # one try; compiled at its first call
    fbs = {}  # executed-feedback variants [ours]: name -> result
    fb_runs = [("executed", None)] + (
        []
        if args.no_restarts
        else [("executed_restarts", random_starts(jax.random.fold_in(k_start, 3), args.exec_resolves))]
    )
    for name, starts in fb_runs if args.exec_resolves > 0 else []:
        t0 = time.perf_counter()
        fb = execution_feedback(
            fb_solver,
            executor,
            models,
            variables,
            theta0,
            x_ref,
            keys["first"],
            first,
            infos["posture"].ee_history[..., 0],
            ex_first,
            args.exec_resolves,
            starts,
            name,
        )
        timing[f"{name}_feedback_s"] = time.perf_counter() - t0  # the first incl. compile
        fbs[name] = fb
        D, safe = dang_first, ~fb["ex"]["danger_hold"]
        nres, ee = fb["n_resolves"], fb["ee_error"]
        hand_err = np.linalg.norm(fb["ex"]["hand"] - np.asarray(x_ref), axis=-1)
        sel = lambda x: float(np.mean(x[D])) if D.any() else None  # noqa: E731
        metrics[name] = {
            "what": "[ours] avoidance postures from executed danger (no DAN), <= exec_resolves re-solves"
            + (", each from a new random start" if starts is not None else ", each from theta0"),
            "pairs": int(D.size),
            "dangerous_first": int(D.sum()),
            "made_safe_fraction": sel(safe),
            "made_safe_within_3": sel(safe & (nres <= 3)),
            "resolves_mean": sel(nres),
            "resolves_max": int(nres[D].max()) if D.any() else None,
            "ee_error_mean_m": sel(ee),
            "ee_error_max_m": float(ee[D].max()) if D.any() else None,
            "ee_error_within_1cm_fraction": sel(ee <= 0.01),
            "peak_tension_final_mean_N": sel(fb["ex"]["peak_tension"]),
            "peak_tension_first_mean_N": sel(ex_first["peak_tension"]),
            "executed_hand_error_mean_m": sel(hand_err),
            "exec_resolves": args.exec_resolves,
            "still_dangerous_per_arm": (D & ~safe).sum(axis=1).tolist(),
            # Which joints the re-solves could move at all (redundancy left by a 3-D target).
            "joint_change_max_rad": (np.abs(fb["theta"] - first)[D].max(axis=0).tolist() if D.any() else None),
        }
        m = metrics[name]
        print(
            f"{name}: dangerous first {m['dangerous_first']}/{m['pairs']}, made safe {m['made_safe_fraction']}, "
            f"within 3 {m['made_safe_within_3']}, re-solves {m['resolves_mean']}, ee max {m['ee_error_max_m']}"
        )
        common.write_json(out / "metrics.json", metrics)
    if args.multistart > 0:
        t0 = time.perf_counter()
        ms_starts = jnp.concatenate(
            [theta0[:, :, None], search_starts(jax.random.fold_in(k_start, 1), args.multistart, lo, hi, (A, T, n))], 2
        )
        th_ms, info_ms = ms_solver(variables, ms_starts, x_ref)
        info_ms = jax.tree.map(np.asarray, jax.block_until_ready(info_ms))
        timing["solve_multistart_s"] = time.perf_counter() - t0  # incl. compile
        k_ms = jax.random.split(jax.random.fold_in(k_exec, 4), A * T).reshape(A, T)
        ex_ms = jax.tree.map(np.asarray, executor(models, variables, th_ms, k_ms))
        D, safe = dang_first, ~ex_ms["danger_hold"]
        sel = lambda x: float(np.mean(x[D])) if D.any() else None  # noqa: E731
        ee = info_ms.ee_error
        metrics["multistart"] = {
            "what": "[ours] plain IK from theta0 and K random starts at once (ik.solve_multistart); the reaching "
            "posture of lowest predicted danger is kept (no re-solve)",
            "starts": 1 + args.multistart,
            "pairs": int(D.size),
            "dangerous_first": int(D.sum()),
            "made_safe_fraction": sel(safe),
            "predicted_safe_fraction": sel(info_ms.status == ik.AvoidStatus.SAFE),
            "chose_other_than_first_fraction": sel(info_ms.chosen != 0),
            "reaching_starts_mean": sel(info_ms.n_reached),
            "ee_error_mean_m": sel(ee),
            "ee_error_max_m": float(ee[D].max()) if D.any() else None,
            "ee_error_within_1cm_fraction": sel(ee <= 0.01),
            "all_pairs_executed_dangerous_fraction": float((~safe).mean()),
            "solve_s": timing["solve_multistart_s"],
        }
        made_safe_extra = {"multistart": safe}
        cand_safe = cand_tension = None
        if args.save_candidates:  # [ours] every candidate executed with the pair's key, as ranked_tries executes it
            t0 = time.perf_counter()
            _, cand_danger, cand_tension = posture_rows(
                executor, models, variables, info_ms.thetas, info_ms.ik_status, keys["first"]
            )
            reached_ms = info_ms.ik_status != ik.Status.LEVEL1_INFEASIBLE
            cand_safe = np.moveaxis(reached_ms & ~cand_danger, -1, 0)  # (1 + K, A, T)
            timing["execute_candidates_s"] = time.perf_counter() - t0
        m = metrics["multistart"]
        print(
            f"multistart x{1 + args.multistart}: dangerous first {m['dangerous_first']}/{m['pairs']}, made safe "
            f"{m['made_safe_fraction']}, ee max {m['ee_error_max_m']}, solve {timing['solve_multistart_s']:.1f} s"
        )
        common.write_json(out / "metrics.json", metrics)
        what = {
            "multistart_executed": "[ours] the multistart candidates (row 0, the first solution, left out) executed "
            "in order of predicted danger until one is safe, <= exec_resolves of them: the DAN ranks, execution decides",
            "multistart_avoiding": "[ours] multistart_executed, but each try is the best-ranked untried candidate "
            "farther than d from every posture that was dangerous when executed (the paper's avoidance postures "
            "applied to the choice among candidates)",
        }
        # (name, avoid, embed, rule) of each run of ranked_tries
        ranked_variants = [("multistart_executed", None, None, "judge"), ("multistart_avoiding", args.d, None, "judge")]
        if args.rank_baselines:
            what["multistart_random"] = (
                "[ours] judge-free baseline: the multistart candidates executed in a random order until one is safe"
            )
            what["multistart_farthest"] = (
                "[ours] judge-free baseline: each try the untried candidate farthest (joint space) from every "
                "posture that was dangerous when executed, the first solution included"
            )
            ranked_variants += [
                ("multistart_random", None, None, "random"),
                ("multistart_farthest", None, None, "farthest"),
            ]
        relearn = None
        if args.relearn:
            what["multistart_relearning"] = (
                "[ours] multistart_avoiding, with each arm's DAN trained before every try on every posture executed "
                "on that arm so far (the first solutions of all its targets, then its tries), labelled as executed"
            )
            # room for every execution of an arm: its first solutions and one try per target per round
            n_max = -(-T * (1 + args.exec_resolves) // 10) * 10
            relearn = make_relearn(
                variables,
                lengths_mm,
                np.asarray(info_ms.thetas),
                OnlineParams(n_max=n_max, epochs=args.relearn_epochs),
                jax.random.fold_in(k_exec, 5),
            )
            ranked_variants += [("multistart_relearning", args.d, None, "judge")]
        judges = {"multistart_relearning": relearn}
        if args.tension_judge:
            what["multistart_tension"] = (
                "[ours] multistart_avoiding, ranked by the judge's p plus 3 x each candidate's predicted peak hold "
                "tension over f_thre, from a ridge model of the tensions read on every posture executed on the arm "
                "so far, corrected by its target's nearest executed posture (make_tension_judge)"
            )
            judges["multistart_tension"] = make_tension_judge(
                np.asarray(info_ms.p_all), lengths_mm, np.asarray(info_ms.thetas), args.f_thre
            )
            ranked_variants += [("multistart_tension", args.d, None, "judge")]
        # [ours] the sensitivity study: the same tries at other distances, each kept under its own name,
        # in joint space [rad] or between the postures' muscle lengths [mm]
        ranked_variants += [
            (f"multistart_avoiding_d{a:g}", a, None, "judge")
            for a in dict.fromkeys(args.avoid_grid or ())
            if a != args.d
        ]
        if args.avoid_grid_mm:
            ranked_variants += [
                (f"multistart_avoiding_l{a:g}mm", a, lengths_mm, "judge") for a in dict.fromkeys(args.avoid_grid_mm)
            ]
        for name, avoid, embed, rule in ranked_variants if args.exec_resolves > 0 else ():
            t0 = time.perf_counter()
            rt = ranked_tries(
                executor,
                models,
                variables,
                info_ms,
                keys["first"],
                D,
                args.exec_resolves,
                avoid=avoid,
                embed=embed,
                rule=rule,
                seed=args.seed,
                label=name,
                relearn=judges.get(name),
                tension=np.asarray(ex_first["hold_tension"]) if name == "multistart_tension" else None,
            )
            timing[f"{name}_s"] = time.perf_counter() - t0
            ee = rt["ee_error"]
            metrics[name] = {
                "what": what.get(name, what["multistart_avoiding"]),
                "starts": 1 + args.multistart,
                "rule": rule,
                "avoid_rad": avoid if embed is None else None,
                "avoid_mm": avoid if embed is not None else None,
                "pairs": int(D.size),
                "dangerous_first": int(D.sum()),
                "made_safe_fraction": sel(rt["safe"]),
                "made_safe_within_3": sel(rt["safe"] & (rt["tries"] <= 3)),
                "resolves_mean": sel(rt["tries"]),
                "resolves_max": int(rt["tries"][D].max()) if D.any() else None,
                "candidates_mean": sel(rt["candidates"]),
                "ee_error_mean_m": sel(ee),
                "ee_error_max_m": float(ee[D].max()) if D.any() else None,
                "ee_error_within_1cm_fraction": sel(ee <= 0.01),
                "exec_resolves": args.exec_resolves,
                "still_dangerous_per_arm": (D & ~rt["safe"]).sum(axis=1).tolist(),
            }
            made_safe_extra[name] = rt["safe"]
            m = metrics[name]
            print(
                f"{name}: dangerous first {m['dangerous_first']}/{m['pairs']}, made safe "
                f"{m['made_safe_fraction']}, tries {m['resolves_mean']}, ee max {m['ee_error_max_m']}"
            )
            common.write_json(out / "metrics.json", metrics)
    else:
        made_safe_extra = {}
    if args.search_starts > 0:
        t0 = time.perf_counter()
        sr = safe_posture_search(
            fb_solver,
            executor,
            models,
            variables,
            x_ref,
            keys["first"],
            lo,
            hi,
            theta_goal,
            args.search_starts,
            args.exec_resolves,
            jax.random.fold_in(k_start, 1),
        )
        timing["safe_posture_search_s"] = time.perf_counter() - t0
        D, fixable = dang_first, sr["safe_any"]
        sel = lambda x, m=D: float(np.mean(x[m])) if m.any() else None  # noqa: E731
        made_safe = {v: ~ex_final[v]["danger_hold"] for v in infos}
        made_safe.update({name: ~fb["ex"]["danger_hold"] for name, fb in fbs.items()})
        made_safe.update(made_safe_extra)
        metrics["safe_posture_search"] = {
            "what": "[ours] some posture reaching the target executes safely (target's own angles or plain IK "
            "from random starts): what a posture-choosing method could make safe with these candidates",
            "candidates": 1 + args.search_starts,
            "dangerous_first": int(D.sum()),
            "safe_posture_exists_fraction": sel(fixable),
            # execution as the judge over the plain-IK candidates only (the multistart variant's random
            # starts, when --multistart equals --search-starts): the ceiling of choosing among them
            "ik_candidate_safe_exists_fraction": sel(sr["ik_safe_any"]),
            "goal_posture_safe_fraction": sel(sr["goal_safe"]),
            "safe_candidates_mean": sel(sr["n_safe"]),
            "reaching_candidates_mean": sel(sr["n_reached"]),
            "all_pairs_safe_posture_exists_fraction": float(fixable.mean()),
            # Each variant's made-safe fraction among the dangerous first solutions that can be made safe.
            "made_safe_of_fixable": {v: sel(ms, D & fixable) for v, ms in made_safe.items()},
            "fixable_per_arm": (D & fixable).sum(axis=1).tolist(),
        }
        m = metrics["safe_posture_search"]
        print(
            f"search   : a safe reaching posture exists for {m['safe_posture_exists_fraction']} of the "
            f"{m['dangerous_first']} dangerous first solutions; made safe of those: {m['made_safe_of_fixable']}"
        )
    if args.save_candidates:
        searched = {"safe_any": sr["safe_any"]} if args.search_starts > 0 else {}
        np.savez_compressed(
            out / "candidates.npz",
            thetas=info_ms.thetas,  # (A, T, 1 + K, n) [rad]; row 0 plain IK from theta0, the first solution
            p_all=info_ms.p_all,  # (A, T, 1 + K) the judge's predicted danger
            order=info_ms.order,
            ik_status=info_ms.ik_status,
            ee_all=info_ms.ee_all,  # [m]
            dangerous_first=dang_first,  # (A, T) the first solution executed dangerous
            candidate_safe=cand_safe,  # (1 + K, A, T) reaches the target and executed safe
            hold_tension=cand_tension.astype(np.float16),  # (A, T, 1 + K, m) each muscle's peak in the hold [N]
            **searched,  # (A, T) some reaching posture of the search (the goal's own angles included) is safe
        )
        print(f"wrote {out / 'candidates.npz'}")
    # The paper's case.
    info = infos["posture"]
    a, t, tier = pick_paper_case(info, dang_first, ex_final["posture"]["danger_hold"], 0.1)
    c = int(info.chosen[a, t])
    case = {
        "arm": a,
        "target": t,
        "criteria": tier,
        "x_ref_m": np.asarray(x_ref[a, t]).tolist(),
        "p_first": float(info.p_history[a, t, 0]),
        "p_second": float(info.p_history[a, t, c]),
        "p_history": info.p_history[a, t].tolist(),
        "n_resolves": int(info.n_resolves[a, t]),
        "ee_error_first_m": float(info.ee_history[a, t, 0]),
        "ee_error_second_m": float(info.ee_error[a, t]),
        "danger_first_executed": bool(dang_first[a, t]),
        "danger_second_executed": bool(ex_final["posture"]["danger_hold"][a, t]),
        "peak_tension_first_N": float(ex_first["peak_tension"][a, t]),
        "peak_tension_second_N": float(ex_final["posture"]["peak_tension"][a, t]),
        "theta_first_rad": first[a, t].tolist(),
        "theta_second_rad": final["posture"][a, t].tolist(),
    }
    if "gradient" in infos:
        case["gradient_variant"] = {
            "p_final": float(infos["gradient"].p_pred[a, t]),
            "n_resolves": int(infos["gradient"].n_resolves[a, t]),
            "danger_executed": bool(ex_final["gradient"]["danger_hold"][a, t]),
        }
    metrics["paper_case"] = case
    print(
        f"paper case (arm {a}, target {t}; {tier}): p {case['p_first']:.2f} -> {case['p_second']:.2f}, "
        f"executed danger {case['danger_first_executed']} -> {case['danger_second_executed']}"
    )
    metrics["stage"] = "complete"
    common.write_json(out / "metrics.json", metrics)
    figure(out, arm, case, ex_first, ex_final["posture"], a, t, dt, n_ramp, args)
    print(f"wrote {out / 'metrics.json'} and {out / 'ik.png'}")


# --------------------------------------------------------------------------- figure


def skeleton(arm, theta):
    """World positions [m] of the body chain root -> end effector for joint angles ``theta``."""
    import mujoco

    m = arm.mj_model
    d = mujoco.MjData(m)
    d.qpos[np.asarray(arm.info.qpos_adr)] = np.asarray(theta)
    mujoco.mj_kinematics(m, d)
    b = arm.info.ee_body
    chain = []
    while b > 0:
        chain.append(d.xpos[b].copy())
        b = m.body_parentid[b]
    pts = np.array(chain[::-1])
    if arm.info.ee_site >= 0:
        pts = np.vstack([pts, d.site_xpos[arm.info.ee_site]])
    return pts


def figure(out, arm, case, ex_first, ex_second, a, t, dt, n_ramp, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 6.5))
    time_ax = np.arange(ex_first["label"].shape[-1]) * dt
    for i, (ex, name, pp) in enumerate(
        (
            (ex_first, "first solution", case["p_first"]),
            (ex_second, f"re-solved ({case['n_resolves']} re-solve)", case["p_second"]),
        )
    ):
        ax = fig.add_subplot(2, 3, 1 + 3 * i)
        ax.fill_between(
            time_ax, 0, ex["label"][a, t], step="post", color="tab:red", alpha=0.5, lw=0, label="p (danger label)"
        )
        ax.plot(time_ax, ex["p_pred"][a, t], "k", lw=1.2, label="p_pred (command)")
        ax.axhline(0.1, ls="--", color="gray", lw=0.8)
        ax.axvline(n_ramp * dt, ls=":", color="gray", lw=0.8)
        ax.set_ylim(-0.03, 1.03)
        ax.set_ylabel("p")
        ax.set_title(f"{name}: p_pred {pp:.2f}, executed {'DANGER' if ex['danger_hold'][a, t] else 'safe'}", fontsize=9)
        if i == 1:
            ax.set_xlabel("time [s] (ramp, then hold)")
        ax.legend(fontsize=7, loc="center right")
    th1, th2 = np.asarray(case["theta_first_rad"]), np.asarray(case["theta_second_rad"])
    s1, s2 = skeleton(arm, th1), skeleton(arm, th2)
    goal = np.asarray(case["x_ref_m"])
    for j, (u, w, lab) in enumerate(((0, 2, "x-z (front)"), (1, 2, "y-z (side)"))):
        ax = fig.add_subplot(2, 3, 2 + j)
        ax.plot(s1[:, u], s1[:, w], "o-", color="tab:red", label=f"first (p_pred {case['p_first']:.2f})")
        ax.plot(s2[:, u], s2[:, w], "o-", color="tab:green", label=f"re-solved (p_pred {case['p_second']:.2f})")
        ax.plot(goal[u], goal[w], "k*", ms=12, label="x_ref")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"postures, {lab} [m]", fontsize=9)
        if j == 0:
            ax.legend(fontsize=7)
    ax = fig.add_subplot(2, 3, (5, 6))
    k = np.arange(len(th1))
    ax.bar(k - 0.2, np.degrees(th1), 0.4, color="tab:red", label="first")
    ax.bar(k + 0.2, np.degrees(th2), 0.4, color="tab:green", label="re-solved")
    lo, hi = np.degrees(np.asarray(arm.geometric.joint_lower)), np.degrees(np.asarray(arm.geometric.joint_upper))
    ax.hlines(lo, k - 0.45, k + 0.45, colors="gray", lw=1)
    ax.hlines(hi, k - 0.45, k + 0.45, colors="gray", lw=1)
    ax.set_xticks(k, arm.joint_names, fontsize=8)
    ax.set_ylabel("joint angle [deg] (gray: limits)")
    ax.legend(fontsize=7)
    fig.suptitle(
        f"Prioritized IK with DAN avoidance (arm {a}, target {t}, f_thre {args.f_thre:g} N): "
        f"p_pred {case['p_first']:.2f} -> {case['p_second']:.2f}",
        fontsize=10,
    )
    fig.tight_layout()
    fig.savefig(out / "ik.png", dpi=120)
    plt.close(fig)
    if args.render:
        try:
            import os

            os.environ.setdefault("MUJOCO_GL", "egl")
            from sims import render

            for name, th, ex in (("ik_first", th1, ex_first), ("ik_resolved", th2, ex_second)):
                qpos = arm.mj_model.qpos0.copy()
                qpos[np.asarray(arm.info.qpos_adr)] = th
                render.draw(
                    arm.mj_model, qpos, np.zeros(arm.geometric.n_muscles), str(out / f"{name}.png"), f_thre=args.f_thre
                )
        except Exception as e:  # offscreen GL is optional
            print(f"render skipped: {type(e).__name__}: {e}")


if __name__ == "__main__":
    main()
