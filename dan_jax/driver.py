"""The impure side of the real-robot path: the robot interface, the asynchronous learner, the loop.

Everything here does I/O, runs threads or reads clocks, and never runs under ``jit``;
the control law itself is the pure :func:`dan_jax.controller.step`.

* :class:`Robot` — what a hardware driver implements: ``read()`` blocks until the
  measurement of the period that just ended, ``write(l)`` sends the next command.
  The robot's clock paces the loop.
* :class:`AsyncLearner` [ours] — the online update off the critical path: a worker
  thread trains on a snapshot of the buffer and hands back new weights, swapped into
  the controller state between periods, so no control step waits for an update
  (JAX releases the GIL while compiled code runs).
* :func:`run` — the driver loop: read, step, write, then (after the command is out)
  swap weights, log. It times every step from the measurement's arrival to the write.
* :func:`realtime` — the driver's thread at a real-time priority (``SCHED_FIFO``), so no
  other process of the host takes its core in the middle of a period.

Example (impure; a robot that echoes a constant tension)::

    >>> import jax, jax.numpy as jnp, numpy as np
    >>> from dan_jax import controller, driver, network
    >>> class Echo:
    ...     n_muscles, dt = 3, 0.008
    ...     def start(self): pass
    ...     def stop(self): pass
    ...     def read(self, timeout=1.0): return np.full(3, 20.0, np.float32)
    ...     def write(self, l): self.last = l
    >>> v = network.init(jax.random.key(0), 3, l_mean=jnp.full(3, 300.0), l_scale=jnp.full(3, 20.0))
    >>> s = controller.init(jax.random.key(1), v, 3, l_current=jnp.full(3, 300.0))
    >>> refs = (np.full(3, 300.0 + i, np.float32) for i in range(5))
    >>> s, stats = driver.run(Echo(), s, refs, 5)
    >>> int(s.t), stats.steps
    (5, 5)
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import functools
import gc
import os
import time
from typing import Callable, Iterable, Protocol, runtime_checkable

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import controller, online
from dan_jax.controller import ControllerConfig, ControllerParams, ControllerState
from dan_jax.params import DANConfig, OnlineParams


@runtime_checkable
class Robot(Protocol):
    """What a robot's driver implements for :func:`run` (impure: hardware I/O).

    Attributes:
      n_muscles: number of muscles ``m``.
      dt: control period [s] (the paper's 8 ms).
    """

    n_muscles: int
    dt: float

    def start(self) -> None:
        """Begin streaming measurements (enable the motors at their current lengths)."""

    def stop(self) -> None:
        """Stop streaming; hold or release the motors as the hardware requires."""

    def read(self, timeout: float = 1.0):
        """Block until the measurement of the period that just ended: (m,) tension [N];
        for a controller whose DAN sees the wire travel
        (``ControllerConfig(dan_input="length+tension+wire")``), the pair
        ``(tension [N], wire length [mm])``, both (m,), the lengths from the winding
        motors' encoders.

        NaN marks a reading the driver knows to be invalid (the controller relaxes that
        muscle and learns nothing from the step; a NaN length keeps the last one). Raise
        ``TimeoutError`` if none comes.
        """

    def write(self, lengths: np.ndarray) -> None:
        """The command for the next period: (m,) muscle lengths [mm]. Must not block."""


@functools.lru_cache(maxsize=None)
def _update_fn(dan: DANConfig):
    """The jitted online update, one per DAN config: a new learner (a resumed run) compiles nothing."""
    return jax.jit(lambda s, p: online.update_pending(s, p, dan))


def _normal_policy() -> None:
    """The calling thread back to the normal time-sharing policy (impure: OS scheduler; no-op off Linux)."""
    if hasattr(os, "sched_setscheduler") and os.sched_getscheduler(0) != os.SCHED_OTHER:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


@contextlib.contextmanager
def realtime(priority: int | None):
    """Run the calling thread under ``SCHED_FIFO`` at ``priority`` inside the block (impure: OS scheduler).

    A real-time thread is never preempted by the host's ordinary processes: on a shared
    host they are what makes an otherwise fast step miss its period (docs/robot.md). The
    policy is the thread's own (Linux: pid 0 is the calling thread) and the previous
    policy comes back on exit. Threads started inside the block inherit it, except the
    :class:`AsyncLearner`'s worker, which drops back to the normal policy. The loop
    sleeps most of each period, so it cannot starve the host; a step that never returned
    would hold its core.

    Args:
      priority: 1 (lowest) to 99 (highest) real-time priority; ``None`` does nothing.
        Linux only. Needs root or ``CAP_SYS_NICE`` (or an ``rtprio`` limit in
        ``/etc/security/limits.conf``): without it, ``PermissionError`` naming what to grant.

    >>> with realtime(None):  # no-op: the default of driver.run
    ...     pass
    """
    if priority is None:
        yield
        return
    if isinstance(priority, bool) or not isinstance(priority, int) or not 1 <= priority <= 99:
        raise ValueError(f"realtime_priority must be an int in 1..99 (SCHED_FIFO) or None, got {priority!r}")
    if not hasattr(os, "sched_setscheduler"):
        raise RuntimeError("realtime priority needs Linux (os.sched_setscheduler is not available here)")
    old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError as e:
        raise PermissionError(
            f"SCHED_FIFO priority {priority} refused ({e.strerror}): run as root, grant CAP_SYS_NICE "
            "(setcap cap_sys_nice+ep on the interpreter) or set an rtprio limit in /etc/security/limits.conf"
        ) from None
    try:
        yield
    finally:
        os.sched_setscheduler(0, old_policy, old_param)


class AsyncLearner:
    """The online update beside the control loop (impure: one worker thread).

    Use with ``ControllerConfig(schedule="async")``: the control step only buffers data
    and sets ``learner.pending``. Call :meth:`exchange` once per period, after the
    command went out. It (1) swaps in the weights of a finished update, (2) if a datum
    is pending and the worker is idle, hands the worker a snapshot of the learner (JAX
    arrays are immutable, so the snapshot is free) and clears ``pending``. The update is
    :func:`dan_jax.online.update_pending` on that snapshot, so it trains on the buffer
    as it was when submitted; data kept meanwhile set ``pending`` again and are trained
    on by the next update. The swap replaces the network, optimizer state, the learner's
    PRNG key and update count; the buffer stays the controller's.

    Args:
      params: the online learner's parameters (as in the controller's params).
      dan: network shape.
      lag: swap a finished update in no earlier than this many :meth:`exchange` calls
        after it was submitted (0: as soon as it is done). With ``block=True`` it waits
        for the update at exactly that call, so replays are deterministic
        (``benchmarks/async_learning.py`` measures learning against the delay).
      block: wait for a due update instead of skipping it (replays; never on a robot).

    Exceptions raised in the worker are re-raised by the next :meth:`exchange` (or
    :meth:`finish`). Use as a context manager, or call :meth:`close`.
    """

    def __init__(
        self, params: OnlineParams = OnlineParams(), dan: DANConfig = DANConfig(), lag: int = 0, block: bool = False
    ):
        if not isinstance(lag, int) or lag < 0:
            raise ValueError(f"lag must be an int >= 0, got {lag!r}")
        self.params, self.lag, self.block = params, lag, block
        self._update = _update_fn(dan)
        # the worker is created by the first submit, i.e. by the driver's thread: under
        # driver.run(realtime_priority=...) it would inherit the real-time policy and compete
        # with the control step at its priority, so it drops back to the normal policy
        self._pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="dan-learner", initializer=_normal_policy
        )
        self._future: concurrent.futures.Future | None = None
        self._submitted = 0
        self._calls = 0
        self._false = jnp.zeros((), bool)  # made once: clearing pending allocates nothing per period
        self.submitted = 0
        self.swapped = 0
        self.rejected = 0
        self.durations: list[float] = []  # [s] wall time of each update in the worker
        self.delays: list[int] = []  # periods from submit to swap of each update
        self.losses: list[float] = []

    def warmup(self, state: ControllerState) -> None:
        """Compile the update on the state's learner (before the robot starts)."""
        jax.block_until_ready(self._update(state.learner._replace(pending=jnp.ones((), bool)), self.params))

    def _work(self, snapshot: online.OnlineState):
        t = time.perf_counter()  # impure: timing inside the worker thread
        new, applied, rejected, loss = self._update(snapshot, self.params)
        jax.block_until_ready(new)
        return new, bool(applied), bool(rejected), float(loss), time.perf_counter() - t

    #: the learner fields an update replaces (the buffer stays the controller's)
    SWAPPED = online.UPDATED_FIELDS

    def _result(self):
        new, applied, rejected, loss, dur = self._future.result()  # re-raises the worker's exception
        self._future = None
        self.durations.append(dur)
        self.delays.append(self._calls - self._submitted)
        self.losses.append(loss)
        self.rejected += int(rejected)
        self.swapped += 1
        return {k: getattr(new, k) for k in self.SWAPPED}

    def _exchange(self, state, pending: bool, learner_of, replace):
        self._calls += 1
        if self._future is not None and self._calls - self._submitted >= self.lag:
            if self.block or self._future.done():
                state = replace(state, self._result())
        if self._future is None and pending:
            self._future = self._pool.submit(self._work, learner_of(state))
            self._submitted = self._calls
            self.submitted += 1
            state = replace(state, {"pending": self._false})
            if self.block and self.lag == 0:
                state = replace(state, self._result())
        return state

    def exchange(self, state: ControllerState) -> ControllerState:
        """Swap in a finished update, submit a pending one; call once per period (impure)."""
        return self._exchange(
            state,
            bool(state.learner.pending),
            lambda s: s.learner,
            lambda s, fields: s._replace(learner=s.learner._replace(**fields)),
        )

    def exchange_packed(self, packed, step: controller.PackedStep, pending: bool):
        """:meth:`exchange` on a packed state (:class:`dan_jax.controller.PackedStep`); ``pending``
        is the step's ``info.pending`` (impure)."""
        return self._exchange(packed, bool(pending), step.learner, lambda p, fields: step.replace_learner(p, **fields))

    @property
    def busy(self) -> bool:
        return self._future is not None

    def finish(self, state: ControllerState) -> ControllerState:
        """Wait for an update in flight and swap it in (before saving a checkpoint)."""
        if self._future is not None:
            fields = self._result()
            state = state._replace(learner=state.learner._replace(**fields))
        return state

    def close(self) -> None:
        """Wait for the worker to finish and stop it (an update's result is dropped)."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


@dataclasses.dataclass
class RunStats:
    """Timing of one :func:`run` (impure measurements; wall-clock seconds)."""

    steps: int
    latency_s: np.ndarray  # (steps,) measurement arrival (read returned) -> command written
    budget_s: float
    labels: np.ndarray  # (steps,) the danger label each call delivered (NaN on the first)
    updated: np.ndarray  # (steps,) bool, the step ran a synchronous update

    @property
    def late(self) -> int:
        """Steps whose command took longer than the budget after the measurement arrived."""
        return int(np.sum(self.latency_s > self.budget_s))

    def summary(self) -> dict:
        ms = self.latency_s * 1e3
        pct = lambda q: float(np.percentile(ms, q)) if ms.size else float("nan")  # noqa: E731
        return {
            "steps": self.steps,
            "median_ms": pct(50),
            "p99_ms": pct(99),
            "p99_9_ms": pct(99.9),
            "max_ms": float(ms.max()) if ms.size else float("nan"),
            "late": self.late,
            "budget_ms": self.budget_s * 1e3,
        }


class _TreeStep:
    """:func:`dan_jax.controller.step` behind :class:`~dan_jax.controller.PackedStep`'s interface,
    on the plain state (``run(packed=False)``: the comparison for the packed state)."""

    def __init__(self, state, params, config):
        self.params, self.config = params, config
        self.pack = self.unpack = lambda s: s

    def __call__(self, state, l_ref, tension, fault=None, sensor_fault=None, wire=None):
        return controller.step(state, l_ref, tension, self.params, self.config, fault, sensor_fault, wire)

    def info(self, info):
        return jax.device_get(info)

    def learner(self, state):
        return state.learner

    def replace_learner(self, state, **fields):
        return state._replace(learner=state.learner._replace(**fields))

    def warmup(self, state, *field_sets):
        jax.block_until_ready(self(state, state.l_target, jnp.zeros_like(state.l_target)))
        jax.block_until_ready(
            self(state, state.l_target, jnp.zeros_like(state.l_target), None, jnp.ones(state.l_target.shape, bool))
        )


def run(
    robot: Robot,
    state: ControllerState,
    references: Iterable,
    n_steps: int,
    params: ControllerParams = ControllerParams(),
    config: ControllerConfig = ControllerConfig(),
    learner: AsyncLearner | None = None,
    budget_s: float | None = None,
    on_step: Callable | None = None,
    freeze_gc: bool = True,
    prewarm_s: float | None = None,
    packed: bool = True,
    realtime_priority: int | None = None,
) -> tuple[ControllerState, RunStats]:
    """The driver loop (impure: robot I/O, clock): ``n_steps`` periods of read, step, write.

    Runs :class:`dan_jax.controller.PackedStep` (the same commands as
    :func:`dan_jax.controller.step`, with the state held in a few flat buffers), compiled
    with the learner's update before ``robot.start()``, so the first period does not wait
    for XLA. After each write, and only then, the asynchronous learner exchanges weights
    and ``on_step(i, state, info)`` may log (``info``: :class:`~dan_jax.controller.StepInfo`
    as NumPy values; with ``on_step`` the state is unpacked every period, about 0.2 ms
    after the write).

    Args:
      robot: a :class:`Robot`.
      state: controller state (:func:`dan_jax.controller.init` or ``restore``).
      references: yields one (m,) ``l_ref`` [mm] per period.
      n_steps: periods to run.
      params, config: as for :func:`dan_jax.controller.step`.
      learner: required for ``config.schedule == "async"``, refused otherwise.
      budget_s: a step slower than this is counted ``late`` (default ``robot.dt``; the
        robot's own count of commands that missed its period is authoritative).
      freeze_gc: move every object alive before the loop out of the garbage collector's
        reach (``gc.freeze``) for the run: a full collection over JAX's and MuJoCo's
        object graphs can stall a period for tens of milliseconds.
      prewarm_s: [s] if set, run a throw-away step (result discarded, state untouched)
        this long before the next measurement is expected (the robot's next period end,
        estimated by :class:`PeriodClock` from the reads' arrival times, so a read that
        came late does not push the next pre-warm late too), so that the real step finds
        its code and data in the caches: on a
        host whose core idles between periods a step after 7 ms of sleep runs several
        times slower (docs/robot.md). Its readings are all marked invalid, so it keeps
        no datum and never runs an update. Costs one extra step of CPU per period;
        skipped when there is no time left for it.
      packed: run the packed step (default); ``False`` runs :func:`dan_jax.controller.step`
        on the plain state (same commands, slower dispatch: for comparison).
      realtime_priority: if set (1..99), the loop runs under :func:`realtime` at this
        priority, entered after ``robot.start()`` (a robot's own threads keep their policy).

    If the loop is stopped by an exception (Ctrl-C, a robot's ``TimeoutError``), the
    exception is re-raised carrying what was reached, so the caller can still save it:
    ``exc.controller_state`` (the state after the last completed period; with an
    :class:`AsyncLearner`, pass it to ``learner.finish`` first) and ``exc.run_stats``
    (the completed periods)::

        try:
            state, stats = driver.run(robot, state, refs, n, params, config)
        except KeyboardInterrupt as e:
            state = e.controller_state
        controller.save(folder, state, config)
    """
    if config.schedule == "async" and config.learn and learner is None:
        raise ValueError("ControllerConfig(schedule='async') needs an AsyncLearner to run the updates")
    if learner is not None and config.schedule != "async":
        raise ValueError("an AsyncLearner needs ControllerConfig(schedule='async') (the sync step updates itself)")
    with realtime(realtime_priority):  # a bad or unpermitted priority is refused now, not after compiling
        pass
    if prewarm_s is not None and not 0.0 < float(prewarm_s) < robot.dt:
        raise ValueError(f"prewarm_s must be in (0, robot.dt = {robot.dt}) [s], got {prewarm_s!r}")
    m = robot.n_muscles
    if state.l_target.shape != (m,):
        raise ValueError(f"the controller has {state.l_target.shape[0]} muscles, the robot {m}")
    budget = float(robot.dt if budget_s is None else budget_s)
    refs = iter(references)
    # compile outside the timed loop, on throw-away results
    fast = (controller.PackedStep if packed else _TreeStep)(state, params, config)
    held = fast.pack(state)  # the state as the step holds it
    fast.warmup(held, ("pending",), AsyncLearner.SWAPPED)
    if learner is not None:
        learner.warmup(state)
    lat = np.empty(n_steps)
    labels = np.full(n_steps, np.nan)
    updated = np.zeros(n_steps, bool)
    f_last = np.zeros(m, np.float32)
    all_invalid = jnp.ones((m,), bool)
    l_last = np.asarray(state.l_target, np.float32)
    wired = config.dan_input == "length+tension+wire"
    w_last = l_last if wired else None
    clock = PeriodClock(robot.dt)
    if freeze_gc:
        gc.collect()
        gc.freeze()
    done = 0  # completed periods
    robot.start()
    try:
        with realtime(realtime_priority):
            for i in range(n_steps):
                if prewarm_s is not None and clock.boundary is not None:
                    at = clock.boundary + robot.dt - prewarm_s
                    if time.perf_counter() < at:
                        wait_until(at)
                        # discarded: warms the caches. Every reading marked invalid, so it keeps no datum and
                        # never runs the (sync) update: it must end well before the measurement comes
                        jax.block_until_ready(fast(held, l_last, f_last, sensor_fault=all_invalid, wire=w_last)[1])
                f = robot.read()  # impure: blocks until the robot's period ends
                t0 = time.perf_counter()
                clock.observe(t0)
                f, w = _measurement(f, wired, m)
                l_ref = next(refs)
                held, sent, info_buffers = fast(held, l_ref, f, wire=w)
                robot.write(np.asarray(sent))  # waits for the step's result
                lat[i] = time.perf_counter() - t0
                info = fast.info(info_buffers)  # host copies, after the write
                labels[i], updated[i] = info.label, info.updated
                f_last, l_last, w_last = f, l_ref, w
                if learner is not None:
                    held = learner.exchange_packed(held, fast, info.pending)
                if on_step is not None:
                    on_step(i, fast.unpack(held), info)
                done = i + 1
    except BaseException as e:  # Ctrl-C or a robot error: the caller keeps what was learned
        e.controller_state = fast.unpack(held)
        e.run_stats = RunStats(
            steps=done, latency_s=lat[:done], budget_s=budget, labels=labels[:done], updated=updated[:done]
        )
        raise
    finally:
        robot.stop()
        if freeze_gc:
            gc.unfreeze()
    state = fast.unpack(held)
    return state, RunStats(steps=n_steps, latency_s=lat, budget_s=budget, labels=labels, updated=updated)


def _measurement(read, wired: bool, m: int):
    """``robot.read()``'s answer as ``(tension, wire lengths or None)``, checked."""
    if not wired:
        return read, None
    if not (isinstance(read, tuple) and len(read) == 2):
        raise ValueError(
            "a controller whose DAN sees the wire travel needs robot.read() to return (tension [N], "
            f"wire length [mm]), each ({m},); got {type(read).__name__}"
        )
    return read


def cpu_inline_dispatch() -> None:
    """Run jitted calls on a CPU on the calling thread, not on JAX's dispatch thread (impure: global JAX setting).

    With asynchronous dispatch (JAX's default) each call hands its computation to another
    thread; after a period of sleep that hand-off alone costs about 0.1-0.2 ms on a
    shared 2-core host (docs/robot.md). A driver waits for every result anyway, so it
    gains nothing from it. Call this before the process's first JAX computation (the
    setting is read when JAX starts its CPU backend), or set the environment variable
    ``JAX_CPU_ENABLE_ASYNC_DISPATCH=false``; the worker thread of :class:`AsyncLearner`
    then runs its update on its own thread, as before.

    Raises ``RuntimeError`` if JAX's backends are already running (the call would have no effect).
    """
    try:
        from jax._src import xla_bridge  # no public query; without it the check is skipped

        started = xla_bridge.backends_are_initialized()
    except (ImportError, AttributeError):
        started = False
    if started and jax.config.read("jax_cpu_enable_async_dispatch"):
        raise RuntimeError("cpu_inline_dispatch() must run before the first JAX computation of the process")
    jax.config.update("jax_cpu_enable_async_dispatch", False)


class PeriodClock:
    """The robot's period ends on the host's clock, estimated from when reads return (impure state).

    A measurement never arrives before its period ends, and often a little after (the
    driver's wake-up, a late call). So the estimate follows a read that comes *earlier*
    than predicted at once, and one that comes later only by ``gain`` of the difference per
    period (clock drift between robot and host). A read up to ``dt / 4`` before the
    predicted end counts as that period's; one later than that as a later period's.

    >>> c = PeriodClock(0.008); c.observe(1.0); c.observe(1.0131); round(c.boundary, 5)  # a 5-ms-late read
    1.00805
    """

    def __init__(self, dt: float, gain: float = 0.01):
        self.dt, self.gain = float(dt), float(gain)
        self.boundary: float | None = None  # [s] the estimated end of the period last read

    def observe(self, t_read: float) -> None:
        if self.boundary is None:
            self.boundary = t_read
            return
        n = max(1, int((t_read - self.boundary + 0.25 * self.dt) // self.dt))  # periods since the last read
        predicted = self.boundary + n * self.dt
        late = t_read - predicted
        self.boundary = t_read if late < 0 else predicted + self.gain * late


def wait_until(t: float) -> None:
    """Sleep until ``time.perf_counter() >= t`` (impure: clock; no busy wait, the cores are shared)."""
    while (left := t - time.perf_counter()) > 0:
        time.sleep(left)


__all__ = ["AsyncLearner", "PeriodClock", "Robot", "RunStats", "cpu_inline_dispatch", "realtime", "run", "wait_until"]
