"""The impure side: the asynchronous learner and the real-time driver loop (deadline accounting)."""

import os
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import CommandParams, OnlineParams, PretrainParams, controller, driver, loop, network, pretrain
from dan_jax import testing as tp
from dan_jax.controller import ControllerConfig
from dan_jax.loop import LoopConfig, LoopParams
from sims.mjc import RealTimeArm

GEO = tp.GEOMETRIC
M = GEO.n_muscles
PARAMS = LoopParams(online=OnlineParams(c_diff=2.0, n_thre=3), commands=CommandParams(period=0.4))
ASYNC = ControllerConfig(schedule="async")


@pytest.fixture(scope="module")
def dan():
    return jax.jit(lambda k: pretrain.pretrain(k, GEO, PretrainParams(n_samples=1000, epochs=5))[0])(jax.random.key(0))


@pytest.fixture(scope="module")
def stream(dan):
    """l_ref and the tensions they produced on a toy arm that is often in danger."""
    m = tp.models(jax.random.key(1), 1)
    model = jax.tree.map(lambda x: x[0], {**m, "limit": jnp.array([[0.5, 0.6]])})
    s0 = loop.init(jax.random.key(5), tp.PLANT, GEO, dan, model, PARAMS)
    cfg = LoopConfig(learn=False, record_vectors=True)
    _, rec = jax.jit(loop.make_rollout(tp.PLANT, GEO, cfg), static_argnums=3)(s0, model, PARAMS, 200)
    return np.asarray(rec.vectors["l_ref"]), np.asarray(rec.vectors["tension"]), np.asarray(s0.l_sent)


def replay_async(dan, stream, learner, n=200):
    l_refs, tensions, l0 = stream
    state = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
    for t in range(n):
        f = np.zeros(M, np.float32) if t == 0 else tensions[t - 1]
        state, _, info = controller.step(state, l_refs[t], f, PARAMS, ASYNC)
        assert not bool(info.updated)  # the step itself never trains
        state = learner.exchange(state)
    return learner.finish(state)


def test_async_learner_trains_off_the_step_with_a_deterministic_lag(dan, stream):
    """With block=True every update is swapped in exactly `lag` periods after it was submitted."""
    with driver.AsyncLearner(PARAMS.online, lag=3, block=True) as learner:
        state = replay_async(dan, stream, learner)
    assert learner.submitted >= 3 and learner.swapped == learner.submitted
    assert learner.delays[:-1] == [3] * (len(learner.delays) - 1)  # the last one is drained by finish()
    assert int(state.learner.n_updates) == learner.swapped - learner.rejected
    assert not bool(state.learner.pending)
    changed = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state.learner.variables), jax.tree.leaves(dan))]
    assert any(changed)


