"""Where a closed-loop step's device time goes, kernel by kernel (impure: profiler trace, files).

    python benchmarks/tools/profile_loop.py --arms 4096 --backend jax --variants loop_full_compact \\
        --flag-share 0.15 --out DIR

Builds the arms, DAN and threshold as ``benchmarks/throughput.py`` does, compiles each
variant, runs one warm call under ``jax.profiler.trace`` and sums the device events of that
call by HLO instruction. Each instruction is attributed, through the compiled program's
metadata, to the named scope of the step that emitted it (``commands``, ``modify``,
``modify_slots``, ``safety``, ``physics``, ``label``, ``learn``; ``loop`` for the rest). Reports, per variant: the call's wall time, the summed kernel time
(a wall time far above it means the GPU waits on launches), kernels launched per control
step, and the top instructions and parts. Writes ``profile_<variant>_<backend>_<arms>.json``.
"""

from __future__ import annotations

import collections
import glob
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import jax

from dan_jax import cli, loop, pretrain
from dan_jax.loop import LoopParams
from sims import bench

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/, for its throughput setup
import throughput  # noqa: E402

_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=.*?metadata=\{op_name=\"([^\"]*)\"")

_WRAPPED = re.compile(r"^\w+\((.*)\)$")

#: the named scopes of dan_jax.loop's step (and the physics floor's), one part of the step each
PARTS = ("commands", "modify_slots", "modify", "safety", "physics", "label", "learn")


def op_names(hlo_text: str) -> dict[str, str]:
    """``{instruction: op_name}`` from a compiled HLO text (fusions carry their root's)."""
    return {m.group(1): m.group(2) for m in map(_INSTR.match, hlo_text.splitlines()) if m}


def part_of(op_name: str) -> str:
    """The innermost of the step's named scopes in ``op_name``; ``loop`` for the rest (the
    scan's bookkeeping, copies, the records)."""
    for scope in reversed(op_name.split("/")):
        while (m := _WRAPPED.match(scope)) is not None:  # vmap(learn), transpose(jvp(learn)), ...
            scope = m.group(1)
        if scope in PARTS:
            return scope
    return "loop"


