"""Online learner (paper Sec. III-D): accumulation rule, FIFO buffer, masked updates."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import OnlineParams, network, online, stack

M = 4
SMALL = OnlineParams(n_max=8, n_thre=3, batch_size=2, epochs=2, c_diff=1.0, learning_rate=0.05)


@pytest.fixture(scope="module")
def step():
    return jax.jit(chex.assert_max_traces(online.step, n=1), static_argnames=("config",))


def fresh(params=SMALL, seed=0):
    v = network.init(jax.random.key(seed), M)
    return online.init(jax.random.key(seed + 1), v, params)


def far(i):
    """Commands 10 mm apart per index, beyond c_diff."""
    return jnp.full((M,), 100.0 + 10.0 * i)


@pytest.mark.parametrize(
    "p,p_pred,kept",
    [(1.0, 0.5, True), (1.0, 0.95, False), (0.0, 0.5, True), (0.0, 0.05, False), (1.0, 0.89, True), (0.0, 0.11, True)],
)
def test_mismatch_rule(step, p, p_pred, kept):
    """Keep (p=1, p_pred<0.9) and (p=0, p_pred>0.1); drop confident correct predictions."""
    s, info = step(far(0), jnp.float32(p), fresh(), SMALL, p_pred=jnp.float32(p_pred))
    assert bool(info.added) == kept and int(s.count) == int(kept)


def test_c_diff_blocks_near_duplicates(step):
    """A datum within c_diff of the last kept one is not kept; a farther one is."""
    s, _ = step(far(0), jnp.float32(1.0), fresh(), SMALL, p_pred=jnp.float32(0.5))
    s, info = step(far(0) + 0.4, jnp.float32(1.0), s, SMALL, p_pred=jnp.float32(0.5))  # 0.8 mm < 1 mm
    assert not bool(info.added)
    s, info = step(far(0) + 0.6, jnp.float32(1.0), s, SMALL, p_pred=jnp.float32(0.5))  # 1.2 mm > 1 mm
    assert bool(info.added) and int(s.count) == 2


def test_c_diff_compares_with_last_kept_not_last_seen(step):
    """Rejected data do not move the reference point."""
    s, _ = step(far(0), jnp.float32(1.0), fresh(), SMALL, p_pred=jnp.float32(0.5))
    s, info = step(far(5), jnp.float32(1.0), s, SMALL, p_pred=jnp.float32(0.99))  # far but confident: dropped
    assert not bool(info.added)
    np.testing.assert_array_equal(s.last_l, far(0))


def test_fifo_drops_oldest():
    """Past n_max the oldest rows are overwritten first."""
    p = SMALL.replace(n_thre=100)
    step = jax.jit(online.step, static_argnames=("config",))
    s = fresh(p)
    for i in range(11):
        s, _ = step(far(i), jnp.float32(i % 2), s, p, p_pred=jnp.float32(0.5))
    assert int(s.count) == 8
    kept = sorted(float(x) for x in s.buffer_l[:, 0])
    assert kept == [float(far(i)[0]) for i in range(3, 11)]


def test_prefill_rows_are_dropped_first():
    """A prefilled buffer counts its rows; the arm's own rows then replace the oldest prefilled row first."""
    p = SMALL.replace(n_thre=100)
    step = jax.jit(online.step, static_argnames=("config",))
    seeds = jnp.stack([jnp.full((M,), -1.0 - i) for i in range(5)])  # 5 rows, unlike any far(i)
    s = online.prefill(fresh(p), seeds, jnp.array([1.0, 0.0, 1.0, 0.0, 1.0]))
    assert int(s.count) == 5 and not bool(s.pending) and not bool(s.has_last)
    for i in range(5):  # 3 fill the buffer, 2 replace the two oldest prefilled rows
        s, _ = step(far(i), jnp.float32(0.0), s, p, p_pred=jnp.float32(0.5))
    kept = sorted(float(x) for x in s.buffer_l[:, 0])
    assert kept == sorted([-3.0, -4.0, -5.0] + [float(far(i)[0]) for i in range(5)])


