"""Single-arm control-step latency on the CPU through the real-robot path (``dan_jax.controller``).

Each schedule runs ``dan_jax.driver.run`` — the loop a robot's driver runs — against a
replayed robot (impure: clock) that hands out one recorded tension per 8 ms period and
checks when each command comes back:

* ``sync``: the paper's schedule, the online update inside the control step that keeps
  the datum (the tail of the latency);
* ``async`` [ours]: the step only buffers; ``dan_jax.driver.AsyncLearner`` trains in a
  worker thread and swaps the weights in between periods.

Modification is on (``--no-modify``: off), so a step is modification + safety
mechanism + label + learner. Inputs: ``l_ref`` from the paper's random motion on the built-in arm's geometric model,
tensions drawn Gamma(2, 30 N) (about 10 % of steps have a muscle over 200 N, so the
learner keeps data and updates often: a harder stream than the arm's own). Latency is
measured from the measurement's arrival (``read`` returned) to the command written; a
command written after its period ended is a missed deadline. Reports median, p99,
p99.9, max and missed deadlines per schedule (targets for async: median <= 0.5 ms,
p99.9 <= 2 ms, 0 missed in 1e5 steps on the 2-core CPU).

    python benchmarks/latency.py --quick                          # 1000 steps per schedule
    python benchmarks/latency.py --steps 10000 --out runs/lat     # a check (80 s per schedule)
    python benchmarks/latency.py --steps 100000 --out runs/lat    # the run of record (~27 min, quiet machine)

``--wire`` [ours] times the modification of record instead (docs/experiments/modification.md):
a DAN on ``[l, f, travel]`` (``dan_input="length+tension+wire"``; the replayed robot's encoders
read back the last command) and ``ModifyParams(method="approach", slew=2, n_relax=4, relax=2,
leash=20, p_threshold=0.02)``.

``--no-pace`` runs back to back instead of every 8 ms (faster, but the worker thread
then competes with every step instead of with one step per period).
"""

from __future__ import annotations

import time

import jax
import numpy as np

from dan_jax import (
    CommandParams,
    ModifyParams,
    OnlineParams,
    PretrainParams,
    cli,
    commands,
    controller,
    driver,
    network,
    pretrain,
)
from dan_jax.controller import ControllerConfig, ControllerParams
from sims import bench


