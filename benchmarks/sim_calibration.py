"""Calibrate the simulated arms against the paper's danger statistics.

Protocol (the paper's online-learning motion, Sec. IV-B, with no DAN): random joint targets
uniform within the geometric model's limits, reached along minimum-jerk profiles
(`dan_jax.commands`, new target every ``CommandParams.period`` s), converted to target
muscle lengths by the geometric model with a random target tension; the safety mechanism
(`dan_jax.safety`, paper defaults, f_thre = 200 N) relaxes the commands; every arm is a
different randomized actual arm (`sims.randomize`, default spreads).

Danger label: the paper's, ``p = 1`` while the safety mechanism is active on any muscle.
An episode is a maximal run of consecutive dangerous control steps. Each episode is
attributed to a cause from the simulator's diagnostics at the steps where some tension
exceeded f_thre, in this order of precedence: pulley jam (d) > foam sandwich (c) >
link-body contact (b) > joint limit of the actual arm > none of these, i.e. antagonists
fighting through model error (a).

Writes ``DIR/calibration.json``: per-arm statistics summarized over arms (mean, p10,
median, p90, min, max) for ``danger_fraction``, ``episodes_per_300s``, ``peak_tension``
[N] and ``causes`` (fraction of each arm's episodes per cause), plus versions, device and
the command line.

Usage::

    python benchmarks/sim_calibration.py --arms 16 --seconds 60 --seed 0 --out runs/calib --quick
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time

import jax
import numpy as np

from dan_jax import cli
from dan_jax.params import CommandParams, SafetyParams
from sims.arm import make_arm
from sims.calibration import analyse, init_carry, make_runner
from sims.randomize import RandomizeParams, randomize


def build_parser():
    ap = cli.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--arms", type=cli.arms, default=256)
    ap.add_argument("--seconds", type=cli.seconds, default=300.0)
    ap.add_argument("--seed", type=cli.seed, default=0)
    ap.add_argument("--out", type=cli.out_dir(), default="runs/sim_calibration")
    ap.add_argument("--quick", action="store_true", help="small smoke run: at most 8 arms and 20 s")
    ap.add_argument("--chunk-seconds", type=cli.positive(3600.0), default=5.0)
    ap.add_argument(
        "--max-wall",
        type=cli.positive(),
        default=None,
        help="[s] stop after this much wall time and write what was simulated (the JSON says complete: false)",
    )
    ap.add_argument(
        "--write-every",
        type=cli.count(),
        default=6,
        help="rewrite calibration.json (complete: false) every this many chunks, so a "
        "killed run still leaves its statistics so far",
    )
    ap.add_argument("--nominal", action="store_true", help="ablation: every arm is the nominal arm (no model error)")
    ap.add_argument(
        "--wire-std", type=cli.nonnegative(1e3), default=None, help="[mm] override RandomizeParams.wire_std"
    )
    ap.add_argument(
        "--site-std", type=cli.nonnegative(1e3), default=None, help="[mm] override RandomizeParams.site_std"
    )
    ap.add_argument(
        "--stiffness-log-std",
        type=cli.nonnegative(10.0),
        default=None,
        help="override RandomizeParams.stiffness_log_std",
    )
    return ap


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.quick:
        args.arms, args.seconds = min(args.arms, 8), min(args.seconds, 20.0)
    return args


def main(argv=None):
    args = parse_args(argv)

    t0 = time.time()
    arm = make_arm()
    dt = arm.plant.dt
    chunk = max(1, int(round(args.chunk_seconds / dt)))
    n_chunks = max(1, int(np.ceil(args.seconds / (chunk * dt))))
    cmd_params, safety_params = CommandParams(), SafetyParams()
    key = jax.random.PRNGKey(args.seed)
    k_arms, k_init, k_run = jax.random.split(key, 3)
    rparams = RandomizeParams()
    if args.nominal:
        rparams = RandomizeParams(
            site_std=0.0,
            wire_std=0.0,
            stiffness_log_std=0.0,
            foam_lo=1.0,
            foam_hi=1.0,
            body_grow=0.0,
            jam_shift=0.0,
            friction_lo=0.05,
            friction_hi=0.05,
            damping_lo=1.0,
            damping_hi=1.0,
            payload=0.0,
        )
    overrides = {
        k: v
        for k, v in (
            ("wire_std", args.wire_std),
            ("site_std", None if args.site_std is None else args.site_std / 1000.0),
            ("stiffness_log_std", args.stiffness_log_std),
        )
        if v is not None
    }
    rparams = rparams.replace(**overrides)
    models, in_axes = randomize(arm.nominal, jax.random.split(k_arms, args.arms), rparams)
    carry = init_carry(arm, jax.random.split(k_init, args.arms), models, in_axes, cmd_params)
    run = make_runner(arm, in_axes, chunk, cmd_params, safety_params)

    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "calibration.json")
    meta = dict(
        device=str(jax.devices()[0].device_kind),
        platform=jax.devices()[0].platform,
        command=" ".join([sys.executable] + sys.argv),
        seed=args.seed,
    )

    def report(recs, complete, wall):
        rec = {k: np.concatenate([r[k] for r in recs], axis=1) for k in recs[0]}
        out = analyse(rec, dt)
        steps = args.arms * (len(recs) - 1) * chunk
        import mujoco

        out.update(
            meta,
            complete=complete,
            seconds_requested=args.seconds,
            jax_version=jax.__version__,
            mujoco_version=mujoco.__version__,
            python=platform.python_version(),
            compile_s=t_compile,
            wall_s=time.time() - t0,
            arm_steps_per_s=(steps / wall) if steps and wall > 0 else None,
            protocol=dict(
                command=dict(
                    period_s=float(cmd_params.period), f_low=float(cmd_params.f_low), f_high=float(cmd_params.f_high)
                ),
                safety=dict(f_thre=float(safety_params.f_thre)),
                randomize={k: float(v) for k, v in rparams.__dict__.items()},
            ),
        )
        tmp = path + ".tmp"  # write-then-rename: a kill mid-write never leaves a torn JSON
        with open(tmp, "w") as f:
            json.dump(out, f, indent=2)
        os.replace(tmp, path)
        return out

    recs = []
    t_compile = None
    t1 = time.time()
    complete = True
    for c in range(n_chunks):
        carry, rec = run(carry, jax.random.split(jax.random.fold_in(k_run, c), args.arms), models)
        rec = jax.device_get(rec)
        if t_compile is None:
            t_compile = time.time() - t1
            t1 = time.time()
        recs.append(rec)
        print(f"chunk {c + 1}/{n_chunks}: danger {np.mean(rec['danger']):.3f}", flush=True)
        if c + 1 < n_chunks and args.max_wall is not None and time.time() - t0 > args.max_wall:
            complete = False
            print(f"--max-wall {args.max_wall:.0f} s reached after {c + 1} of {n_chunks} chunks", flush=True)
            break
        if args.write_every and (c + 1) % args.write_every == 0 and c + 1 < n_chunks:
            report(recs, False, time.time() - t1)
    out = report(recs, complete, time.time() - t1)
    print(json.dumps({k: out[k] for k in ("danger_fraction", "episodes_per_300s", "peak_tension")}, indent=1))
    print({c: round(v["share_of_all_episodes"], 3) for c, v in out["causes"].items()})
    print("wrote", path)
    return out


if __name__ == "__main__":
    main()
