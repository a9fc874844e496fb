"""The closed loop on a toy pure-JAX plant: compiles once, batches exactly, resumes bit-exactly, learns."""

import dataclasses
import warnings

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import (
    CommandParams,
    ModifyParams,
    OnlineParams,
    PretrainParams,
    judge,
    labels,
    loop,
    metrics,
    modify,
    network,
    pretrain,
    runner,
    stack,
)
from dan_jax import testing as tp
from dan_jax.loop import LoopConfig, LoopParams

GEO = tp.GEOMETRIC
PARAMS = LoopParams(online=OnlineParams(c_diff=5.0, n_thre=10), commands=CommandParams(period=0.4))
CHUNK = 50


@pytest.fixture(scope="module")
def dan():
    return jax.jit(lambda k: pretrain.pretrain(k, GEO, PretrainParams(n_samples=2000, epochs=20))[0])(jax.random.key(0))


@pytest.fixture(scope="module")
def models():
    m = tp.models(jax.random.key(1), 4)
    m["limit"] = jnp.tile(jnp.array([0.75, 1.3]), (4, 1))  # joint 0 narrower, joint 1 wider than the model
    return m


def init_states(dan, models, seed, params=PARAMS):
    keys = jax.random.split(jax.random.key(seed), models["offset"].shape[0])
    return jax.vmap(lambda k, m: loop.init(k, tp.PLANT, GEO, dan, m, params))(keys, models)


@pytest.fixture(scope="module")
def learn_fn():
    rollout = chex.assert_max_traces(loop.make_rollout(tp.PLANT, GEO, LoopConfig()), n=1)
    return loop.Batched(rollout)


@pytest.fixture(scope="module")
def eval_fn():
    return loop.batched_rollout(tp.PLANT, GEO, LoopConfig(learn=False))


def take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def test_compiles_once(learn_fn, dan, models):
    """Repeated chunks with new states reuse one compiled program."""
    s = init_states(dan, models, 2)
    for _ in range(3):
        s, rec = learn_fn(s, models, PARAMS, CHUNK)
    assert rec.label.shape == (4, CHUNK)
    assert bool(jnp.all(rec.finite))
    assert learn_fn.n_compiled == 1


def test_batched_arms_equal_single_arms(learn_fn, dan, models):
    """vmapped arms give the same records as each arm run alone."""
    s = init_states(dan, models, 3)
    _, rec = learn_fn(s, models, PARAMS, CHUNK)
    single = jax.jit(loop.make_rollout(tp.PLANT, GEO, LoopConfig()), static_argnums=3)
    for i in (0, 2):
        _, r = single(take(s, i), take(models, i), PARAMS, CHUNK)
        np.testing.assert_allclose(r.tension_max, rec.tension_max[i], rtol=1e-4, atol=1e-3)
        np.testing.assert_array_equal(r.label, rec.label[i])


def test_resume_is_bit_exact(learn_fn, dan, models, tmp_path):
    """A run checkpointed, stopped and resumed ends in exactly the uninterrupted state."""
    s0 = init_states(dan, models, 4)
    full, _ = runner.run(learn_fn, s0, models, PARAMS, 4 * CHUNK, chunk=CHUNK, progress=False)
    runner.run(learn_fn, s0, models, PARAMS, 2 * CHUNK, chunk=CHUNK, checkpoint_dir=tmp_path, progress=False)
    resumed, kept = runner.run(
        learn_fn, s0, models, PARAMS, 4 * CHUNK, chunk=CHUNK, checkpoint_dir=tmp_path, progress=False
    )
    assert len(kept) == 2  # only the missing chunks ran
    for a, b in zip(jax.tree.leaves(jax.random.key_data(full.key)), jax.tree.leaves(jax.random.key_data(resumed.key))):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(full.learner.variables), jax.tree.leaves(resumed.learner.variables)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(full.plant, resumed.plant)


def test_sweep_equals_separate_runs(dan, models):
    """vmap over stacked LoopParams equals running each config separately."""
    configs = [PARAMS, PARAMS.replace(online=PARAMS.online.replace(c_diff=40.0))]
    rollout = loop.make_rollout(tp.PLANT, GEO, LoopConfig())
    s = take(init_states(dan, models, 5), 0)
    m = take(models, 0)
    swept = jax.jit(jax.vmap(lambda p: rollout(s, m, p, CHUNK)[1].added))(stack(configs))
    for i, c in enumerate(configs):
        np.testing.assert_array_equal(jax.jit(lambda p: rollout(s, m, p, CHUNK)[1].added)(c), swept[i])


