"""Determinism: the same seed gives bit-identical runs; results differ exactly where seeds differ."""

import jax
import numpy as np
import pytest

from dan_jax import PretrainParams, pretrain
from dan_jax import testing as R
from dan_jax import testing as tp


@pytest.fixture(scope="module")
def fn():
    return R.toy_loop()


def rollout(fn, states):
    f, models = fn
    return jax.device_get(f(states, models, R.TOY_PARAMS, R.TOY_CHUNK))


def test_same_seed_bit_identical(fn):
    """Two runs from the same seed (states built afresh) agree in every record and state bit."""
    a = rollout(fn, R.toy_states(21))
    b = rollout(fn, R.toy_states(21))
    R.assert_trees_equal(a, b)
    assert int(a[0].learner.n_updates.sum()) > 0  # the learner did train, so its weights were compared too


def test_different_seeds_differ(fn):
    """Another seed gives other commands, labels and learned weights."""
    _, ra = a = rollout(fn, R.toy_states(21))
    _, rb = b = rollout(fn, R.toy_states(22))
    assert not np.array_equal(ra.tension_max, rb.tension_max)
    wa, wb = (x[0].learner.variables["params"]["Dense_0"]["kernel"] for x in (a, b))
    assert not np.array_equal(wa, wb)


def test_results_differ_only_where_seeds_differ(fn):
    """Changing one arm's key changes that arm's run and leaves every other arm bit-identical."""
    keys = jax.random.split(jax.random.key(23), R.TOY_ARMS)
    other = keys.at[2].set(jax.random.key(99))
    a, b = rollout(fn, R.toy_states(0, keys)), rollout(fn, R.toy_states(0, other))
    for i in range(R.TOY_ARMS):
        arm_a, arm_b = (jax.tree.map(lambda x: x[i], t) for t in (a, b))
        if i == 2:
            assert not np.array_equal(arm_a[1].tension_max, arm_b[1].tension_max)
        else:
            R.assert_trees_equal(arm_a, arm_b, f"arm {i}")


def test_arms_of_one_batch_get_their_own_randomness(fn):
    """Arms split from one seed run different motions (no shared key by accident)."""
    _, rec = rollout(fn, R.toy_states(24))
    assert len({rec.tension_max[i].tobytes() for i in range(R.TOY_ARMS)}) == R.TOY_ARMS


def test_pretraining_is_deterministic():
    """Initial training from the same key gives identical weights; another key other weights."""
    f = jax.jit(lambda k: pretrain.pretrain(k, tp.GEOMETRIC, PretrainParams(n_samples=100, batch_size=50, epochs=1))[0])
    a, b, c = f(jax.random.key(5)), f(jax.random.key(5)), f(jax.random.key(6))
    R.assert_trees_equal(a, b)
    assert not np.array_equal(a["params"]["Dense_0"]["kernel"], c["params"]["Dense_0"]["kernel"])