def test_prefill_then_own_datum_updates(step):
    """Past n_thre by prefill alone nothing updates; the arm's first kept datum does."""
    s = online.prefill(fresh(), jnp.stack([far(i) for i in range(4)]), jnp.array([1.0, 0.0, 1.0, 0.0]))
    s, info = step(far(9), jnp.float32(1.0), s, SMALL, p_pred=jnp.float32(0.5))
    assert bool(info.added) and bool(info.updated) and int(s.count) == 5


@pytest.mark.parametrize("k,width", [(0, M), (9, M), (3, M + 1)])
def test_prefill_rejects_bad_rows(k, width):
    """No rows, more rows than n_max, or rows of the wrong width: a ValueError naming the shapes."""
    with pytest.raises(ValueError, match="n_max=8"):
        online.prefill(fresh(), jnp.zeros((k, width)), jnp.zeros((k,)))


def test_balanced_buffer_keeps_the_minority_class():
    """With balance=1 a full buffer drops the majority class's oldest row, never a rare danger row."""
    p = SMALL.replace(n_thre=100, balance=1.0)
    step = jax.jit(online.step, static_argnames=("config",))
    s = fresh(p)
    labels = [1.0, 1.0] + [0.0] * 10  # 2 danger rows, then a stream of safe false alarms
    for i, lab in enumerate(labels):
        s, _ = step(far(i), jnp.float32(lab), s, p, p_pred=jnp.float32(0.5))
    assert int(s.count) == 8 and int(jnp.sum(s.buffer_p > 0.5)) == 2
    safe = sorted(float(x) for x, y in zip(s.buffer_l[:, 0], s.buffer_p) if y < 0.5)
    assert safe == [float(far(i)[0]) for i in range(6, 12)]  # the oldest safe rows went first
    s, _ = step(far(12), jnp.float32(1.0), s, p, p_pred=jnp.float32(0.5))  # a danger row replaces a safe one
    assert int(jnp.sum(s.buffer_p > 0.5)) == 3


def test_balance_off_is_the_papers_fifo():
    """balance=0 (default) on the same stream drops the early danger rows (FIFO)."""
    p = SMALL.replace(n_thre=100)
    step = jax.jit(online.step, static_argnames=("config",))
    s = fresh(p)
    for i, lab in enumerate([1.0, 1.0] + [0.0] * 10):
        s, _ = step(far(i), jnp.float32(lab), s, p, p_pred=jnp.float32(0.5))
    assert int(jnp.sum(s.buffer_p > 0.5)) == 0


def test_no_update_until_more_than_n_thre(step):
    """No update while the buffer holds <= n_thre rows; the next kept datum updates."""
    s = fresh()
    for i in range(SMALL.n_thre):
        s, info = step(far(i), jnp.float32(i % 2), s, SMALL, p_pred=jnp.float32(0.5))
        assert not bool(info.updated)
    before = s.variables["params"]
    s, info = step(far(10), jnp.float32(1.0), s, SMALL, p_pred=jnp.float32(0.5))
    assert bool(info.updated) and np.isfinite(float(info.loss))
    assert not np.allclose(before["Dense_2"]["kernel"], s.variables["params"]["Dense_2"]["kernel"])


def test_no_update_without_new_datum(step):
    """A full buffer does not retrain on steps that keep nothing."""
    s = fresh()
    for i in range(SMALL.n_thre + 2):
        s, _ = step(far(i), jnp.float32(i % 2), s, SMALL, p_pred=jnp.float32(0.5))
    n = int(s.n_updates)
    s, info = step(far(0), jnp.float32(0.0), s, SMALL, p_pred=jnp.float32(0.0))
    assert not bool(info.updated) and int(s.n_updates) == n