def test_learning_improves_agreement(learn_fn, eval_fn, dan, models):
    """After online learning, DAN agrees with the danger label more often on new motions."""
    learned, _ = runner.run(
        learn_fn, init_states(dan, models, 6), models, PARAMS, 30 * CHUNK, chunk=CHUNK, progress=False
    )
    agree = {}
    for name, variables in (("initial", None), ("learned", learned.learner.variables)):
        s = init_states(dan, models, 7)
        if variables is not None:
            s = loop.set_variables(s, variables)
        _, kept = runner.run(eval_fn, s, models, PARAMS, 15 * CHUNK, chunk=CHUNK, progress=False)
        rec = runner.concat(kept)
        agree[name] = float(np.mean(metrics.scores(rec.p_pred, rec.label).agreement))
    assert agree["learned"] > agree["initial"] + 0.02, agree


@pytest.mark.parametrize("space", ["length", "joint"])
def test_modification_runs_in_loop(dan, models, space):
    """With modification on, commands stay finite and are only changed when DAN predicts danger."""
    cfg = LoopConfig(modify=True, learn=False, record_vectors=True, modify_space=space)
    fn = loop.batched_rollout(tp.PLANT, GEO, cfg)
    _, rec = fn(init_states(dan, models, 8), models, PARAMS, CHUNK)
    assert bool(jnp.all(jnp.isfinite(rec.vectors["sent"])))
    unmodified = ~rec.modified
    np.testing.assert_array_equal(np.asarray(rec.mod_dist)[np.asarray(unmodified)], 0.0)


def test_custom_label(dan, models):
    """A user label function replaces the paper's."""
    cfg = LoopConfig(learn=False, label=labels.tension_over(1e-3))
    fn = loop.batched_rollout(tp.PLANT, GEO, cfg)
    _, rec = fn(init_states(dan, models, 9), models, PARAMS, 10)
    assert float(rec.label.mean()) > 0.9  # any tension at all counts as danger here


def test_bad_config_raises():
    """Invalid static switches are refused."""
    with pytest.raises(ValueError, match="dan_input"):
        LoopConfig(dan_input="angles")
    with pytest.raises(ValueError, match="modify"):
        LoopConfig(modify=True, dan_input="joint")
    with pytest.raises(ValueError, match="modify_space"):
        LoopConfig(modify=True, modify_space="tendon")


def test_update_every_amortises_updates(dan, models):
    """With update_every=5 the learner keeps the same data and updates at block ends only."""
    params = PARAMS.replace(online=PARAMS.online.replace(n_thre=2))
    s = init_states(dan, models, 10, params)
    fn5 = loop.batched_rollout(tp.PLANT, GEO, LoopConfig(update_every=5))
    s5, r5 = runner.run(fn5, s, models, params, 8 * CHUNK, chunk=CHUNK, progress=False)
    r5 = runner.concat(r5)
    assert int(s5.learner.n_updates.sum()) > 0
    steps = np.nonzero(np.asarray(r5.updated))[1]
    assert np.all(steps % 5 == 4)  # only at the last step of a block
    added = np.asarray(r5.added).reshape(4, -1, 5).any(-1)
    updated = np.asarray(r5.updated).reshape(4, -1, 5).any(-1)
    assert not np.any(updated & ~added)  # every update follows a datum kept in its block


@pytest.fixture(scope="module")
def compact_case(dan, models):
    """One learning chunk run masked (vmap of one arm), with as many slots as arms, and with 1 slot."""
    params = PARAMS.replace(online=PARAMS.online.replace(n_thre=2))
    s = init_states(dan, models, 11, params)
    n = 6 * CHUNK
    runs = {}
    for name, cfg in (
        ("masked", LoopConfig()),
        ("slots4", LoopConfig(update_slots=4)),
        ("slots1", LoopConfig(update_slots=1)),
        ("fused4", LoopConfig(update_slots=4, fused_update=True)),
    ):
        with warnings.catch_warnings():  # the fused kernel runs interpreted here, as intended
            warnings.filterwarnings("ignore", "LoopConfig\\(fused_update=True\\) off a GPU", RuntimeWarning)
            runs[name] = loop.batched_rollout(tp.PLANT, GEO, cfg)(s, models, params, n)
    return runs