class ReplayRobot:
    """A :class:`dan_jax.driver.Robot` replaying recorded tensions (impure: wall clock).

    Its clock runs on its own, as a robot's does: period ``k`` ends at ``t0 + k dt``. ``read``
    returns the newest measurement not read yet, waiting for the next period's end when
    there is none (as :class:`sims.mjc.RealTimeArm`): a driver that fell behind skips the
    periods it missed, it is never handed a backlog. A period counts as *missed* when no
    command was written in it: one written after its period ended, or none because the
    driver was still busy (``skipped``). Per step it keeps (preallocated, [s] from ``t0``)
    when ``read`` was called, when it returned, the period's end and when the command came,
    so a stall can be placed: in the step, in ``read`` (the wake-up), or before it (the driver).
    """

    def __init__(self, tensions: np.ndarray, dt: float = 0.008, pace: bool = True, n: int | None = None, wire=None):
        self.tensions, self.dt, self.pace = tensions, dt, pace
        # (m,) [mm] with ``wire``: read() also returns the wire lengths, the last command written (ideal motors)
        self.wire = None if wire is None else np.asarray(wire, np.float32)
        self.n_muscles = tensions.shape[1]
        n = len(tensions) if n is None else n
        self.i = 0  # reads so far
        self.k = 0  # period of the newest read measurement
        self.missed = 0
        self.skipped = 0
        self.boundary = 0.0
        self.t_call, self.t_read, self.t_boundary, self.t_write = (np.full(n, np.nan) for _ in range(4))

    def start(self):
        self.t0 = time.perf_counter()

    def stop(self):
        pass

    def read(self, timeout: float = 1.0) -> np.ndarray:
        now = time.perf_counter()
        if self.pace:
            k = max(self.k + 1, int((now - self.t0) / self.dt))  # the newest period that has ended, or the next
            if self.i:
                self.skipped += k - self.k - 1  # periods the driver wrote nothing in
            driver.wait_until(self.t0 + k * self.dt)
            self.boundary = self.t0 + k * self.dt
        else:
            k = self.k + 1
            self.boundary = time.perf_counter()
        self.k = k
        if self.i < len(self.t_call):
            self.t_call[self.i], self.t_read[self.i] = now - self.t0, time.perf_counter() - self.t0
            self.t_boundary[self.i] = self.boundary - self.t0
        f = np.zeros(self.n_muscles, np.float32) if self.i == 0 else self.tensions[(k - 1) % len(self.tensions)]
        self.i += 1
        return f if self.wire is None else (f, self.wire)

    def write(self, lengths):
        now = time.perf_counter()
        if self.wire is not None:
            self.wire = np.asarray(lengths, np.float32)
        if self.i - 1 < len(self.t_write):
            self.t_write[self.i - 1] = now - self.t0
        if now > self.boundary + self.dt:
            self.missed += 1

    def summary(self, warm: int) -> dict:
        """Where the time went, steps ``warm..`` [ms]: response from the period's end, how late
        ``read`` returned, and how late the driver came back to call it (> 0: after the next
        period had already ended, i.e. the time went outside the step)."""
        resp = (self.t_write - self.t_boundary)[warm:] * 1e3
        late = (self.t_read - self.t_boundary)[warm:] * 1e3
        back = (self.t_call[1:] - self.t_boundary[:-1] - self.dt)[warm:] * 1e3  # after-write work, pre-warm
        return dict(
            missed_deadlines=self.missed + self.skipped,
            late_writes=self.missed,
            skipped_periods=self.skipped,
            response_median_ms=float(np.median(resp)),
            response_p99_9_ms=float(np.percentile(resp, 99.9)),
            response_max_ms=float(resp.max()),
            read_late_median_ms=float(np.median(late)),
            read_late_max_ms=float(late.max()),
            reads_late_over_1ms=int(np.sum(late > 1.0)),
            call_late_max_ms=float(back.max()),
            calls_after_period_end=int(np.sum(back > 0.0)),
            # the first 200 steps that missed their period or came back late: when, and where the time went
            events=[
                dict(
                    step=int(i),
                    t_s=round(float(self.t_boundary[i]), 3),
                    call_late_ms=round(float(back[i - warm - 1]), 3) if i > warm else None,
                    read_late_ms=round(float(late[i - warm]), 3),
                    response_ms=round(float(resp[i - warm]), 3),
                )
                for i in (warm + np.flatnonzero((resp > self.dt * 1e3) | (np.r_[0.0, back] > 0.0)))[:200]
            ],
        )


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=cli.count(1, 10**7), default=10000, help="timed control steps per schedule")
    p.add_argument("--quick", action="store_true", help="1000 steps, short initial training")
    p.add_argument(
        "--schedules",
        type=cli.choice("sync,async", "sync", "async", "async,sync"),
        default="sync,async",
        help="schedules to time, comma-separated",
    )
    p.add_argument("--no-modify", action="store_true", help="muscle-length modification off (on by default, as before)")
    p.add_argument(
        "--c-diff",
        type=cli.nonnegative(1e4),
        default=0.5,
        help="[mm] OnlineParams.c_diff: smaller keeps more data, so more updates (the sync tail; 5 mm keeps "
        "so few that 1e5 steps see only 2-4 updates)",
    )
    p.add_argument(
        "--wire",
        action="store_true",
        help="[ours] the modification of record: the wire DAN, approach + slew 2 + lengthened candidates + leash 20",
    )
    p.add_argument("--no-pace", action="store_true", help="back to back instead of one step per 8 ms")
    cli.driver_flags(p)  # --prewarm-ms, --realtime-priority
    p.add_argument(
        "--no-pack",
        action="store_true",
        help="driver.run(packed=False): controller.step on the plain state (the comparison for the packed state)",
    )
    p.add_argument(
        "--jax-async-dispatch",
        action="store_true",
        help="keep JAX's asynchronous CPU dispatch (default: driver.cpu_inline_dispatch())",
    )
    p.add_argument("--out", type=cli.out_dir(), default=None)
    return p


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    args = build_parser().parse_args(argv)
    if args.quick:
        args.steps = 1000
    return args


