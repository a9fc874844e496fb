"""Replay of online learning on a recorded stream equals the closed loop's learner."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import CommandParams, OnlineParams, PretrainParams, loop, online, pretrain, replay
from dan_jax import testing as tp
from dan_jax.loop import LoopConfig, LoopParams

GEO = tp.GEOMETRIC
PARAMS = LoopParams(online=OnlineParams(c_diff=2.0, n_thre=3), commands=CommandParams(period=0.4))
N_STEPS = 1000


@pytest.fixture(scope="module")
def closed_loop():
    """Two toy arms learning in the closed loop, with their streams recorded."""
    dan = jax.jit(lambda k: pretrain.pretrain(k, GEO, PretrainParams(n_samples=2000, epochs=20))[0])(jax.random.key(0))
    models = tp.models(jax.random.key(1), 2)
    models["limit"] = jnp.tile(jnp.array([0.75, 1.3]), (2, 1))
    keys = jax.random.split(jax.random.key(3), 2)
    state0 = jax.vmap(lambda k, m: loop.init(k, tp.PLANT, GEO, dan, m, PARAMS))(keys, models)
    rollout = loop.make_rollout(tp.PLANT, GEO, LoopConfig(record_vectors=True))
    fn = jax.jit(jax.vmap(rollout, in_axes=(0, 0, None, None)), static_argnums=3)
    half, _ = fn(state0, models, PARAMS, N_STEPS // 2)
    state, rec = fn(state0, models, PARAMS, N_STEPS)
    p_learn = jnp.where((rec.fault == 0) & rec.finite, rec.label, jnp.nan)
    return state0, half, state, rec, p_learn


@pytest.fixture(scope="module")
def replayed(closed_loop):
    state0, _, _, rec, p_learn = closed_loop
    fn = jax.jit(
        jax.vmap(
            lambda s, x, p: replay.replay(replay.dan(), s, x, p, (0, N_STEPS // 2, N_STEPS), PARAMS.online, window=64)
        )
    )
    return fn(state0.learner, rec.vectors["l_target"], p_learn)


def test_replay_keeps_the_loops_data(closed_loop, replayed):
    """The replay keeps a datum exactly at the steps where the closed loop kept one."""
    *_, rec, _ = closed_loop
    assert int(rec.added.sum()) > 20 and int(rec.updated.sum()) > 5  # the case exercises updates
    np.testing.assert_array_equal(np.asarray(replayed.kept), np.asarray(rec.added))


def test_replay_learns_the_loops_network(closed_loop, replayed):
    """Final learner and mid-run snapshot match the loop's (same keys, same updates)."""
    _, half, state, _, _ = closed_loop
    for a, b in zip(jax.tree.leaves(replayed.state.variables), jax.tree.leaves(state.learner.variables)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    mid = jax.tree.map(lambda s: s[:, 1], replayed.snapshots)
    for a, b in zip(jax.tree.leaves(mid), jax.tree.leaves(half.learner.variables)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(replayed.state.n_updates), np.asarray(state.learner.n_updates))
    assert jax.random.key_data(replayed.state.key).tolist() == jax.random.key_data(state.learner.key).tolist()


def test_replay_visits_fewer_iterations_than_steps(replayed):
    """Event-driven: windows plus kept data plus snapshots, far fewer than the steps."""
    n_it = np.asarray(replayed.iterations)
    kept = np.asarray(replayed.kept).sum(1)
    assert np.all(n_it <= N_STEPS // 64 + kept + 3 + 2) and np.all(n_it < N_STEPS)


def test_replay_first_snapshot_is_the_initial_network(closed_loop, replayed):
    """The snapshot at step 0 is the learner before any datum."""
    state0 = closed_loop[0]
    first = jax.tree.map(lambda s: s[:, 0], replayed.snapshots)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(state0.learner.variables)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_replay_rejects_bad_snapshots():
    """Unsorted or out-of-range snapshot steps are refused before tracing."""
    v = online.init(jax.random.key(0), jax.tree.map(jnp.asarray, _tiny_dan()), OnlineParams())
    with pytest.raises(ValueError, match="snapshot_steps"):
        replay.replay(replay.dan(), v, jnp.zeros((10, 3)), jnp.zeros(10), (5, 2), OnlineParams())
    with pytest.raises(ValueError, match="p must have shape"):
        replay.replay(replay.dan(), v, jnp.zeros((10, 3)), jnp.zeros(9), (0,), OnlineParams())


def _tiny_dan():
    from dan_jax import network

    return network.init(jax.random.key(0), 3)
