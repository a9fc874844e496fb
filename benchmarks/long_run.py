"""Long run: one hour of robot time of online learning on >= 64 arms, watched window by window.

The paper's loop (random motion, safety mechanism, online learning) runs for
``--seconds`` of robot time; after every ``--window`` seconds it records, over all
arms: the online agreement of ``p_pred > 0.1`` with the label (and balanced
accuracy, ROC-AUC and PR-AUC, pooled over arms), danger fraction, data kept, updates, the mean and largest update loss and
whether every loss and every learner leaf stayed finite, the BatchNorm running
statistics' bounds, and memory (JAX device ``memory_stats`` where reported, and the
process's resident set size). ``long_run.json`` is rewritten after every window.

With ``--checkpoint-dir`` the state is saved after every window (with the history so
far) and a rerun resumes from the last one; ``--max-wall`` stops cleanly before a window
that would end past that many seconds of wall time (judged by the process's last window),
so an hour of robot time can be run in pieces, on either device: each window records the
process and the device that ran it. On the CPU, start a long run with ``MALLOC_ARENA_MAX=1``:
with glibc's default heap arena per thread the memory held grows with every save
(fragmentation, docs/reliability.md, "Memory"); ``--malloc-trim`` records it. On a CPU of several
cores, ``--shard`` with ``XLA_FLAGS=--xla_force_host_platform_device_count=<cores>`` splits
the arms over one host device per core (a compiled program of one device runs its loop on
one core): a 64-arm window took 550 s on one device, 219 s on two (docs/scaling.md).

    python benchmarks/long_run.py --quick --out benchmarks/results/long_run_cpu_quick   # CPU, minutes
    python benchmarks/long_run.py --arms 256 --seconds 3600 --window 60 --update-every 8 \\
        --checkpoint-dir DIR/ckpt --max-wall 540 --out DIR                              # GPU, rerun to resume
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import jax
import numpy as np

from dan_jax import CommandParams, OnlineParams, SafetyParams, checkpoint, cli, loop, metrics, runner, shard, testing
from dan_jax.loop import LoopConfig, LoopParams
from sims import bench, scripts
from sims.config import IMPLS


def window_summary(sums, state, t_robot, wall) -> dict:
    hist = {k: sum(np.asarray(x[k], np.float64) for x in sums) for k in ("hist_pos", "hist_neg")}
    s = {
        k: float(sum(np.asarray(x[k], np.float64) for x in sums))
        for k in sums[0]
        if k not in ("loss_max", "tension_max", "hist_pos", "hist_neg")
    }
    s["loss_max"] = float(max(np.asarray(x["loss_max"]) for x in sums))
    s["tension_max"] = float(max(np.asarray(x["tension_max"]) for x in sums))
    sc = metrics.from_counts(metrics.Counts(*(np.asarray(s[k]) for k in ("tp", "fp", "tn", "fn"))))
    learner = state.learner
    return {
        "t_robot_s": t_robot,
        "wall_s": wall,
        "agreement": float(sc.agreement),
        "balanced_accuracy": float(sc.balanced_accuracy),
        "roc_auc": float(metrics.auc_from_histogram(hist["hist_pos"], hist["hist_neg"])),
        "pr_auc": float(metrics.ap_from_histogram(hist["hist_pos"], hist["hist_neg"])),
        "danger_fraction": s["danger"] / s["steps"],
        "data_kept": int(s["added"]),
        "updates": int(s["updates"]),
        "loss_mean": s["loss_sum"] / s["updates"] if s["updates"] else None,
        "loss_max": s["loss_max"] if s["updates"] else None,
        "loss_nonfinite": int(s["loss_nonfinite"]),
        "learner_nonfinite_arms": int(
            (~bench.all_finite((learner.variables, learner.opt_state, learner.buffer_l))).sum()
        ),
        "bn": bench.bn_stats(learner.variables),
        "tension_max_N": s["tension_max"],
        "nonfinite_physics_arm_steps": int(s["nonfinite_physics"]),
        **bench.memory_bytes(),
    }


def overall(history) -> dict:
    """The run's verdicts from its windows."""
    if not history:
        return {}
    mem_key = _mem_key(history)
    mem = [h[mem_key] for h in history]
    agree = [h["agreement"] for h in history]
    return {
        "windows": len(history),
        "t_robot_s": history[-1]["t_robot_s"],
        "loss_always_finite": all(h["loss_nonfinite"] == 0 for h in history),
        "learner_always_finite": all(h["learner_nonfinite_arms"] == 0 for h in history),
        "bn_always_finite": all(h["bn"]["finite"] for h in history),
        "bn_max_abs_mean": max(h["bn"]["max_abs_mean"] for h in history),
        "bn_max_var": max(h["bn"]["max_var"] for h in history),
        "bn_min_var": min(h["bn"]["min_var"] for h in history),
        # the median arm's largest running variance (max over the windows that record it): drift of the
        # population, as opposed to the maximum, which is one arm's
        "bn_median_arm_max_var": max(
            (h["bn"]["median_arm_max_var"] for h in history if "median_arm_max_var" in h["bn"]), default=None
        ),
        "agreement_first": agree[0],
        "agreement_last": agree[-1],
        "agreement_min": min(agree),
        "memory_key": mem_key,
        "memory_first_bytes": mem[0],
        "memory_last_bytes": mem[-1],
        "memory_max_bytes": max(mem),
        # growth after the first window (which includes compilation and first allocations)
        "memory_growth_after_first_window_bytes": mem[-1] - mem[0],
        # a resumed run is several processes, each with its own baseline: growth within each
        # (windows after its first), for the windows that record their process; device memory where
        # that process's windows record it (a GPU piece), RSS otherwise
        "memory_growth_within_processes_bytes": {
            proc: ws[-1][_mem_key(ws)] - ws[0][_mem_key(ws)] for proc, ws in _by_process(history).items() if len(ws) > 1
        },
        "memory_key_per_process": {proc: _mem_key(ws) for proc, ws in _by_process(history).items()},
        # with --malloc-trim: the same after each window's trim (memory held, less the heap's free pages)
        "rss_after_trim_growth_within_processes_bytes": {
            proc: t[-1] - t[0]
            for proc, ws in _by_process(history).items()
            if len(t := [h["rss_after_trim_bytes"] for h in ws if "rss_after_trim_bytes" in h]) > 1
        },
    }