def test_update_slots_covering_all_arms_equals_masked_update(compact_case):
    """Compacted updates with a slot per arm give the masked (vmap) loop's records and networks."""
    (s_m, r_m), (s_c, r_c) = compact_case["masked"], compact_case["slots4"]
    assert int(s_m.learner.n_updates.sum()) > 0
    np.testing.assert_array_equal(r_m.updated, r_c.updated)
    np.testing.assert_array_equal(r_m.label, r_c.label)
    np.testing.assert_allclose(r_m.p_pred, r_c.p_pred, rtol=1e-5, atol=1e-6)
    chex.assert_trees_all_close(s_m.learner.variables, s_c.learner.variables, rtol=1e-5, atol=1e-6)


def test_fused_updates_give_the_same_loop(compact_case):
    """LoopConfig.fused_update (dan_jax.fused, interpreted here) serves the same updates: same
    records; predictions and networks differ by float32 rounding, which each later update
    carries on (test_fused.py bounds one update's error against a float64 update)."""
    (s_c, r_c), (s_f, r_f) = compact_case["slots4"], compact_case["fused4"]
    np.testing.assert_array_equal(r_c.updated, r_f.updated)
    np.testing.assert_array_equal(r_c.label, r_f.label)
    assert int(s_f.learner.n_updates.sum()) > 0
    np.testing.assert_allclose(r_c.p_pred, r_f.p_pred, atol=1e-4)
    chex.assert_trees_all_close(s_c.learner.variables, s_f.learner.variables, rtol=1e-3, atol=2e-4)


def test_update_slots_bound_updates_per_step_and_defer_the_rest(compact_case):
    """With one slot at most one arm trains per step; pending arms are served later, not dropped."""
    (s_m, _), (s_1, r_1) = compact_case["masked"], compact_case["slots1"]
    per_step = np.asarray(r_1.updated).sum(0)
    assert per_step.max() == 1
    assert int(s_1.learner.n_updates.sum()) > 0
    # every arm that had data to learn from got updates, though fewer may fit in the same time
    assert np.all((np.asarray(s_1.learner.n_updates) > 0) == (np.asarray(s_m.learner.n_updates) > 0))


def test_update_slots_config_is_checked():
    """A negative slot count is refused."""
    with pytest.raises(ValueError, match="update_slots"):
        LoopConfig(update_slots=-1)


def test_tension_input_sees_the_reading_before_each_command(dan, models):
    """dan_input='length+tension': the learner's rows are [l_target, f before it]; the state keeps the last reading."""
    wide = network.with_tension(dan)
    cfg = LoopConfig(dan_input="length+tension", record_vectors=True)
    s0 = init_states(wide, models, 8)
    s, rec = jax.jit(jax.vmap(loop.make_rollout(tp.PLANT, GEO, cfg), in_axes=(0, 0, None, None)), static_argnums=3)(
        s0, models, PARAMS, 200
    )
    v = jax.device_get(rec.vectors)
    np.testing.assert_array_equal(s.f_last, v["tension"][:, -1])
    arm = int(np.argmax(np.asarray(s.learner.count)))
    n = int(s.learner.count[arm])
    assert n >= 3, "the run must keep data"
    rows = np.asarray(s.learner.buffer_l[arm, :n])
    m = GEO.n_muscles
    prev = np.concatenate([np.zeros((1, m), np.float32), v["tension"][arm, :-1]])  # reading before command t
    x = np.concatenate([v["l_target"][arm], prev], -1)
    for r in rows:  # every kept row is one step's [command, reading before it]
        assert np.any(np.all(x == r, axis=1))
    assert np.any(rows[:, m:] != 0.0)


def test_tension_input_needs_a_matching_dan(dan, models):
    """A length DAN's state under dan_input='length+tension' (and the reverse) is refused with a clear error."""
    s0 = init_states(dan, models, 8)
    step = loop.make_step(tp.PLANT, GEO, LoopConfig(dan_input="length+tension"))
    with pytest.raises(ValueError, match="with_tension"):
        jax.eval_shape(lambda s, m: step(s, m, PARAMS), take(s0, 0), take(models, 0))