def test_async_result_equals_update_pending_on_the_snapshot(dan, stream):
    """The swapped-in network is online.update_pending of the learner as it was when submitted."""
    from dan_jax import online

    l_refs, tensions, l0 = stream
    state = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
    t = 0
    while not bool(state.learner.pending):
        state, _, _ = controller.step(state, l_refs[t], np.zeros(M) if t == 0 else tensions[t - 1], PARAMS, ASYNC)
        t += 1
    want, *_ = online.update_pending(state.learner, PARAMS.online)
    with driver.AsyncLearner(PARAMS.online, lag=0, block=True) as learner:
        got = learner.exchange(state)
    for a, b in zip(jax.tree.leaves(got.learner.variables), jax.tree.leaves(want.variables)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(got.learner.buffer_l, state.learner.buffer_l)  # the buffer stays the controller's


def test_exchange_never_waits_for_the_worker(dan, stream):
    """While an update is in flight, exchange returns at once and keeps the current network."""
    release = threading.Event()
    learner = driver.AsyncLearner(PARAMS.online)
    real = learner._update

    def held(s, p):  # a slow update: holds the worker until the test lets it go
        if not release.wait(timeout=30):
            raise TimeoutError("never released")
        return real(s, p)

    learner._update = held
    l_refs, tensions, l0 = stream
    state = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
    t = 0
    while not learner.busy:
        state, _, _ = controller.step(state, l_refs[t], np.zeros(M) if t == 0 else tensions[t - 1], PARAMS, ASYNC)
        state = learner.exchange(state)
        t += 1
    before = state.learner.variables
    for _ in range(5):  # periods go on while the worker is held
        state = learner.exchange(state)
        assert learner.busy and state.learner.variables is before
    release.set()
    state = learner.finish(state)
    assert learner.swapped == 1 and state.learner.variables is not before
    learner.close()


def test_worker_exception_surfaces_to_the_caller(dan, stream):
    """An exception in the worker is raised by the next exchange, not lost in the thread."""
    learner = driver.AsyncLearner(PARAMS.online, lag=1)

    def broken(s, p):
        raise RuntimeError("update failed")

    learner._update = broken
    state = controller.init(jax.random.key(2), dan, M, PARAMS)
    state = state._replace(learner=state.learner._replace(pending=jnp.ones((), bool)))
    state = learner.exchange(state)  # submits
    while not learner._future.done():
        time.sleep(0.001)
    with pytest.raises(RuntimeError, match="update failed"):
        learner.exchange(state)
    learner.close()
    with pytest.raises(RuntimeError):  # closed: no more submissions
        learner.exchange(state)


class FakePhysics:
    """A plant for the real-time thread without MuJoCo: tension 20 N, command echoed."""

    def __init__(self):
        self.wire = np.full(M, 300.0)
        self.theta = np.zeros(2)

    def step(self, cmd):
        self.wire = np.asarray(cmd)
        return np.full(M, 20.0)

    def measured_length(self):
        return self.wire + 0.0


def test_realtime_loop_counts_missed_deadlines(dan, stream):
    """Commands delayed on purpose past the period are counted by the robot as missed."""
    l_refs, _, l0 = stream
    robot = RealTimeArm(FakePhysics(), dt=0.008, l_initial=l0)
    state = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
    slow = {60, 120}

    def on_step(i, state, info):  # after the write: the next command comes 3 periods late
        if i in slow:
            time.sleep(0.024)

    n = 180
    with driver.AsyncLearner(PARAMS.online) as learner:
        state, stats = driver.run(robot, state, iter(l_refs), n, PARAMS, ASYNC, learner=learner, on_step=on_step)
    assert stats.steps == n and int(state.t) == n and np.all(np.isfinite(stats.latency_s))
    assert robot.missed >= 2 * len(slow)  # each stall leaves at least two boundaries without a new command
    assert robot.skipped_reads >= len(slow)  # and the driver then reads only the newest measurement
    assert robot.periods >= n
    summary = stats.summary()
    assert summary["steps"] == n and summary["max_ms"] >= summary["p99_ms"] >= summary["median_ms"] > 0


def test_realtime_arm_reads_the_wire_for_a_wire_controller(dan, stream):
    """RealTimeArm(wire=True) measures (tension, wire length): a wire controller runs on it, each length the
    command the arm was last given."""
    l_refs, _, l0 = stream
    robot = RealTimeArm(FakePhysics(), dt=0.008, l_initial=l0, wire=True)
    config = ControllerConfig(dan_input="length+tension+wire", learn=False)
    state = controller.init(jax.random.key(2), network.with_wire(network.with_tension(dan)), M, PARAMS, l_current=l0)
    lengths = []
    state, stats = driver.run(
        robot, state, iter(l_refs), 20, PARAMS, config, on_step=lambda i, s, info: lengths.append(np.asarray(s.w_prev))
    )
    assert stats.steps == 20 and np.all(np.isfinite(np.stack(lengths)))
    assert not np.allclose(lengths[-1], 300.0)  # FakePhysics starts at 300 mm; the lengths follow the commands


def test_run_refuses_mismatched_schedules(dan):
    robot = RealTimeArm(FakePhysics())
    state = controller.init(jax.random.key(2), dan, M, PARAMS)
    with pytest.raises(ValueError, match="needs an AsyncLearner"):
        driver.run(robot, state, iter([]), 1, PARAMS, ASYNC)
    with driver.AsyncLearner(PARAMS.online) as learner, pytest.raises(ValueError, match="schedule='async'"):
        driver.run(robot, state, iter([]), 1, PARAMS, ControllerConfig(), learner=learner)


def test_packed_exchange_equals_exchange(dan, stream):
    """The driver's packed state with exchange_packed learns exactly what exchange does on the state."""
    l_refs, tensions, l0 = stream
    with driver.AsyncLearner(PARAMS.online, lag=2, block=True) as learner:
        want = replay_async(dan, stream, learner)
    state = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
    fast = controller.PackedStep(state, PARAMS, ASYNC)
    packed = fast.pack(state)
    with driver.AsyncLearner(PARAMS.online, lag=2, block=True) as learner:
        for t in range(200):
            f = np.zeros(M, np.float32) if t == 0 else tensions[t - 1]
            packed, _, info = fast(packed, l_refs[t], f)
            packed = learner.exchange_packed(packed, fast, fast.info(info).pending)
        got = learner.finish(fast.unpack(packed))
        assert learner.swapped >= 3
    tp.assert_trees_equal(got, want)


class ListRobot:
    """A robot answering at once with recorded tensions, keeping every command (no clock)."""

    def __init__(self, tensions, dt=0.004):
        self.tensions, self.dt, self.n_muscles = tensions, dt, tensions.shape[1]
        self.i, self.sent = 0, []

    def start(self):
        pass

    def stop(self):
        pass

    def read(self, timeout=1.0):
        f = np.zeros(self.n_muscles, np.float32) if self.i == 0 else self.tensions[self.i - 1]
        self.i += 1
        return f

    def write(self, lengths):
        self.sent.append(np.array(lengths))


def test_prewarm_and_packing_change_no_command(dan, stream):
    """driver.run with prewarm_s, or on the plain state, sends the same commands and ends in the same state."""
    l_refs, tensions, l0 = stream
    runs = []
    for prewarm, packed in ((None, True), (0.002, True), (None, False)):
        robot = ListRobot(tensions)
        state = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
        state, stats = driver.run(
            robot, state, iter(l_refs), 60, PARAMS, ControllerConfig(), prewarm_s=prewarm, packed=packed
        )
        runs.append((np.stack(robot.sent), state))
    assert int(runs[0][1].learner.n_updates) >= 1
    for sent, state in runs[1:]:  # pre-warmed, and the plain state (controller.step)
        np.testing.assert_array_equal(sent, runs[0][0])
        tp.assert_trees_equal(state, runs[0][1])
    with pytest.raises(ValueError, match="prewarm_s"):
        driver.run(ListRobot(tensions), state, iter(l_refs), 1, PARAMS, ControllerConfig(), prewarm_s=0.01)


class WireRobot(ListRobot):
    """A ListRobot whose encoders read back the last command written (an ideal winding motor)."""

    def __init__(self, tensions, l0):
        super().__init__(tensions)
        self.length = np.asarray(l0, np.float32)

    def read(self, timeout=1.0):
        return super().read(timeout), self.length

    def write(self, lengths):
        super().write(lengths)
        self.length = np.array(lengths, np.float32)


def test_wire_controller_reads_tension_and_length(dan, stream):
    """With a wire DAN, driver.run passes robot.read()'s (tension, length) to the step; a bare tension is refused."""
    l_refs, tensions, l0 = stream
    config = ControllerConfig(dan_input="length+tension+wire", modify=True)
    v = network.with_wire(network.with_tension(dan))
    robot = WireRobot(tensions, l0)
    state = controller.init(jax.random.key(2), v, M, PARAMS, l_current=l0)
    got, _ = driver.run(robot, state, iter(l_refs), 40, PARAMS, config)
    want, w = state, np.asarray(l0, np.float32)
    for t in range(40):
        f = np.zeros(M, np.float32) if t == 0 else tensions[t - 1]
        want, sent, _ = controller.step(want, l_refs[t], f, PARAMS, config, wire=w)
        np.testing.assert_array_equal(robot.sent[t], sent)
        w = np.asarray(sent)
    tp.assert_trees_equal(got, want)
    with pytest.raises(ValueError, match="robot.read"):
        driver.run(ListRobot(tensions), state, iter(l_refs), 2, PARAMS, config)


def _fifo_permitted() -> bool:
    try:
        with driver.realtime(1):
            return True
    except (PermissionError, RuntimeError):
        return False


needs_fifo = pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO needs Linux and root or CAP_SYS_NICE")


class PolicyRobot(ListRobot):
    """A ListRobot that notes the scheduling policy of the thread calling ``read``."""

    def read(self, timeout=1.0):
        self.policies = getattr(self, "policies", []) + [os.sched_getscheduler(0)]
        return super().read(timeout)


@needs_fifo
def test_realtime_priority_runs_the_loop_under_fifo_and_restores_the_policy(dan, stream):
    """driver.run(realtime_priority=...) reads under SCHED_FIFO, sends the same commands, and restores the policy."""
    l_refs, tensions, l0 = stream
    before = os.sched_getscheduler(0)
    runs = []
    for prio in (None, 10):
        robot = PolicyRobot(tensions)
        state = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
        state, _ = driver.run(robot, state, iter(l_refs), 40, PARAMS, ControllerConfig(), realtime_priority=prio)
        runs.append((robot, state))
    assert set(runs[0][0].policies) == {before} and set(runs[1][0].policies) == {os.SCHED_FIFO}
    assert os.sched_getscheduler(0) == before
    np.testing.assert_array_equal(np.stack(runs[1][0].sent), np.stack(runs[0][0].sent))
    tp.assert_trees_equal(runs[1][1], runs[0][1])


@needs_fifo
def test_async_worker_drops_the_real_time_policy(dan, stream):
    """The learner's worker, started by a real-time driver, trains under the normal policy."""
    l_refs, tensions, l0 = stream
    state = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
    with driver.AsyncLearner(PARAMS.online) as learner:
        driver.run(ListRobot(tensions), state, iter(l_refs), 80, PARAMS, ASYNC, learner=learner, realtime_priority=10)
        assert learner.submitted >= 1
        workers = [t for t in threading.enumerate() if t.name.startswith("dan-learner")]
        assert workers and all(os.sched_getscheduler(t.native_id) == os.SCHED_OTHER for t in workers)


@pytest.mark.parametrize("prio", [0, 100, -1, 1.5, True, "10"])
def test_run_refuses_a_bad_realtime_priority(dan, stream, prio):
    """realtime_priority outside 1..99 or not an int is refused before anything runs."""
    _, tensions, _ = stream
    state = controller.init(jax.random.key(2), dan, M, PARAMS)
    robot = ListRobot(tensions)
    with pytest.raises(ValueError, match="realtime_priority"):
        driver.run(robot, state, iter([]), 1, PARAMS, ControllerConfig(), realtime_priority=prio)
    assert robot.i == 0


class InterruptedRobot(ListRobot):
    """Ctrl-C arrives while the driver waits for the measurement of period `at`."""

    def __init__(self, tensions, at):
        super().__init__(tensions)
        self.at = at

    def read(self, timeout=1.0):
        if self.i == self.at:
            raise KeyboardInterrupt
        return super().read(timeout)


def test_interrupted_run_hands_back_the_state_it_reached(dan, stream):
    """Ctrl-C inside driver.run re-raises with the state after the last completed period, as an uninterrupted run of that length ends."""
    l_refs, tensions, l0 = stream
    state0 = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
    with pytest.raises(KeyboardInterrupt) as caught:
        driver.run(InterruptedRobot(tensions, at=90), state0, iter(l_refs), 150, PARAMS, ControllerConfig())
    got, stats = caught.value.controller_state, caught.value.run_stats
    want, _ = driver.run(ListRobot(tensions), state0, iter(l_refs), 90, PARAMS, ControllerConfig())
    assert int(got.t) == 90 and stats.steps == 90 and stats.latency_s.shape == (90,)
    assert int(want.learner.n_updates) >= 1
    tp.assert_trees_equal(got, want)


def test_prewarm_step_never_learns(dan, stream):
    """The pre-warm call (every reading marked invalid) keeps no datum and never updates, even where the real step does."""
    l_refs, tensions, l0 = stream
    state = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
    fast = controller.PackedStep(state, PARAMS, ControllerConfig())
    packed = fast.pack(state)
    checked = 0
    for t in range(200):
        f = np.zeros(M, np.float32) if t == 0 else tensions[t - 1]
        warm = fast.info(fast(packed, l_refs[t], f, sensor_fault=jnp.ones(M, bool))[2])
        packed, _, info = fast(packed, l_refs[t], f)
        assert not warm.added and not warm.updated
        checked += bool(fast.info(info).updated)
    assert checked >= 3  # the real step updated at some of these states


def test_period_clock_does_not_follow_a_late_read():
    """A read 5 ms late moves the period estimate by only the drift gain, so the next pre-warm stays on time."""
    c = driver.PeriodClock(0.008, gain=0.01)
    c.observe(1.0)
    c.observe(1.0 + 0.008 + 0.005)
    assert c.boundary == pytest.approx(1.008 + 0.01 * 0.005)


def test_period_clock_follows_an_earlier_read_and_skipped_periods():
    """A read before the predicted end sets the estimate; a read after skipped periods lands on its own period."""
    c = driver.PeriodClock(0.008)
    c.observe(1.0)
    c.observe(1.0075)  # 0.5 ms before the predicted end: the period ends earlier than thought
    assert c.boundary == pytest.approx(1.0075)
    c.observe(1.0075 + 3 * 0.008 + 0.001)  # two periods skipped, read 1 ms late
    assert c.boundary == pytest.approx(1.0075 + 3 * 0.008 + 0.01 * 0.001)


def test_cpu_inline_dispatch_refuses_once_jax_has_started():
    """After the first JAX computation the setting can no longer take effect: a clear RuntimeError."""
    jnp.zeros(1).block_until_ready()
    if not jax.config.read("jax_cpu_enable_async_dispatch"):
        pytest.skip("this process already runs with inline dispatch")
    with pytest.raises(RuntimeError, match="before the first JAX computation"):
        driver.cpu_inline_dispatch()


def host_async(dan, stream, lag, n=200):
    """The controller and a blocking AsyncLearner on the host: the stream the learner saw, and its end."""
    l_refs, tensions, l0 = stream
    state = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=l0)
    xs, labels, added, snaps = [], [], [], {}
    with driver.AsyncLearner(PARAMS.online, lag=lag, block=True) as learner:
        for t in range(n):
            f = np.zeros(M, np.float32) if t == 0 else tensions[t - 1]
            state, _, info = controller.step(state, l_refs[t], f, PARAMS, ASYNC)
            state = learner.exchange(state)
            xs.append(np.asarray(info.l_target))
            labels.append(float(info.label))
            added.append(bool(info.added))
            snaps[t] = state.learner.variables  # after t data: datum t - 1 is learned in call t
        state = learner.finish(state)
    # datum j = (l_target of call j, its label, read in call j + 1)
    return np.stack(xs[:-1]), np.asarray(labels[1:], np.float32), np.asarray(added[1:]), snaps, state, learner