def _mem_key(windows) -> str:
    """JAX device memory if every window records it, else the process RSS (which every window has):
    a run finished in pieces on a GPU and a CPU has device memory for the GPU's windows only."""
    return "device_bytes_in_use" if all("device_bytes_in_use" in h for h in windows) else "rss_bytes"


def _by_process(history) -> dict:
    groups: dict = {}
    for h in history:
        if "process" in h:
            groups.setdefault(h["process"], []).append(h)
    return groups


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plant", choices=["sims", "toy"], default="sims")
    p.add_argument("--arms", type=cli.arms, default=64)
    p.add_argument("--seconds", type=cli.seconds, default=3600.0, help="robot time [s]")
    p.add_argument("--window", type=cli.seconds, default=60.0, help="[s] robot time per recorded window")
    p.add_argument("--chunk", type=cli.count(), default=250, help="steps per compiled call")
    p.add_argument(
        "--update-every", type=cli.count(), default=1, help="learner update amortised over this many steps (1: paper)"
    )
    p.add_argument(
        "--update-slots",
        type=cli.integer(-1, cli.MAX_ARMS),
        default=-1,
        help="learner updates computed per step (-1: ceil(arms/64), as the examples; 0: every arm, masked)",
    )
    p.add_argument("--seed", type=cli.seed, default=0)
    p.add_argument(
        "--impl",
        choices=IMPLS,
        default="auto",
        help="physics backend (auto: MuJoCo Warp on a GPU with warp-lang); a run resumes only on its own",
    )
    p.add_argument(
        "--quick", action="store_true", help="small CPU run: 16 arms, 60 s, 10 s windows, update every 10 steps"
    )
    p.add_argument(
        "--checkpoint-dir", type=cli.out_dir(), default=None, help="save after every window; resume from the last"
    )
    p.add_argument(
        "--keep",
        type=cli.count(1, 1000),
        default=2,
        help="checkpoints kept in --checkpoint-dir (older ones are "
        "deleted after a newer one is complete, so the folder stays small enough to carry between machines)",
    )
    p.add_argument(
        "--max-wall",
        type=cli.positive(),
        default=None,
        help="[s] stop cleanly, before a window that would end past this wall time (judged by the last one)",
    )
    p.add_argument(
        "--malloc-trim",
        action="store_true",
        help="after every window (before its save) return the C heap's free pages to the OS (glibc) "
        "and record the resident memory after it too: tells retained free memory from a leak",
    )
    p.add_argument(
        "--shard",
        action="store_true",
        help="split the arms over every device jax.devices() lists, each looping over its own "
        "(loop.batched_rollout(mesh=...): --update-slots per device); on the CPU, "
        "XLA_FLAGS=--xla_force_host_platform_device_count=N makes N host devices (one per core)",
    )
    p.add_argument("--out", type=cli.out_dir(), default=None, help="folder for long_run.json")
    p.add_argument("--no-progress", action="store_true")
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.quick:
        args.arms, args.seconds, args.window, args.update_every = 16, 60.0, 10.0, 10
    dt = scripts.CONTROL_DT if args.plant == "sims" else testing.PLANT.dt
    w_steps = cli.steps(args.window, dt)
    if w_steps % args.chunk or args.chunk % args.update_every:
        p.error(f"--window ({w_steps} steps) must be a multiple of --chunk, and --chunk of --update-every")
    if abs(args.window / dt - w_steps) > 1e-6 or args.seconds < args.window:
        p.error(f"--window {args.window:g} s must be whole {dt * 1e3:g} ms steps and <= --seconds")
    if args.update_slots > args.arms:
        p.error(f"--update-slots must be -1 (auto), 0 or 1..{args.arms}, got {args.update_slots}")
    return args


