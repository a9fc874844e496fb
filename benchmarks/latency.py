"""Single-arm control-step latency on the CPU: the real-robot path, no physics.

One jitted call per 8 ms control period does what a robot's controller would do
between reading tensions and sending lengths: muscle-length modification, the
safety mechanism and the online learner's step (accumulate + update when a datum
is kept past N_thre). Inputs come from a recorded simulated run so the buffer and
the updates are realistic. Reports median and p99 over ``--steps`` calls (goal:
median <= 1 ms, p99 <= 2 ms; the paper's period is 8 ms).

    python benchmarks/latency.py --quick
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import (
    CommandParams,
    ModifyParams,
    OnlineParams,
    SafetyParams,
    cli,
    commands,
    modify,
    network,
    online,
    pretrain,
    safety,
)
from sims import bench


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=cli.count(1, 10**7), default=10000)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    p = build_parser()
    args = p.parse_args(argv)
    if args.quick:
        args.steps = 1000
    return args


def main(argv=None):
    args = parse_args(argv)
    from sims import arm as arm_lib

    info = bench.facts()
    arm = arm_lib.make_arm()
    geo = arm.geometric
    v = jax.jit(lambda k: pretrain.pretrain(k, geo)[0])(jax.random.key(0))
    # A realistic command stream from the paper's random-motion protocol.
    cp = CommandParams()
    cs = commands.init(jax.random.key(1), geo, cp)

    def gen(cs, k):
        cs, c = commands.step(k, cs, geo, cp, 0.008)
        return cs, c.l_ref

    _, l_refs = jax.jit(lambda cs: jax.lax.scan(gen, cs, jax.random.split(jax.random.key(2), args.steps)))(cs)
    l_refs = np.asarray(l_refs)
    rng = np.random.default_rng(0)
    tensions = rng.gamma(2.0, 30.0, size=(args.steps, geo.n_muscles)).astype(np.float32)  # [N], occasional > 200

    sp, op, mp = SafetyParams(), OnlineParams(c_diff=5.0), ModifyParams()

    @jax.jit
    def control(l_ref, l_prev, tension, s_state, learner):
        h = lambda l: network.predict(learner.variables, l)  # noqa: E731
        l_target, minfo = modify.modify(h, l_ref, l_prev, mp)
        s_state, sinfo = safety.step(s_state, tension, sp)
        sent = safety.command(l_target, s_state)
        learner, linfo = online.step(l_target, jnp.any(sinfo.active).astype(jnp.float32), learner, op, p_pred=minfo.p_safe)
        return sent, l_target, s_state, learner, linfo.updated, minfo.modified

    s_state = safety.init(geo.n_muscles)
    learner = online.init(jax.random.key(3), v, op)
    l_prev = jnp.asarray(l_refs[0])
    t0 = time.perf_counter()
    out = control(jnp.asarray(l_refs[0]), l_prev, jnp.asarray(tensions[0]), s_state, learner)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    lat, upd, mod = [], [], []
    for i in range(args.steps):  # impure host loop: one call per control period
        t = time.perf_counter()
        sent, l_prev, s_state, learner, updated, modified = control(l_refs[i], l_prev, tensions[i], s_state, learner)
        sent.block_until_ready()
        lat.append(time.perf_counter() - t)
        upd.append(updated)
        mod.append(modified)
    lat = np.asarray(lat[50:]) * 1e3  # [ms], first calls excluded as warm-up
    upd = np.asarray(jax.device_get(upd))[50:]
    mod = np.asarray(jax.device_get(mod))[50:]
    n_upd = int(np.sum(upd))

    def stats(mask):  # where the time goes: which kind of step makes the tail
        x = lat[mask]
        return dict(steps=int(mask.sum()), median_ms=float(np.median(x)) if x.size else None,
                    p99_ms=float(np.percentile(x, 99)) if x.size else None)

    res = dict(median_ms=float(np.median(lat)), p99_ms=float(np.percentile(lat, 99)), max_ms=float(lat.max()),
               steps=args.steps, updates=n_upd, compile_s=compile_s,
               by_kind=dict(plain=stats(~upd & ~mod), modified=stats(mod & ~upd), updated=stats(upd & ~mod),
                            both=stats(upd & mod)), **info)
    print(f"device {info['device']}: control step median {res['median_ms']:.3f} ms, p99 {res['p99_ms']:.3f} ms, "
          f"max {res['max_ms']:.2f} ms over {len(lat)} steps ({n_upd} online updates); compile {compile_s:.1f} s")
    for kind, st in res["by_kind"].items():
        if st["steps"]:
            print(f"  {kind:8s} {st['steps']:6d} steps: median {st['median_ms']:.3f} ms, p99 {st['p99_ms']:.3f} ms")
    path = bench.write(args.out, "latency.json", res)
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