def device_events(trace_dir: str):
    """``[(hlo_op, duration_ns)]`` of the device's kernels (GPU: its stream lines; CPU: the
    XLA client's threads, control-flow thunks left out), from the newest trace under ``trace_dir``."""
    path = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True))[-1]
    data = jax.profiler.ProfileData.from_file(path)
    gpu = [pl for pl in data.planes if pl.name.startswith("/device:GPU")]
    events = []
    if gpu:
        for plane in gpu:
            for line in plane.lines:
                if not line.name.startswith("Stream"):
                    continue
                for e in line.events:
                    stats = dict(e.stats)
                    events.append((str(stats.get("hlo_op", e.name)), e.duration_ns))
        return events
    for plane in data.planes:
        for line in plane.lines:
            for e in line.events:
                stats = dict(e.stats)
                op = str(stats.get("hlo_op", ""))
                # control flow encloses the thunks it runs: count only the leaves
                if op and not op.startswith(("while", "conditional", "call")):
                    events.append((op, e.duration_ns))
    return events


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arms", type=cli.arms, default=64)
    p.add_argument("--steps", type=cli.count(), default=50, help="control steps of the profiled call")
    p.add_argument("--backend", default="jax", choices=["jax", "warp"])
    p.add_argument("--variants", nargs="+", default=["loop_full_compact"], choices=["physics", *throughput.VARIANTS])
    p.add_argument("--flag-share", type=cli.real(0.0, 1.0), default=0.15)
    p.add_argument("--top", type=cli.count(), default=10, help="instructions printed per variant (the JSON has all)")
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    return build_parser().parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    from sims import arm as arm_lib
    from sims.config import ArmConfig

    info = bench.facts()
    arm = arm_lib.make_arm(config=ArmConfig(impl=args.backend, warp_max_arms=args.arms))
    n = args.arms
    variables = jax.jit(lambda k: pretrain.pretrain(k, arm.geometric)[0])(jax.random.key(0))
    params = LoopParams()
    models, axes, keys = throughput.population(arm, n)
    state = throughput.loop_states(arm, variables, models, axes, keys, params)
    thr = throughput.flag_threshold(arm, state, models, axes, params, args.steps, args.flag_share)
    params = params.replace(modify=params.modify.replace(p_threshold=thr))
    for name in args.variants:
        if name == "physics":
            pstate = jax.vmap(arm.plant.init, in_axes=(0, axes))(keys, models)
            cmd = jax.numpy.broadcast_to(arm.wire0, (n, arm.plant.n_muscles))
            exe = throughput.physics_floor(arm, axes).lower(pstate, models, cmd, args.steps).compile()
            call = lambda exe=exe, pstate=pstate, cmd=cmd: exe(pstate, models, cmd)  # noqa: E731
            jax.block_until_ready(call())  # warm-up
        else:
            fn = loop.batched_rollout(arm.plant, arm.geometric, throughput.variant(name, n), model_axes=axes)
            vparams = throughput.variant_params(name, params)
            call = lambda fn=fn, vparams=vparams: fn(state, models, vparams, args.steps)  # noqa: E731
            jax.block_until_ready(call())  # compiles, and warms up
            (exe,) = fn._compiled.values()
        t = time.perf_counter()
        jax.block_until_ready(call())
        wall = time.perf_counter() - t
        with tempfile.TemporaryDirectory() as d:
            with jax.profiler.trace(d):
                jax.block_until_ready(call())
            events = device_events(d)
        names = op_names(exe.as_text())
        by_op = collections.defaultdict(lambda: [0, 0.0])
        for op, ns in events:
            by_op[op][0] += 1
            by_op[op][1] += ns * 1e-9
        by_part = collections.defaultdict(lambda: [0, 0.0])
        rows = []
        for op, (count, secs) in by_op.items():
            name_ = names.get(op, "")
            part = part_of(name_)
            by_part[part][0] += count
            by_part[part][1] += secs
            rows.append(dict(op=op, count=count, seconds=secs, part=part, op_name=name_))
        rows.sort(key=lambda r: -r["seconds"])
        kernel_s = sum(r["seconds"] for r in rows)
        launches = sum(r["count"] for r in rows)
        report = dict(
            variant=name,
            backend=args.backend,
            arms=n,
            steps=args.steps,
            wall_s=wall,
            kernel_s=kernel_s,
            launches_per_step=launches / args.steps,
            wall_per_step_us=wall / args.steps * 1e6,
            kernel_per_step_us=kernel_s / args.steps * 1e6,
            parts={
                k: dict(launches_per_step=c / args.steps, us_per_step=s / args.steps * 1e6)
                for k, (c, s) in by_part.items()
            },
            instructions=rows,
            p_threshold=thr,
        )
        print(
            f"{name} [{args.backend}, {n} arms]: wall {report['wall_per_step_us']:.0f} us/step, kernels "
            f"{report['kernel_per_step_us']:.0f} us/step, {report['launches_per_step']:.0f} launches/step",
            flush=True,
        )
        for k, v in sorted(report["parts"].items(), key=lambda kv: -kv[1]["us_per_step"]):
            print(f"  {k:>9}: {v['us_per_step']:8.1f} us/step  {v['launches_per_step']:7.1f} launches/step")
        for r in rows[: args.top]:
            print(
                f"    {r['seconds'] / args.steps * 1e6:8.1f} us/step x{r['count'] / args.steps:5.1f}  {r['op']:<28} {r['op_name'][-70:]}"
            )
        bench.write(args.out, f"profile_{name}_{args.backend}_{n}arms.json", {**report, **info})


if __name__ == "__main__":
    main()
