"""Injected faults under the jitted, vmapped closed loop (toy plant): fail safe, skip, report, isolate.

One compiled loop runs 11 arms twice: without faults, and with one fault per arm
(arms 0 and 10 stay healthy) active for steps [T0, T1).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import CommandParams, OnlineParams, faults, loop
from dan_jax import testing as tp
from dan_jax.faults import Event
from dan_jax.loop import LoopConfig, LoopParams
from dan_jax.testing import assert_trees_equal, untrained_dan

GEO = tp.GEOMETRIC
M = tp.M
PARAMS = LoopParams(
    online=OnlineParams(c_diff=2.0, n_thre=5, n_max=20, batch_size=5, epochs=1), commands=CommandParams(period=0.3)
)
T0, T1, STEPS = 30, 70, 90
#: arm -> fault (kind, muscle, magnitude); arms 0 and 10 are healthy.
CASES = {
    1: (faults.SENSOR_STUCK, 0, 0.0),
    2: (faults.SENSOR_ZERO, 1, 0.0),
    3: (faults.SENSOR_SPIKE, 2, 400.0),
    4: (faults.SENSOR_NAN, 0, 0.0),
    5: (faults.SENSOR_INF, 3, 1.0),
    6: (faults.MOTOR_STUCK, -1, 0.0),
    7: (faults.MOTOR_SLOW, 0, 0.05),
    8: (faults.WIRE_SLACK, 0, 30.0),
    9: (faults.PAYLOAD, -1, 6000.0),
}
N_ARMS = 11
HEALTHY = (0, 10)
SENSOR = (1, 2, 3, 4, 5)


@pytest.fixture(scope="module")
def runs():
    plant = faults.with_faults(tp.PLANT, payload=tp.payload)
    models = tp.models(jax.random.key(1), N_ARMS)
    events = [
        Event(arm=a, start=T0, duration=T1 - T0, kind=k, muscle=mu, magnitude=mag) for a, (k, mu, mag) in CASES.items()
    ]
    faulted = faults.FaultModel(models, faults.schedule(M, events, n_arms=N_ARMS))
    healthy = faults.FaultModel(models, faults.none(N_ARMS))
    keys = jax.random.split(jax.random.key(2), N_ARMS)
    v = untrained_dan()
    init = jax.jit(jax.vmap(lambda k, m: loop.init(k, plant, GEO, v, m, PARAMS)))
    fn = loop.batched_rollout(plant, GEO, LoopConfig(record_vectors=True, record_extras=True))
    out = {}
    for name, model in (("healthy", healthy), ("faulted", faulted)):
        out[name] = jax.device_get(fn(init(keys, model), model, PARAMS, STEPS))
    assert fn.n_compiled == 1  # the fault schedule is data: one program for both runs
    return out


def arm_of(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def test_fault_reported_on_its_arm_and_steps(runs):
    """The fault code names the faulted arm's fault for exactly its steps, and nothing elsewhere."""
    code = runs["faulted"][1].fault
    for a in range(N_ARMS):
        want = np.zeros(STEPS, np.int32)
        if a in CASES:
            kind = CASES[a][0]
            want[T0:T1] = kind | (faults.READING_INVALID if kind in (faults.SENSOR_NAN, faults.SENSOR_INF) else 0)
        np.testing.assert_array_equal(code[a], want, err_msg=f"arm {a}")
    assert not np.any(runs["healthy"][1].fault)
    assert faults.names(code[4, T0]) == ["SENSOR_NAN", "READING_INVALID"]


def test_healthy_arms_bit_identical(runs):
    """Arms without a fault give bit-identical records and states with or without faults elsewhere."""
    for a in HEALTHY:
        assert_trees_equal(arm_of(runs["healthy"], a), arm_of(runs["faulted"], a), f"arm {a}")


def test_faulted_arms_identical_before_fault(runs):
    """Every faulted arm matches its healthy run bit for bit until its fault begins."""
    rec_h, rec_f = runs["healthy"][1], runs["faulted"][1]
    for a in CASES:
        for name in ("label", "p_pred", "added", "tension_max", "dl_max"):
            np.testing.assert_array_equal(
                getattr(rec_h, name)[a, :T0], getattr(rec_f, name)[a, :T0], err_msg=f"{name} arm {a}"
            )


def test_commands_finite_and_bounded(runs):
    """Every command sent is finite and its relaxation within [0, c_gain (f_clip - f_thre)]."""
    sp = PARAMS.safety
    rec = runs["faulted"][1]
    assert np.all(np.isfinite(rec.vectors["sent"])) and np.all(np.isfinite(rec.extras.applied))
    dl = rec.vectors["dl"]
    assert dl.min() >= 0.0 and dl.max() <= sp.c_gain * (sp.f_clip - sp.f_thre)


@pytest.mark.parametrize("arm", SENSOR)
def test_sensor_fault_relaxes_the_muscle(runs, arm):
    """A stuck, zeroed, spiking, NaN or inf reading relaxes that muscle (dl grows) while it lasts."""
    mu = CASES[arm][1]
    dl = runs["faulted"][1].vectors["dl"][arm, :, mu]
    assert np.all(np.diff(dl[T0:T1]) > 0), dl[T0:T1]
    assert dl[T1 - 1] > dl[T0 - 1] + 10.0


