"""benchmarks/learnability.py: the fleet prior's rehearsal rows and the prefilled replay."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
import pytest

from dan_jax import OnlineParams, network
from dan_jax.testing import load_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def script():
    return load_script(ROOT / "benchmarks" / "learnability.py")


def test_seed_rows_are_half_dangerous_rows_of_the_other_fold(script):
    """Each arm gets k rows drawn from the given rows only, half of them dangerous (one class is rare)."""
    rows = np.arange(40, dtype=np.float32).reshape(20, 2)  # row i = [2i, 2i + 1]
    p = np.zeros(20, np.float32)
    p[[3, 7]] = 1.0  # 2 dangerous rows among 20: drawn with replacement
    x, y = script._seed_rows(np.random.default_rng(0), rows, p, n_arms=3, k=10)
    assert x.shape == (3, 10, 2) and y.shape == (3, 10)
    np.testing.assert_array_equal(y.sum(1), [5, 5, 5])
    i = (x[..., 0] / 2).astype(int)
    np.testing.assert_array_equal(x[..., 1], 2 * i + 1)  # whole rows, not mixed
    np.testing.assert_array_equal(y, p[i])  # each row keeps its own label


def test_replay_dan_prefills_only_the_seeded_variant(script):
    """A variant with rehearsal rows starts with them in every arm's buffer; one without starts empty."""
    A, m, k = 2, 3, 4
    v = network.init(jax.random.key(0), m)
    stacked = jax.tree.map(lambda a: np.broadcast_to(np.asarray(a), (A,) + a.shape), v)
    x = np.zeros((A, 10, m), np.float32)
    p = np.zeros((A, 10), np.float32)
    seed = (np.ones((A, k, m), np.float32), np.tile(np.array([1.0, 0.0, 1.0, 0.0], np.float32), (A, 1)))
    variants = [("plain", OnlineParams(), stacked, p), ("seeded", OnlineParams(), stacked, p, seed)]
    states, _, _ = script.replay_dan(variants, x, window=4)
    np.testing.assert_array_equal(np.asarray(states.count), [[0, 0], [k, k]])
    np.testing.assert_array_equal(np.asarray(states.buffer_p)[1, :, :k], seed[1])