def test_learning_fits_buffer():
    """Repeated updates make the network separate the buffered classes."""
    p = OnlineParams(n_max=20, n_thre=5, batch_size=5, epochs=3, c_diff=0.0, learning_rate=0.02)
    # inputs normalised as pretrain sets them (mean, spread of the lengths): unnormalised 100-mm
    # inputs made the eval-mode BatchNorm statistics depend on package versions' numerics
    v = network.init(jax.random.key(0), M, l_mean=jnp.full(M, 115.0), l_scale=jnp.full(M, 15.0))
    s = online.init(jax.random.key(1), v, p)
    fn = jax.jit(online.step, static_argnames=("config",))
    key = jax.random.key(5)
    for i in range(60):
        key, k = jax.random.split(key)
        y = jnp.float32(i % 2)
        l = 100.0 + 30.0 * y + 3.0 * jax.random.normal(k, (M,))
        s, _ = fn(l, y, s, p, p_pred=jnp.float32(0.5))
    p_hi = network.predict(s.variables, jnp.full(M, 130.0))
    p_lo = network.predict(s.variables, jnp.full(M, 100.0))
    assert float(p_hi) > 0.8 and float(p_lo) < 0.2


def test_nonfinite_data_never_buffered(step):
    """A NaN command or label is skipped."""
    s, info = step(jnp.full(M, jnp.nan), jnp.float32(1.0), fresh(), SMALL, p_pred=jnp.float32(0.5))
    assert not bool(info.added)
    s, info = step(far(0), jnp.float32(jnp.nan), s, SMALL, p_pred=jnp.float32(0.5))
    assert not bool(info.added) and int(s.count) == 0


def run_sequence(s, params, ls, ps):
    def body(s, x):
        s, info = online.step(x[0], x[1], s, params)
        return s, info.added

    return jax.lax.scan(body, s, (ls, ps))


RUN = jax.jit(run_sequence)


def test_vmap_over_learners_equals_one_by_one():
    """A vmapped batch of learners equals the same learners run singly."""
    ls = 100.0 + 20.0 * jax.random.normal(jax.random.key(0), (3, 12, M))
    ps = (jax.random.uniform(jax.random.key(1), (3, 12)) > 0.5).astype(jnp.float32)
    states = [fresh(seed=10 * i) for i in range(3)]
    batched = jax.tree.map(lambda *x: jnp.stack(x), *states)
    run = RUN
    out_b, added_b = jax.jit(jax.vmap(run_sequence, in_axes=(0, None, 0, 0)))(batched, SMALL, ls, ps)
    for i in range(3):
        out_i, added_i = run(states[i], SMALL, ls[i], ps[i])
        np.testing.assert_array_equal(added_b[i], added_i)
        for a, b in zip(
            jax.tree.leaves(out_i.variables), jax.tree.leaves(jax.tree.map(lambda x: x[i], out_b.variables))
        ):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_sweep_over_params_equals_separate_runs():
    """vmap over two stacked OnlineParams (c_diff, learning rate) equals two runs."""
    configs = [SMALL.replace(c_diff=1.0, learning_rate=0.05), SMALL.replace(c_diff=80.0, learning_rate=0.2)]
    ls = 100.0 + 20.0 * jax.random.normal(jax.random.key(0), (12, M))
    ps = (jax.random.uniform(jax.random.key(1), (12,)) > 0.5).astype(jnp.float32)
    s0 = fresh()
    swept, added = jax.jit(jax.vmap(lambda c: run_sequence(s0, c, ls, ps)))(stack(configs))
    for i, c in enumerate(configs):
        out, add_i = RUN(s0, c, ls, ps)
        np.testing.assert_array_equal(added[i], add_i)
        np.testing.assert_allclose(
            out.variables["params"]["Dense_2"]["kernel"],
            swept.variables["params"]["Dense_2"]["kernel"][i],
            rtol=1e-5,
            atol=1e-6,
        )
    assert int(added[0].sum()) > int(added[1].sum())  # the larger c_diff keeps less


def test_bad_inputs_raise():
    """Wrong shapes and bad configs are refused eagerly with a clear message."""
    with pytest.raises(ValueError, match="shape"):
        online.step(jnp.zeros(M + 1), 1.0, fresh(), SMALL)
    with pytest.raises(ValueError, match="scalar"):
        online.step(jnp.zeros(M), jnp.zeros(2), fresh(), SMALL)
    with pytest.raises(ValueError, match="p_high"):
        OnlineParams(p_high=1.5)
    with pytest.raises(ValueError, match="n_max"):
        OnlineParams(n_max=0)
    with pytest.raises(ValueError, match="balance"):
        OnlineParams(balance=2.0)