def main(argv=None):
    args = parse_args(argv)
    t_start = time.perf_counter()
    facts = bench.facts()
    pop = bench.population(args.plant, args.arms, args.seed, impl=args.impl)
    dt = pop.plant.dt
    w_steps = int(round(args.window / dt))
    n_windows = int(round(args.seconds / args.window))
    params = LoopParams(safety=SafetyParams(), online=OnlineParams(), commands=CommandParams())
    slots = loop.auto_update_slots(args.arms) if args.update_slots == -1 else args.update_slots
    cfg = {
        **{k: getattr(args, k) for k in ("plant", "arms", "seconds", "window", "chunk", "update_every", "seed")},
        "update_slots": slots,
        "impl": pop.impl,
    }
    print(
        f"device {facts['device']}: {args.arms} {args.plant} arms, {args.seconds:.0f} s robot time in "
        f"{n_windows} windows of {args.window:.0f} s, update every {args.update_every} step(s), "
        f"{slots or 'all'} update slot(s), {pop.impl} physics"
    )

    v = bench.initial_dan(pop, args.seed, args.quick)
    state = bench.init_states(pop, v, params, args.seed + 1, args.arms)
    history = []
    if args.checkpoint_dir and checkpoint.steps(args.checkpoint_dir):
        meta = checkpoint.metadata(args.checkpoint_dir)
        saved_cfg = {"impl": "jax", **meta.get("config", {})}  # runs from before --impl were all JAX physics
        if saved_cfg != json.loads(json.dumps(cfg)):
            raise SystemExit(f"{args.checkpoint_dir} holds a run of another config: {meta.get('config')}")
        step, state = checkpoint.restore(args.checkpoint_dir, state)
        state = jax.device_put(state)
        history = meta["history"]
        print(f"resumed at step {step} ({step * dt:.0f} s robot time)")
    model, mesh = pop.model, None
    if args.shard:  # an execution layout, not a config: a run may be resumed with or without it
        mesh = shard.arm_mesh()
        state, model = shard.put(state, mesh), shard.put(model, mesh, pop.axes)
    n_dev = mesh.devices.size if mesh is not None else 1
    print(f"arms on {n_dev} device(s)" + (f", {slots} update slot(s) on each" if mesh is not None else ""))
    fn = loop.batched_rollout(
        pop.plant,
        pop.geometric,
        LoopConfig(update_every=args.update_every, update_slots=slots),
        model_axes=pop.axes,
        mesh=mesh,
    )

    def write():
        walls = [h["wall_s"] for h in history]
        timing = {
            "wall_s": sum(walls),
            "arm_steps": len(history) * w_steps * args.arms,
            # the first window of a process includes compilation
            "arm_steps_per_s_after_first_window": (len(walls) - 1) * w_steps * args.arms / sum(walls[1:])
            if len(walls) > 1
            else None,
        }
        out = {
            "benchmark": "long_run",
            "config": vars(args),
            "overall": overall(history),
            "timing": timing,
            "windows": history,
            **facts,
        }
        return bench.write(args.out, "long_run.json", out)

    last_wall = 0.0  # [s] this process's last window: a window that would end past --max-wall is not begun
    while len(history) < n_windows:
        if args.max_wall and time.perf_counter() - t_start + last_wall > args.max_wall:
            print(f"stopping after {len(history)} windows (--max-wall); rerun with the same --checkpoint-dir to resume")
            break
        t0 = time.perf_counter()
        state, sums = runner.run(
            fn,
            state,
            model,
            params,
            w_steps,
            chunk=args.chunk,
            reduce=lambda r: jax.device_get(bench.chunk_sums(r)),
            progress=not args.no_progress,
            desc=f"window {len(history) + 1}/{n_windows}",
        )
        h = window_summary(sums, state, (len(history) + 1) * args.window, time.perf_counter() - t0)
        last_wall = h["wall_s"]
        h["process"] = facts["date"]  # which process ran the window (a resumed run is several)
        h["device"] = facts["device"]  # and on which device (the pieces may run on CPU or GPU)
        h["n_devices"] = n_dev  # the arms split over this many devices (--shard)
        h["malloc_arena_max"] = os.environ.get("MALLOC_ARENA_MAX")  # glibc heap arenas (None: its default)
        history.append(h)
        if args.malloc_trim:  # before the save, so the checkpoint's history has it (the save's pages: next window)
            bench.malloc_trim()
            h["rss_after_trim_bytes"] = bench.memory_bytes()["rss_bytes"]
        if args.checkpoint_dir:
            checkpoint.save(args.checkpoint_dir, len(history) * w_steps, state, {"config": cfg, "history": history})
            for old in checkpoint.steps(args.checkpoint_dir)[: -max(args.keep, 1)]:
                shutil.rmtree(Path(args.checkpoint_dir) / f"step_{old}")
        write()
        print(
            f"  t={h['t_robot_s']:6.0f} s  agreement {h['agreement']:.3f}  balanced {h['balanced_accuracy']:.3f}  "
            f"updates {h['updates']}  loss {h['loss_mean'] or float('nan'):.3f}  bn |mean|<={h['bn']['max_abs_mean']:.3g} "
            f"var in [{h['bn']['min_var']:.3g}, {h['bn']['max_var']:.3g}] (median arm {h['bn']['median_arm_max_var']:.3g})  rss {h['rss_bytes'] / 2**20:.0f} MiB"
            + (f"  device {h['device_bytes_in_use'] / 2**20:.0f} MiB" if "device_bytes_in_use" in h else "")
        )
    path = write()
    o = overall(history)
    print(json.dumps(o, indent=1))
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