def _wire_dan(dan):
    return network.with_wire(network.with_tension(dan))


def test_wire_input_sees_the_travel_from_the_wire_measured_before_each_command(dan, models):
    """dan_input='length+tension+wire': rows are [l_target, f before it, its travel from the wire before it]."""
    cfg = LoopConfig(dan_input="length+tension+wire", record_vectors=True, wire_reach=0.05)  # [mm]
    s0 = init_states(_wire_dan(dan), models, 8)
    s, rec = jax.jit(jax.vmap(loop.make_rollout(tp.PLANT, GEO, cfg), in_axes=(0, 0, None, None)), static_argnums=3)(
        s0, models, PARAMS, 200
    )
    v = jax.device_get(rec.vectors)
    np.testing.assert_array_equal(s.w_last, v["length"][:, -1])
    np.testing.assert_array_equal(s.f_last, v["tension"][:, -1])
    arm = int(np.argmax(np.asarray(s.learner.count)))
    n = int(s.learner.count[arm])
    assert n >= 3, "the run must keep data"
    m = GEO.n_muscles
    f_prev = np.concatenate([np.zeros((1, m), np.float32), v["tension"][arm, :-1]])
    w_prev = np.concatenate([np.asarray(s0.w_last[arm])[None], v["length"][arm, :-1]])
    travel = np.asarray(network.wire_travel(v["l_target"][arm], w_prev, cfg.wire_reach))
    assert np.abs(v["l_target"][arm] - w_prev).max() > cfg.wire_reach  # the clip is exercised
    x = np.concatenate([v["l_target"][arm], f_prev, travel], -1)
    for r in np.asarray(s.learner.buffer_l[arm, :n]):  # every kept row is one step's
        assert np.any(np.all(x == r, axis=1))


def test_wire_input_needs_a_matching_dan(dan, models):
    """A 2m-input state under dan_input='length+tension+wire', and a 3m-input one under 'length+tension', are refused."""
    for dan_input, variables in (
        ("length+tension+wire", network.with_tension(dan)),
        ("length+tension", _wire_dan(dan)),
    ):
        s0 = init_states(variables, models, 8)
        step = loop.make_step(tp.PLANT, GEO, LoopConfig(dan_input=dan_input))
        with pytest.raises(ValueError, match="with_wire"):
            jax.eval_shape(lambda s, m: step(s, m, PARAMS), take(s0, 0), take(models, 0))