def test_learner_skips_faulted_steps(runs):
    """No datum is buffered while an arm is faulted, though the same arms keep data when healthy."""
    added = runs["faulted"][1].added
    for a in CASES:
        assert not added[a, T0:T1].any(), a
    assert all(added[a, :T0].any() for a in CASES)


def test_learner_state_stays_finite(runs):
    """Weights, BatchNorm statistics and buffers of every arm are finite after the faults."""
    learner = runs["faulted"][0].learner
    for leaf in jax.tree.leaves((learner.variables, learner.buffer_l, learner.buffer_p, learner.opt_state)):
        assert np.all(np.isfinite(leaf))
    assert int(learner.n_updates.sum()) > 0


def test_stuck_motor_holds_length(runs):
    """A stuck motor keeps applying the length of the step before the fault."""
    applied = runs["faulted"][1].extras.applied[6]
    np.testing.assert_array_equal(applied[T0:T1], np.broadcast_to(applied[T0 - 1], (T1 - T0, M)))
    assert not np.allclose(runs["faulted"][1].extras.command[6, T0:T1], applied[T0 - 1])  # commands kept moving


def test_slow_motor_is_rate_limited(runs):
    """A slow motor moves the applied length at most 0.05 mm per step."""
    applied = runs["faulted"][1].extras.applied[7, :, 0]
    assert np.abs(np.diff(applied[T0 - 1 : T1])).max() <= 0.05 + 1e-4


def test_slack_wire_carries_no_tension(runs):
    """A wire slipped out by 30 mm goes slack: its true tension drops to 0 N."""
    true = runs["faulted"][1].extras.tension_true[8, :, 0]
    assert true[T0:T1].max() == 0.0 and runs["healthy"][1].extras.tension_true[8, T0:T1, 0].max() > 0.0


def test_payload_raises_tension_and_safety_answers(runs):
    """A sudden payload raises the true tension and the safety mechanism relaxes more."""
    th = runs["healthy"][1].extras.tension_true[9, T0:T1].max()
    tf = runs["faulted"][1].extras.tension_true[9, T0:T1].max()
    assert tf > th + 50.0 and tf > PARAMS.safety.f_thre
    assert runs["faulted"][1].dl_max[9, T0:T1].max() > runs["healthy"][1].dl_max[9, T0:T1].max()


def test_without_faults_the_wrapper_is_transparent():
    """With no fault active, the wrapped plant returns exactly the inner plant's steps."""
    plant = faults.with_faults(tp.PLANT, payload=tp.payload)
    model = tp.models(jax.random.key(3), 1)
    model = jax.tree.map(lambda x: x[0], model)
    cmds = 300.0 + 20.0 * jax.random.normal(jax.random.key(4), (40, M))
    keys = jax.random.split(jax.random.key(5), 40)

    def run(p, mdl):
        def body(s, x):
            s, meas = p.step(x[0], x[1], s, mdl)
            return s, (meas.tension, meas.theta)

        return jax.lax.scan(body, p.init(jax.random.key(6), mdl), (keys, cmds))[1]

    plain = jax.jit(lambda: run(tp.PLANT, model))()
    wrapped = jax.jit(lambda: run(plant, faults.FaultModel(model, faults.none())))()
    for a, b in zip(plain, wrapped):
        np.testing.assert_array_equal(a, b)


def test_random_faults_are_seeded_episodes():
    """Random faults start at the given rate, last `duration` steps, and repeat with the seed."""
    plant = faults.with_faults(tp.PLANT)
    fp = faults.random({"SENSOR_NAN": 0.05, "WIRE_SLACK": 0.05}, duration=7, n_arms=8)
    model = faults.FaultModel(tp.models(jax.random.key(7), 8), fp)

    @jax.jit
    def run(seed):
        keys = jax.random.split(jax.random.key(seed), (200, 8))

        def body(s, k):
            s, meas = jax.vmap(plant.step, in_axes=(0, None, 0, 0))(k, jnp.full(M, 300.0), s, model)
            return s, meas.extras.fault

        s0 = jax.vmap(plant.init)(jax.random.split(jax.random.key(0), 8), model)
        return jax.lax.scan(body, s0, keys)[1].T

    code = np.asarray(run(1))
    np.testing.assert_array_equal(code, np.asarray(run(1)))
    assert not np.array_equal(code, np.asarray(run(2)))
    nan = (code & faults.SENSOR_NAN) > 0
    assert 0 < nan.mean() < 0.7 and not (code & ~(faults.SENSOR_NAN | faults.WIRE_SLACK)).any()
    for row in nan:  # episodes last 7 steps; one may start right after another ends
        pieces = np.split(row, np.flatnonzero(np.diff(row.astype(int))) + 1)
        assert all(len(r) % 7 == 0 for r in pieces[:-1] if r[0])


def test_schedule_rejects_bad_events():
    """Unknown kinds, muscles out of range and arms out of range are refused by name."""
    with pytest.raises(ValueError, match="kind"):
        faults.schedule(M, [Event(start=0, kind=3)])
    with pytest.raises(ValueError, match="muscle"):
        faults.schedule(M, [Event(start=0, kind=faults.SENSOR_NAN, muscle=M)])
    with pytest.raises(ValueError, match="arm"):
        faults.schedule(M, [Event(start=0, kind=faults.SENSOR_NAN, arm=5)], n_arms=2)
    with pytest.raises(ValueError, match="PAYLOAD"):
        faults.random({"PAYLOAD": 0.1})