def main(argv=None):
    args = parse_args(argv)
    if not args.jax_async_dispatch:
        driver.cpu_inline_dispatch()  # before the first JAX computation
    from sims import arm as arm_lib
    from sims.config import ArmConfig

    info = bench.facts()
    arm = arm_lib.make_arm(None, ArmConfig(impl="jax"))
    geo = arm.geometric
    pp = PretrainParams(epochs=5 if args.quick else 100)
    v = jax.jit(lambda k: pretrain.pretrain(k, geo, pp)[0])(jax.random.key(0))
    cp = CommandParams()
    warm = 50  # first steps excluded from the statistics
    n = args.steps + warm

    def gen(cs, k):
        cs, c = commands.step(k, cs, geo, cp, 0.008)
        return cs, c.l_ref

    cs = commands.init(jax.random.key(1), geo, cp)
    _, l_refs = jax.jit(lambda cs: jax.lax.scan(gen, cs, jax.random.split(jax.random.key(2), n)))(cs)
    l_refs = np.asarray(l_refs)
    rng = np.random.default_rng(0)
    tensions = rng.gamma(2.0, 30.0, size=(n, geo.n_muscles)).astype(np.float32)  # [N], occasional > 200
    modify = ModifyParams()
    dan_input = "length"
    if args.wire:
        v = network.widened(v, wire=True)
        modify = ModifyParams(method="approach", slew=2.0, n_relax=4, relax=2.0, leash=20.0, p_threshold=0.02)
        dan_input = "length+tension+wire"
    params = ControllerParams(online=OnlineParams(c_diff=args.c_diff), modify=modify)

    res = dict(
        steps=args.steps,
        warmup=warm,
        c_diff=args.c_diff,
        paced=not args.no_pace,
        modify=not args.no_modify,
        dan_input=dan_input,
        modify_method=modify.method,
        prewarm_ms=args.prewarm_ms,
        jax_async_dispatch=args.jax_async_dispatch,
        packed=not args.no_pack,
        realtime_priority=args.realtime_priority,
        schedules={},
        **info,
    )
    for schedule in args.schedules.split(","):
        config = ControllerConfig(modify=not args.no_modify, schedule=schedule, dan_input=dan_input)
        state = controller.init(jax.random.key(3), v, geo.n_muscles, params, l_current=l_refs[0])
        robot = ReplayRobot(tensions, pace=not args.no_pace, n=n, wire=l_refs[0] if args.wire else None)
        learner = driver.AsyncLearner(params.online, config.dan) if schedule == "async" else None
        exchange_s = []
        if learner is not None:  # time the exchange too: it runs in the period's slack, after the write
            inner = learner.exchange_packed

            def timed_exchange(*a, inner=inner):
                t = time.perf_counter()
                out = inner(*a)
                exchange_s.append(time.perf_counter() - t)
                return out

            learner.exchange_packed = timed_exchange
        t0 = time.perf_counter()
        prewarm = args.prewarm_ms * 1e-3 if args.prewarm_ms > 0 else None
        state, stats = driver.run(
            robot,
            state,
            iter(l_refs),
            n,
            params,
            config,
            learner=learner,
            prewarm_s=prewarm,
            packed=not args.no_pack,
            realtime_priority=args.realtime_priority,
        )
        wall = time.perf_counter() - t0
        if learner is not None:
            state = learner.finish(state)
            learner.close()
        lat = stats.latency_s[warm:] * 1e3
        pct = lambda q: float(np.percentile(lat, q))  # noqa: E731
        row = dict(
            median_ms=pct(50),
            p99_ms=pct(99),
            p99_9_ms=pct(99.9),
            max_ms=float(lat.max()),
            over_8ms=int(np.sum(lat > 8.0)),
            wall_s=wall,
            updates=int(state.learner.n_updates),
            buffered=int(state.learner.count),
            # missed deadlines (late writes + periods skipped while the driver was busy), the response
            # from the period's end, how late read() returned and the driver's time between steps
            **robot.summary(warm),
        )
        if learner is not None:
            ex = np.asarray(exchange_s[warm:]) * 1e3
            row.update(
                update_ms_median=float(np.median(learner.durations) * 1e3) if learner.durations else None,
                update_ms_max=float(np.max(learner.durations) * 1e3) if learner.durations else None,
                swap_delay_periods_max=max(learner.delays, default=0),
                exchange_ms_median=float(np.median(ex)),
                exchange_ms_max=float(ex.max()),
            )
        else:
            upd = stats.updated[warm:]
            row.update(
                updated_steps=int(upd.sum()),
                plain_median_ms=float(np.median(lat[~upd])),
                updated_median_ms=float(np.median(lat[upd])) if upd.any() else None,
            )
        res["schedules"][schedule] = row
        print(
            f"[{schedule}] device {info['device']}: median {row['median_ms']:.3f} ms, p99 {row['p99_ms']:.3f} ms, "
            f"p99.9 {row['p99_9_ms']:.3f} ms, max {row['max_ms']:.2f} ms, missed 8 ms deadlines "
            f"{row['missed_deadlines']} of {args.steps} steps ({row['updates']} updates); from the period boundary: "
            f"median {row['response_median_ms']:.3f} ms, p99.9 {row['response_p99_9_ms']:.3f} ms; read late max "
            f"{row['read_late_max_ms']:.2f} ms, read called late max {row['call_late_max_ms']:.2f} ms"
        )
    path = bench.write(args.out, "latency.json", res)
    if path:
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
