"""Bad input at every public function (hypothesis): finite, correct results or a clear error naming the argument.

Each jitted function has one fixed signature (compiled once); hypothesis varies values:
NaN, +-inf, extreme magnitudes. Wrong shapes are refused before anything compiles.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dan_jax import (
    CommandParams,
    DANConfig,
    ModifyParams,
    OnlineParams,
    PretrainParams,
    SafetyParams,
    labels,
    metrics,
    modify,
    network,
    online,
    safety,
    stack,
)
from dan_jax.loop import LoopConfig, LoopParams

SETTINGS = settings(max_examples=25, deadline=None, database=None, derandomize=True)
M = 4


#: any float32, NaN and +-inf included, with the extremes over-represented
def _f32(*xs):
    """Exactly representable float32 values (hypothesis refuses e.g. 3e38, which rounds)."""
    return [float(np.float32(x)) for x in xs]


ANY_F32 = st.one_of(
    st.floats(width=32), st.sampled_from(_f32(0.0, -0.0, 3e38, -3e38, 1e30, -1e30, np.nan, np.inf, -np.inf))
)
FINITE_F32 = st.one_of(
    st.floats(width=32, allow_nan=False, allow_infinity=False), st.sampled_from(_f32(3e38, -3e38, 1e-38))
)


def vec(elements, n=M):
    return hnp.arrays(np.float32, (n,), elements=elements)


# --- safety -------------------------------------------------------------------------------------------

SAFETY_RUN = jax.jit(lambda f, p: safety.run(safety.init(M), f, p))


@SETTINGS
@given(
    f=hnp.arrays(np.float32, (6, M), elements=ANY_F32),
    f_thre=st.floats(1.0, 1000.0),
    gain=st.floats(0.1, 10.0),
    plus=st.floats(1e-4, 0.1),
)
def test_safety_relaxation_bounded_for_any_reading(f, f_thre, gain, plus):
    """Whatever the readings (NaN, inf, 3e38), 0 <= dl <= c_gain (f_clip - f_thre) and the command is finite."""
    p = SafetyParams(f_thre=f_thre, c_gain=gain, c_plus=plus, f_fault=f_thre + 100.0)
    _, info = SAFETY_RUN(jnp.asarray(f), p)
    dl = np.asarray(info.dl)
    assert np.all(np.isfinite(dl)) and dl.min() >= 0.0
    assert dl.max() <= np.float32(gain) * (np.float32(p.f_clip) - np.float32(f_thre)) * (1 + 1e-6)
    assert np.all(np.isfinite(300.0 + dl))
    bad = ~np.isfinite(f)
    assert np.all(np.asarray(info.over)[bad])  # a broken reading counts as over threshold


@SETTINGS
@given(
    f=hnp.arrays(np.float32, (5, M), elements=st.floats(-4000.0, 4000.0, width=32)),
    dl0=vec(st.floats(0.0, 50.0, width=32)),
)
def test_safety_in_range_matches_paper_equation(f, dl0):
    """Readings within the sensor range follow the paper's update exactly (NumPy reference)."""
    p = SafetyParams()
    s, dl_ref = safety.SafetyState(jnp.asarray(dl0)), dl0.astype(np.float64)
    _, info = jax.jit(lambda s, f: safety.run(s, f, p))(s, jnp.asarray(f))
    for t in range(f.shape[0]):
        d = np.abs(f[t] - 200.0)
        target = np.where(f[t] > 200.0, 2.0 * d, 0.0)
        dl_ref = dl_ref + np.maximum(-0.001 * d, np.minimum(target - dl_ref, 0.003 * d))
        np.testing.assert_allclose(info.dl[t], dl_ref, rtol=1e-4, atol=1e-3)


@SETTINGS
@given(shape=hnp.array_shapes(min_dims=0, max_dims=2, max_side=6).filter(lambda s: s != (M,)))
def test_safety_wrong_shape_names_tension(shape):
    """A tension array of the wrong shape is refused with a ValueError naming `tension`."""
    with pytest.raises(ValueError, match="tension"):
        safety.step(safety.init(M), jnp.zeros(shape), SafetyParams())


