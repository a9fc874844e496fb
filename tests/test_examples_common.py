"""The examples' shared setup: a slice of a saved DAN population is the same arms."""

import argparse
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
import common  # noqa: E402


def _args(**kw):
    base = dict(arms=8, seed=3, model=None, dan=None, dan_arms=None)
    base.update(kw)
    return argparse.Namespace(**base)


def test_first_arms_of_a_population_are_the_same_arms():
    """make_arms with population N and arms K gives the first K arms of the N-arm population."""
    _, full, axes = common.make_arms(_args(arms=8))
    sub_args = _args(arms=3)
    sub_args.population = 8
    _, sub, _ = common.make_arms(sub_args)
    flat_full, _ = jax.tree.flatten(jax.tree.map(lambda x, a: x if a is None else x[:3], full, axes,
                                                 is_leaf=lambda x: x is None))
    flat_sub = jax.tree.leaves(sub)
    assert len(flat_full) == len(flat_sub)
    for a, b in zip(flat_full, flat_sub):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # Arms differ from each other (the slice is not one arm repeated).
    batched = [np.asarray(x) for x, a in zip(jax.tree.leaves(sub), jax.tree.leaves(axes, is_leaf=lambda x: x is None))
               if a is not None]
    assert any(not np.array_equal(x[0], x[1]) for x in batched)


def test_dan_arms_without_dan_is_refused():
    """--dan-arms alone is a clear error, not a silent full population."""
    with pytest.raises(ValueError, match="--dan-arms needs --dan"):
        common.adopt_dan_population(_args(dan_arms=2))
