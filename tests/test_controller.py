"""The driver-side controller: the closed loop's commands, bit for bit, from replayed measurements."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import CommandParams, OnlineParams, PretrainParams, controller, faults, loop, network, pretrain
from dan_jax import testing as tp
from dan_jax.controller import ControllerConfig
from dan_jax.loop import LoopConfig, LoopParams

GEO = tp.GEOMETRIC
PARAMS = LoopParams(online=OnlineParams(c_diff=2.0, n_thre=3), commands=CommandParams(period=0.4))
T = 300


@pytest.fixture(scope="module")
def dan():
    return jax.jit(lambda k: pretrain.pretrain(k, GEO, PretrainParams(n_samples=2000, epochs=20))[0])(jax.random.key(0))


def closed_loop(dan, modify: bool, seed: int = 5, dan_input: str = "length"):
    """One toy arm in the jitted closed loop, its vectors recorded."""
    m = tp.models(jax.random.key(1), 1)
    # actual limits well inside the model's: danger is frequent, so the learner keeps data and updates
    model = jax.tree.map(lambda x: x[0], {**m, "limit": jnp.array([[0.5, 0.6]])})
    key = jax.random.key(seed)
    s0 = loop.init(key, tp.PLANT, GEO, dan, model, PARAMS)
    cfg = LoopConfig(modify=modify, record_vectors=True, dan_input=dan_input)
    s, rec = jax.jit(loop.make_rollout(tp.PLANT, GEO, cfg), static_argnums=3)(s0, model, PARAMS, T)
    return key, s0, s, jax.device_get(rec)


@pytest.fixture(scope="module")
def plain_run(dan):
    """The closed loop without modification (shared: compiling it costs most of this module's time)."""
    return closed_loop(dan, False)


def wire_at(s0, rec, config, t):
    """The wire lengths call ``t`` gets: the loop's measured length after command ``t - 1`` (None
    for a controller without the wire input); before any command, the arm's initial lengths."""
    if config.dan_input != "length+tension+wire":
        return None
    return np.asarray(s0.l_sent) if t == 0 else rec.vectors["length"][t - 1]


def replay(dan, key, s0, rec, config, n=None):
    """Feed the controller the loop's l_ref and, one call later, the tension (and wire length)
    each command produced."""
    k_learn = jax.random.split(key, 4)[2]  # the learner's key in loop.init
    state = controller.init(k_learn, dan, GEO.n_muscles, PARAMS, l_current=s0.l_sent)
    chex.clear_trace_counter()  # the counter is per function code, shared by every config
    fn = jax.jit(chex.assert_max_traces(controller.make_step(config), n=1))
    v = rec.vectors
    sent, infos = [], []
    n = T if n is None else n
    for t in range(n):
        f = np.zeros(GEO.n_muscles, np.float32) if t == 0 else v["tension"][t - 1]
        state, out, info = fn(state, v["l_ref"][t], f, PARAMS, None, None, wire_at(s0, rec, config, t))
        sent.append(np.asarray(out))
        infos.append(jax.device_get(info))
    return state, np.stack(sent), infos, fn


@pytest.mark.parametrize(
    "modify,dan_input",
    [(False, "length"), (True, "length"), (True, "length+tension"), (True, "length+tension+wire")],
)
def test_commands_bit_identical_to_closed_loop(dan, plain_run, modify, dan_input):
    """Same commands, same labels, same learner as loop.make_step, on the plant's measurements replayed."""
    if dan_input in loop.READING_INPUTS:
        dan = network.with_tension(dan)
    if dan_input == "length+tension+wire":
        dan = wire_dan(dan)
    key, s0, s_loop, rec = closed_loop(dan, True, dan_input=dan_input) if modify else plain_run
    assert rec.updated.sum() >= 3, "the run must exercise online updates"
    if modify:
        assert rec.modified.any()
    state, sent, infos, fn = replay(dan, key, s0, rec, ControllerConfig(modify=modify, dan_input=dan_input))
    if dan_input == "length+tension+wire":
        travel = rec.vectors["sent"][1:] - rec.vectors["length"][:-1]  # [mm] each command from the last length
        assert np.ptp(travel) > 0.1, "the travel must vary"
    np.testing.assert_array_equal(sent, rec.vectors["sent"])
    labels = np.array([i.label for i in infos])
    assert np.isnan(labels[0])
    np.testing.assert_array_equal(labels[1:], rec.label[:-1])
    np.testing.assert_array_equal([i.updated for i in infos][1:], rec.updated[:-1])
    # one more reading labels the last command; the learner then equals the loop's
    config = ControllerConfig(modify=modify, dan_input=dan_input)
    state, _, _ = fn(
        state, rec.vectors["l_ref"][-1], rec.vectors["tension"][-1], PARAMS, None, None, wire_at(s0, rec, config, T)
    )
    chex.assert_trees_all_equal(state.learner, s_loop.learner)
    chex.assert_trees_all_equal(state.safety, s_loop.safety)
    # the packed step (driver.run's) gives the same commands and, unpacked, the same state
    packed_state, packed_sent, packed_labels = replay_packed(
        dan, key, s0, rec, ControllerConfig(modify=modify, dan_input=dan_input)
    )
    np.testing.assert_array_equal(packed_sent, rec.vectors["sent"])
    np.testing.assert_array_equal(packed_labels, labels)
    chex.assert_trees_all_equal(packed_state, state)


def replay_packed(dan, key, s0, rec, config):
    """replay() through controller.PackedStep, plus the reading that labels the last command."""
    k_learn = jax.random.split(key, 4)[2]
    state = controller.init(k_learn, dan, GEO.n_muscles, PARAMS, l_current=s0.l_sent)
    fast = controller.PackedStep(state, PARAMS, config)
    packed = fast.pack(state)
    v = rec.vectors
    sent, labels = [], []
    for t in range(T + 1):
        f = np.zeros(GEO.n_muscles, np.float32) if t == 0 else v["tension"][t - 1]
        packed, out, info = fast(packed, v["l_ref"][min(t, T - 1)], f, wire=wire_at(s0, rec, config, t))
        if t < T:
            sent.append(np.asarray(out))
            labels.append(fast.info(info).label)
    return fast.unpack(packed), np.stack(sent), np.array(labels)


def wire_dan(dan_f):
    """A wire DAN whose travel weights are not zero, so the travel changes its predictions."""
    v = network.with_wire(dan_f)
    k = v["params"]
    kernel = k["Dense_0"]["kernel"]
    m = GEO.n_muscles
    bump = 0.5 * jax.random.normal(jax.random.key(3), kernel[2 * m :].shape)
    return {**v, "params": {**k, "Dense_0": {**k["Dense_0"], "kernel": kernel.at[2 * m :].set(bump)}}}


def test_wire_controller_refuses_a_missing_or_unwanted_wire(dan):
    """A wire DAN's step needs wire= of shape (m,); the other controllers refuse one."""
    m = GEO.n_muscles
    wired = ControllerConfig(dan_input="length+tension+wire")
    s = controller.init(
        jax.random.key(0), network.with_wire(network.with_tension(dan)), m, PARAMS, l_current=jnp.full(m, 0.5)
    )
    with pytest.raises(ValueError, match="wire="):
        controller.step(s, jnp.full(m, 0.5), jnp.zeros(m), PARAMS, wired)
    with pytest.raises(ValueError, match="wire must have shape"):
        controller.step(s, jnp.full(m, 0.5), jnp.zeros(m), PARAMS, wired, wire=jnp.zeros(m + 1))
    plain = controller.init(jax.random.key(0), dan, m, PARAMS)
    with pytest.raises(ValueError, match="wire="):
        controller.step(plain, jnp.full(m, 0.5), jnp.zeros(m), PARAMS, wire=jnp.zeros(m))
    with pytest.raises(ValueError, match="3m-input"):
        controller.step(s, jnp.full(m, 0.5), jnp.zeros(m), PARAMS, ControllerConfig(dan_input="length+tension"))


def test_nan_wire_length_keeps_the_last(dan):
    """A non-finite wire length is that muscle's last finite one: the same command, never a NaN."""
    m = GEO.n_muscles
    wired = ControllerConfig(dan_input="length+tension+wire", modify=True, learn=False)
    v = wire_dan(network.with_tension(dan))
    s0 = controller.init(jax.random.key(0), v, m, PARAMS, l_current=jnp.full(m, 0.5))
    s1, _, _ = controller.step(s0, jnp.full(m, 0.5), jnp.zeros(m), PARAMS, wired, wire=jnp.full(m, 0.49))
    bad = jnp.full(m, 0.49).at[0].set(jnp.nan)
    s_nan, sent_nan, _ = controller.step(s1, jnp.full(m, 0.52), jnp.zeros(m), PARAMS, wired, wire=bad)
    _, sent, _ = controller.step(s1, jnp.full(m, 0.52), jnp.zeros(m), PARAMS, wired, wire=jnp.full(m, 0.49))
    np.testing.assert_array_equal(sent_nan, sent)
    assert np.all(np.isfinite(np.asarray(s_nan.w_prev)))
    # with nothing known (no l_current, NaN readings) the travel is zero, not NaN
    s = controller.init(jax.random.key(0), v, m, PARAMS)
    _, sent, info = controller.step(s, jnp.full(m, 0.5), jnp.zeros(m), PARAMS, wired, wire=jnp.full(m, jnp.nan))
    assert bool(info.ok) and np.isfinite(float(info.p_pred))


def test_async_schedule_buffers_without_updating(dan, plain_run):
    """schedule='async' keeps the same data as 'sync' would first, but never updates inside the step."""
    key, s0, _, rec = plain_run
    state, sent, infos, _ = replay(dan, key, s0, rec, ControllerConfig(schedule="async"), n=120)
    assert not any(i.updated for i in infos)
    assert any(i.pending for i in infos)
    chex.assert_trees_all_equal(state.learner.variables, dan)
    np.testing.assert_array_equal(sent, rec.vectors["sent"][:120])  # modify off: commands do not depend on the DAN


def test_nan_tension_relaxes_and_is_not_learned(dan):
    """A NaN reading relaxes its muscle, flags READING_INVALID, gives no datum and never a NaN command."""
    cfg = ControllerConfig()
    l0 = jnp.full((GEO.n_muscles,), 300.0)
    s = controller.init(jax.random.key(0), dan, GEO.n_muscles, PARAMS, l_current=l0)
    s, _, _ = controller.step(s, l0, jnp.zeros(GEO.n_muscles), PARAMS, cfg)
    f = jnp.array([jnp.nan, 10.0, 10.0, 10.0])
    s, sent, info = controller.step(s, l0 + 1.0, f, PARAMS, cfg)
    assert bool(jnp.all(jnp.isfinite(sent))) and bool(info.ok)
    assert float(sent[0]) > 301.0 and float(sent[1]) == 301.0  # relaxed only where the reading is bad
    assert int(info.fault) & faults.READING_INVALID
    assert not bool(info.added) and int(s.learner.count) == 0


def test_flagged_reading_relaxes_and_is_not_learned(dan):
    """A reading the driver flags (sensor_fault, no fault code) relaxes its muscle and gives no datum."""
    cfg = ControllerConfig()
    l0 = jnp.full((GEO.n_muscles,), 300.0)
    f = jnp.array([250.0, 10.0, 10.0, 10.0])  # over f_thre: a danger label the learner would keep
    added = []
    for flags in (None, jnp.array([False, True, False, False])):
        s = controller.init(jax.random.key(0), dan, GEO.n_muscles, PARAMS, l_current=l0)
        s, _, _ = controller.step(s, l0, jnp.zeros(GEO.n_muscles), PARAMS, cfg)
        s, sent, info = controller.step(s, l0 + 1.0, f, PARAMS, cfg, sensor_fault=flags)
        added.append(bool(info.added))
        if flags is not None:
            assert float(sent[1]) > 301.0 and bool(jnp.all(jnp.isfinite(sent)))  # relaxed where flagged
    assert added == [True, False]


def test_nan_command_holds_previous_target(dan):
    """A non-finite l_ref holds the last target (COMMAND_INVALID), even on the first call."""
    l0 = jnp.full((GEO.n_muscles,), 300.0)
    s = controller.init(jax.random.key(0), dan, GEO.n_muscles, PARAMS, l_current=l0)
    bad = jnp.full((GEO.n_muscles,), jnp.nan)
    s, sent, info = controller.step(s, bad, jnp.zeros(GEO.n_muscles), PARAMS)
    np.testing.assert_array_equal(sent, l0)
    assert int(info.fault) & faults.COMMAND_INVALID and bool(info.ok)


def test_bad_input_is_refused(dan):
    """Wrong shapes and configs give clear errors at the API boundary."""
    s = controller.init(jax.random.key(0), dan, GEO.n_muscles, PARAMS)
    with pytest.raises(ValueError, match="tension must have shape"):
        controller.step(s, jnp.zeros(GEO.n_muscles), jnp.zeros(3), PARAMS)
    with pytest.raises(ValueError, match="l_ref must have shape"):
        controller.step(s, jnp.zeros(5), jnp.zeros(GEO.n_muscles), PARAMS)
    with pytest.raises(ValueError, match="DAN takes 4"):
        controller.init(jax.random.key(0), dan, 5)
    with pytest.raises(ValueError, match="schedule"):
        ControllerConfig(schedule="later")


def test_save_restore_round_trip_and_never_overwrites(dan, plain_run, tmp_path):
    """A saved state restores bit-exactly; saving the same step again refuses; another config is refused."""
    key, s0, _, rec = plain_run
    state, _, _, _ = replay(dan, key, s0, rec, ControllerConfig(), n=80)
    path = controller.save(tmp_path, state)
    assert path.name == "step_80"
    like = controller.init(jax.random.key(9), dan, GEO.n_muscles, PARAMS)
    back = controller.restore(tmp_path, like, ControllerConfig(), new_session=False)
    fresh = controller.restore(tmp_path, like, l_current=jnp.full(GEO.n_muscles, 290.0))
    assert not bool(fresh.has_prev) and float(fresh.l_target[0]) == 290.0  # a restarted robot: nothing to pair
    chex.assert_trees_all_equal(
        jax.tree.map(np.asarray, jax.tree.map(jax.random.key_data, back.learner.key)),
        jax.tree.map(np.asarray, jax.random.key_data(state.learner.key)),
    )
    chex.assert_trees_all_equal(
        back._replace(learner=back.learner._replace(key=0)), state._replace(learner=state.learner._replace(key=0))
    )
    with pytest.raises(FileExistsError):
        controller.save(tmp_path, state)
    with pytest.raises(ValueError, match="another controller config"):
        controller.restore(tmp_path, like, ControllerConfig(modify=True))


def test_wire_state_round_trips_and_another_reach_is_refused(dan, tmp_path):
    """A wire controller's state (its last wire lengths too) restores; a checkpoint of another wire_reach is refused."""
    m = GEO.n_muscles
    wired = ControllerConfig(dan_input="length+tension+wire")
    v = network.with_wire(network.with_tension(dan))
    s = controller.init(jax.random.key(0), v, m, PARAMS, l_current=jnp.full(m, 0.5))
    s, _, _ = controller.step(s, jnp.full(m, 0.5), jnp.zeros(m), PARAMS, wired, wire=jnp.full(m, 0.49))
    controller.save(tmp_path, s, wired)
    back = controller.restore(tmp_path, s, wired, new_session=False)
    np.testing.assert_array_equal(back.w_prev, s.w_prev)
    with pytest.raises(ValueError, match="wire_reach"):
        controller.restore(tmp_path, s, ControllerConfig(dan_input="length+tension+wire", wire_reach=3.0))