def test_wire_reading_that_is_not_finite_keeps_the_last():
    """An unreadable encoder (NaN) keeps that muscle's last wire length: the DAN never sees a NaN travel."""
    out = loop._wire(jnp.array([300.0, jnp.nan, jnp.inf]), jnp.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(out, [300.0, 2.0, 3.0])


def test_pluggable_modifier_runs_in_place_of_the_papers(dan, models):
    """LoopConfig.modifier gets (h, l_ref, l_current, params.modify): a user 'hold' equals the built-in one."""

    def hold(h, l_ref, l_current, knobs):
        flagged = h(l_ref) > knobs["p_threshold"]
        out = jnp.where(flagged, l_current, l_ref)
        return out, modify.ModifyInfo(h(l_ref), h(out), flagged, jnp.zeros(()), jnp.ones((), bool))

    s0 = init_states(dan, models, 8)
    runs = {}
    for name, cfg, params in (
        ("built-in", LoopConfig(modify=True, learn=False), PARAMS.replace(modify=ModifyParams(method="hold"))),
        ("plugged", LoopConfig(modify=True, learn=False, modifier=hold), PARAMS.replace(modify={"p_threshold": 0.1})),
    ):
        _, rec = loop.batched_rollout(tp.PLANT, GEO, cfg)(s0, models, params, CHUNK)
        runs[name] = rec
    assert bool(runs["plugged"].modified.any())
    np.testing.assert_array_equal(runs["plugged"].modified, runs["built-in"].modified)
    np.testing.assert_allclose(runs["plugged"].mod_dist, runs["built-in"].mod_dist, atol=1e-5)
    with pytest.raises(ValueError, match="modifier"):
        LoopConfig(modifier=hold)  # modification is off


@pytest.mark.parametrize(
    "kw", [dict(method="gradient"), dict(method="approach"), dict(method="approach", n_relax=3, relax=1.0)]
)
def test_modify_slots_covering_all_arms_equals_the_full_batch(dan, models, kw):
    """modify_slots >= arms: the compacted batch gives exactly vmap(make_rollout)'s commands and states."""
    params = PARAMS.replace(modify=ModifyParams(**kw))
    s0 = init_states(dan, models, 8)
    full = loop.batched_rollout(tp.PLANT, GEO, LoopConfig(modify=True, learn=False, record_vectors=True))
    comp = loop.batched_rollout(
        tp.PLANT, GEO, LoopConfig(modify=True, learn=False, record_vectors=True, modify_slots=4)
    )
    (s_a, r_a), (s_b, r_b) = full(s0, models, params, CHUNK), comp(s0, models, params, CHUNK)
    assert bool(r_a.modified.any())
    chex.assert_trees_all_equal(r_a, r_b)
    chex.assert_trees_all_equal(s_a, s_b)


@pytest.mark.parametrize("case", ["lookahead", "wire"])
def test_modify_slots_with_a_judge_or_the_wire_dan_equal_the_full_batch(dan, models, case):
    """A slot sees its own arm: the look-ahead judge its plant, the wire DAN its reading and wire length."""
    if case == "lookahead":
        params = PARAMS.replace(modify=ModifyParams(method="approach"))
        s0 = init_states(dan, models, 8)
        cfg = LoopConfig(modify=True, learn=False, judge=judge.lookahead(tp.PLANT, 2))
    else:
        params = PARAMS.replace(modify=ModifyParams(method="approach", n_relax=3, relax=1.0, p_threshold=0.02))
        s0 = init_states(_wire_dan(dan), models, 8)
        cfg = LoopConfig(modify=True, learn=False, record_vectors=True, dan_input="length+tension+wire")
    full = loop.batched_rollout(tp.PLANT, GEO, cfg)
    comp = loop.batched_rollout(tp.PLANT, GEO, dataclasses.replace(cfg, modify_slots=4))
    (s_a, r_a), (s_b, r_b) = full(s0, models, params, CHUNK), comp(s0, models, params, CHUNK)
    assert bool(r_a.modified.any())
    chex.assert_trees_all_equal(r_a, r_b)
    chex.assert_trees_all_equal(s_a, s_b)


def test_modify_slots_bound_searches_and_hold_the_rest(dan, models):
    """With one slot, at most one flagged arm per step moves its command; the other flagged arms hold theirs."""
    s0 = init_states(dan, models, 8)
    cfg = LoopConfig(modify=True, learn=False, record_vectors=True, modify_slots=1)
    params = PARAMS.replace(modify=ModifyParams(p_threshold=0.01))  # flag often, so arms compete for the slot
    _, rec = loop.batched_rollout(tp.PLANT, GEO, cfg)(s0, models, params, CHUNK)
    l_t = np.asarray(rec.vectors["l_target"])  # (arms, T, m)
    prev = np.concatenate([np.asarray(s0.l_sent)[:, None], l_t[:, :-1]], 1)
    moved = np.any(l_t != prev, axis=-1) & np.asarray(rec.modified)
    flagged = np.asarray(rec.modified).sum(0)
    assert (flagged >= 2).any(), "the run must flag several arms at once"
    assert (moved.sum(0) <= 1).all()


def test_modify_slots_with_learning_equals_the_full_batch(dan, models):
    """Compacted modification beside compacted learner updates: the same learners and records."""
    update_slots = 4
    s0 = init_states(dan, models, 8)
    full = loop.batched_rollout(tp.PLANT, GEO, LoopConfig(modify=True, update_slots=update_slots))
    comp = loop.batched_rollout(tp.PLANT, GEO, LoopConfig(modify=True, update_slots=update_slots, modify_slots=4))
    (s_a, r_a), (s_b, r_b) = full(s0, models, PARAMS, CHUNK), comp(s0, models, PARAMS, CHUNK)
    chex.assert_trees_all_equal(r_a, r_b)
    chex.assert_trees_all_equal(s_a.learner, s_b.learner)
    with pytest.raises(ValueError, match="modify_slots"):
        LoopConfig(modify_slots=2)  # modification is off