# --- network ------------------------------------------------------------------------------------------

VARS = network.init(jax.random.key(0), M, l_mean=jnp.full(M, 300.0), l_scale=jnp.full(M, 20.0))
PREDICT = jax.jit(network.predict)


@SETTINGS
@given(l=vec(FINITE_F32))
def test_predict_finite_probability_for_any_finite_input(l):
    """Any finite command, however extreme, gives a finite p in [0, 1]."""
    p = float(PREDICT(VARS, jnp.asarray(l)))
    assert 0.0 <= p <= 1.0


@SETTINGS
@given(shape=hnp.array_shapes(min_dims=0, max_dims=3, max_side=6).filter(lambda s: len(s) == 0 or s[-1] != M))
def test_predict_wrong_width_names_l(shape):
    """An input whose last axis is not the muscle count is refused, never broadcast."""
    with pytest.raises(ValueError, match="l must have shape"):
        network.predict(VARS, jnp.zeros(shape))


# --- online learning ----------------------------------------------------------------------------------

SMALL = OnlineParams(n_max=6, n_thre=2, batch_size=3, epochs=1, c_diff=0.0)
ONLINE = jax.jit(online.step, static_argnames=("config",))


def learner(params=SMALL, variables=VARS):
    return online.init(jax.random.key(1), variables, params)


def all_finite(tree):
    return all(bool(np.all(np.isfinite(x))) for x in jax.tree.leaves(tree))


@SETTINGS
@given(ls=hnp.arrays(np.float32, (5, M), elements=ANY_F32), ps=hnp.arrays(np.float32, (5,), elements=ANY_F32))
def test_online_never_buffers_poison(ls, ps):
    """NaN/inf/huge commands or labels are never kept; weights, BatchNorm stats and buffer stay finite."""
    s = learner()
    for l, p in zip(ls, ps):
        s, info = ONLINE(jnp.asarray(l), jnp.asarray(p), s, SMALL, p_pred=jnp.float32(0.5))
        ok = np.all(np.isfinite(l)) and np.isfinite(p) and np.all(np.abs(l) <= SMALL.l_max)
        assert not bool(info.added) or ok
    assert all_finite((s.variables, s.opt_state, s.buffer_l, s.buffer_p))


@SETTINGS
@given(shape=hnp.array_shapes(min_dims=0, max_dims=2, max_side=6).filter(lambda s: s != (M,)))
def test_online_wrong_shape_names_l(shape):
    """A command of the wrong shape is refused before compiling."""
    with pytest.raises(ValueError, match="l must have shape"):
        online.step(jnp.zeros(shape), 1.0, learner(), SMALL)


def filled(rows, labels_, params=SMALL):
    s = learner(params)
    n = len(rows)
    return s._replace(
        buffer_l=s.buffer_l.at[:n].set(jnp.asarray(rows, jnp.float32)),
        buffer_p=s.buffer_p.at[:n].set(jnp.asarray(labels_, jnp.float32)),
        count=jnp.int32(n),
        head=jnp.int32(n % params.n_max),
    )


UPDATE = jax.jit(online.update, static_argnames=("config",))


def test_update_on_empty_buffer_is_a_no_op():
    """An update on an empty buffer changes nothing and reports NaN loss."""
    s = learner()
    v, o, loss = UPDATE(jax.random.key(2), s, SMALL)
    assert np.isnan(float(loss))
    for a, b in zip(jax.tree.leaves((v, o)), jax.tree.leaves((s.variables, s.opt_state))):
        np.testing.assert_array_equal(a, b)