@pytest.fixture(scope="module")
def async_pairs(dan, stream):
    """Host loop and replay.replay_async for lags 0, 1 and 3 on the same stream."""
    from dan_jax import replay

    lags = (0, 1, 3)
    hosts = [host_async(dan, stream, lag) for lag in lags]
    x, p = hosts[0][0], hosts[0][1]
    s0 = controller.init(jax.random.key(2), dan, M, PARAMS, l_current=stream[2]).learner
    fn = jax.jit(
        jax.vmap(lambda lag: replay.replay_async(s0, x, p, (0, 60, 120, len(p)), PARAMS.online, lag, window=16))
    )
    return hosts, fn(jnp.asarray(lags)), lags


def test_replay_async_keeps_the_host_loops_data(async_pairs):
    """replay_async keeps a datum exactly where the controller under the AsyncLearner kept one, for every lag."""
    hosts, rep, lags = async_pairs
    for i, (h, lag) in enumerate(zip(hosts, lags)):
        np.testing.assert_array_equal(np.asarray(rep.kept[i]), h[2], err_msg=f"lag {lag}")
        assert int(rep.swapped[i].sum()) == h[5].swapped, lag
        assert h[5].swapped >= 3


def test_replay_async_learns_the_host_loops_network(async_pairs):
    """Its snapshots and final learner are the host loop's (same updates on the same buffers)."""
    hosts, rep, lags = async_pairs
    for i, (h, lag) in enumerate(zip(hosts, lags)):
        for j, s in enumerate((0, 60, 120, len(h[1]))):
            for a, b in zip(jax.tree.leaves(rep.snapshots), jax.tree.leaves(h[3][s])):
                np.testing.assert_allclose(np.asarray(a[i, j]), np.asarray(b), rtol=1e-5, atol=1e-6, err_msg=f"{lag}")
        for a, b in zip(jax.tree.leaves(rep.state.variables), jax.tree.leaves(h[4].learner.variables)):
            np.testing.assert_allclose(np.asarray(a[i]), np.asarray(b), rtol=1e-5, atol=1e-6)
        assert int(rep.state.n_updates[i]) == int(h[4].learner.n_updates)


def test_replay_async_lag_changes_learning(async_pairs):
    """The lag is not ignored: a longer delay gives another network (the test above would pass trivially otherwise)."""
    _, rep, _ = async_pairs
    a, b = (np.asarray(jax.tree.leaves(rep.state.variables)[0][i]) for i in (0, 2))
    assert not np.array_equal(a, b)
