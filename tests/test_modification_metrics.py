"""examples/muscle_modification.py's figures after the start transient of the compared motion."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dan_jax.testing import load_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def mm():
    return load_script(ROOT / "examples" / "muscle_modification.py")


def _rec(*spans, n=400):
    label = np.zeros((2, n), np.float32)
    for a, lo, hi in spans:
        label[a, lo:hi] = 1.0
    return SimpleNamespace(label=label)


def test_after_start_leaves_out_the_first_second(mm):
    """Danger in the first START_S counts as the start's; the rest is pooled over arms and steps."""
    without = _rec((0, 0, 20), (0, 200, 240))
    with_ = _rec((0, 0, 20), (0, 200, 210))
    got = mm.after_start(without, with_, eval_s=4.0)  # 400 steps of 10 ms: the first 100 left out
    assert got["danger_fraction_pooled_after_start"] == pytest.approx({"without": 40 / 600, "with": 10 / 600})
    assert got["reduction_pooled_after_start"] == pytest.approx(4.0)
    assert got["arms_in_danger_at_start"] == 1 and got["start_s"] == mm.START_S


def test_after_start_without_danger_has_no_reduction(mm):
    """No danger after the start with modification: the reduction is undefined (None), not infinite."""
    got = mm.after_start(_rec((1, 150, 160)), _rec(), eval_s=4.0)
    assert got["reduction_pooled_after_start"] is None
    assert got["danger_fraction_pooled_after_start"]["with"] == 0.0