@SETTINGS
@given(row=vec(st.floats(-1000.0, 1000.0, width=32)), label=st.sampled_from([0.0, 1.0]), n=st.integers(1, 6))
def test_update_on_identical_samples_stays_finite(row, label, n):
    """Identical rows (BatchNorm batch variance 0) with one label train to finite weights and stats."""
    s = filled([row] * n, [label] * n)
    v, _, loss = UPDATE(jax.random.key(3), s, SMALL)
    assert np.isfinite(float(loss)) and all_finite(v)


def test_all_labels_equal_trains_finite_toward_that_label():
    """A buffer of only dangerous rows gives finite updates that raise p toward 1."""
    rows = 300.0 + 20.0 * np.asarray(jax.random.normal(jax.random.key(4), (6, M)))
    s = filled(rows, [1.0] * 6)
    before = float(network.predict(s.variables, jnp.asarray(rows)).mean())
    for i in range(5):
        v, o, loss = UPDATE(jax.random.key(10 + i), s, SMALL)
        s = s._replace(variables=v, opt_state=o)
    assert all_finite(s.variables) and np.isfinite(float(loss))
    assert float(network.predict(s.variables, jnp.asarray(rows)).mean()) > before


def test_n_thre_at_or_above_n_max_collects_but_never_updates():
    """With n_thre >= n_max the buffer fills (FIFO) and no update ever runs; nothing breaks."""
    p = SMALL.replace(n_thre=SMALL.n_max)
    s = learner(p)
    for i in range(12):
        s, info = ONLINE(jnp.full(M, 250.0 + 7.0 * i), jnp.float32(i % 2), s, p, p_pred=jnp.float32(0.5))
        assert not bool(info.updated)
    assert int(s.count) == p.n_max and int(s.n_updates) == 0 and all_finite(s.variables)


# --- modification -------------------------------------------------------------------------------------

H = lambda l: network.predict(VARS, l)  # noqa: E731
MODIFY = jax.jit(lambda a, b: modify.modify(H, a, b, ModifyParams(n_iter=5)))


@SETTINGS
@given(l_ref=vec(ANY_F32), l_cur=vec(ANY_F32))
def test_modify_returns_finite_whenever_an_input_is(l_ref, l_cur):
    """The command out is finite if either input is; `finite` is False only if both are poisoned."""
    out, info = MODIFY(jnp.asarray(l_ref), jnp.asarray(l_cur))
    any_ok = np.all(np.isfinite(l_ref)) or np.all(np.isfinite(l_cur))
    assert bool(info.finite) == any_ok
    if any_ok:
        assert np.all(np.isfinite(np.asarray(out)))
        assert 0.0 <= float(info.p_safe) <= 1.0


def test_modify_refuses_mismatched_shapes():
    """l_ref and l_current of different shapes are refused by name."""
    with pytest.raises(ValueError, match="l_ref and l_current"):
        modify.modify(H, jnp.zeros(M), jnp.zeros(M + 1))


# --- labels and metrics -------------------------------------------------------------------------------


@SETTINGS
@given(f=vec(ANY_F32), f_max=st.floats(1.0, 1000.0))
def test_tension_label_is_binary_and_counts_nan_as_danger(f, f_max):
    """tension_over gives 0 or 1, and 1 whenever a reading is non-finite."""
    p = float(labels.tension_over(f_max)(None, jnp.asarray(f)))
    assert p in (0.0, 1.0)
    if not np.all(np.isfinite(f)):
        assert p == 1.0


@SETTINGS
@given(
    p_pred=hnp.arrays(np.float32, (16,), elements=ANY_F32),
    label=hnp.arrays(np.float32, (16,), elements=st.sampled_from([0.0, 1.0])),
)
def test_scores_are_rates_for_any_predictions(p_pred, label):
    """Agreement and balanced accuracy are in [0, 1] for any predictions, NaN ones included."""
    n = p_pred.shape[0]
    s = metrics.scores(jnp.asarray(p_pred), jnp.asarray(label))
    for x in (s.agreement, s.balanced_accuracy):
        assert 0.0 <= float(x) <= 1.0
    c = metrics.counts(p_pred, label)
    assert float(c.tp + c.fp + c.tn + c.fn) == n


@SETTINGS
@given(a=hnp.array_shapes(max_dims=2, max_side=5), b=hnp.array_shapes(max_dims=2, max_side=5))
def test_scores_refuse_shape_mismatch(a, b):
    """Predictions and labels of different shapes are refused, never broadcast."""
    if a == b:
        return
    with pytest.raises(ValueError, match="same shape"):
        metrics.scores(jnp.zeros(a), jnp.zeros(b))


# --- params validation --------------------------------------------------------------------------------

TRACED = [
    (cls, f.name)
    for cls in (SafetyParams, OnlineParams, ModifyParams, CommandParams, PretrainParams)
    for f in dataclasses.fields(cls)
    if f.metadata.get("pytree_node", True)
]
STATIC_INT = [
    (OnlineParams, "n_max"),
    (OnlineParams, "batch_size"),
    (OnlineParams, "epochs"),
    (ModifyParams, "n_batch"),
    (PretrainParams, "n_samples"),
    (PretrainParams, "batch_size"),
    (PretrainParams, "epochs"),
]


@SETTINGS
@given(field=st.sampled_from(TRACED), bad=st.sampled_from([np.nan, np.inf, -np.inf, -1.0, "abc"]))
def test_invalid_traced_field_names_itself(field, bad):
    """NaN, inf, negative or non-numeric hyperparameters are refused with Class.field in the message."""
    cls, name = field
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{name}"):
        cls(**{name: bad})


@SETTINGS
@given(field=st.sampled_from(STATIC_INT), bad=st.sampled_from([0, -3, 2.5, True, "3", None]))
def test_invalid_static_size_names_itself(field, bad):
    """Sizes that fix shapes must be positive ints; anything else names the field."""
    cls, name = field
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{name}"):
        cls(**{name: bad})


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(hidden=()), "hidden"),
        (dict(hidden=(8, 0)), "hidden"),
        (dict(hidden=(8.5,)), "hidden"),
        (dict(hidden=5), "hidden"),
        (dict(bn_momentum=1.0), "bn_momentum"),
        (dict(bn_momentum=float("nan")), "bn_momentum"),
        (dict(bn_epsilon=0.0), "bn_epsilon"),
        (dict(bn_epsilon=float("inf")), "bn_epsilon"),
    ],
)
def test_invalid_dan_config_names_itself(kwargs, match):
    """Bad network shapes or BatchNorm constants are refused by name."""
    with pytest.raises(ValueError, match=match):
        DANConfig(**kwargs)


def test_dan_config_accepts_a_list_and_stays_hashable():
    """hidden=[8, 8] is stored as a tuple, so the config works as a jit static argument."""
    assert hash(DANConfig(hidden=[8, 8])) == hash(DANConfig(hidden=(8, 8)))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(update_every=0), "update_every"),
        (dict(update_every=1.5), "update_every"),
        (dict(dan_input="x"), "dan_input"),
    ],
)
def test_invalid_loop_config_names_itself(kwargs, match):
    """Static loop switches out of range are refused by name."""
    with pytest.raises(ValueError, match=match):
        LoopConfig(**kwargs)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(f_thre=300.0, f_fault=250.0), "f_fault"),
        (dict(f_fault=6000.0), "f_clip"),
        (dict(f_clip=0.0), "f_clip"),
    ],
)
def test_inconsistent_safety_params_name_the_field(kwargs, match):
    """f_fault must exceed f_thre and fit within the sensor range f_clip."""
    with pytest.raises(ValueError, match=match):
        SafetyParams(**kwargs)


def test_stack_names_a_differing_static_field():
    """Configs that differ in a shape-fixing field cannot be stacked; the error names it."""
    with pytest.raises(ValueError, match="online.n_max"):
        stack([LoopParams(), LoopParams(online=OnlineParams(n_max=20))])
