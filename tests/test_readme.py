"""The README's quickstart runs as written and pairs commands as the closed loop does."""

import re
from pathlib import Path

import numpy as np
import pytest

from dan_jax import network

README = Path(__file__).parents[1] / "README.md"


@pytest.fixture(scope="module")
def tour():
    """The namespace after executing the README's first Python block."""
    block = re.findall(r"```python\n(.*?)```", README.read_text(), re.DOTALL)[0]
    ns: dict = {}
    exec(compile(block, "README.md", "exec"), ns)  # noqa: S102 -- running the README is the test
    return ns


def test_quickstart_runs(tour):
    assert tour["dls"].shape == (3, 6)
    assert tour["l_target"].shape == (6,)
    assert float(tour["label"]) == 1.0  # the mechanism still relaxes muscle 0


def test_quickstart_sends_l_target_plus_relaxation(tour):
    s_before = np.asarray(tour["sent"]) - np.asarray(tour["l_target"])
    assert s_before[0] > 0 and np.all(s_before[1:] == 0), "relaxation of muscle 0 only"


def test_quickstart_learns_the_command_before_relaxation(tour):
    """As loop.make_step: the learner gets l_target (not `sent`) and the DAN's p on it."""
    learner, linfo = tour["learner"], tour["linfo"]
    assert bool(linfo.added) and not bool(linfo.updated)
    row = np.asarray(learner.buffer_l[int(learner.count) - 1])
    np.testing.assert_array_equal(row, np.asarray(tour["l_target"]))
    assert not np.allclose(row, np.asarray(tour["sent"]))
    assert float(learner.buffer_p[int(learner.count) - 1]) == float(tour["label"])
    p_target = network.predict(tour["variables"], tour["l_target"])
    np.testing.assert_allclose(float(linfo.p_pred), float(p_target), atol=1e-6)


def test_quickstart_at_most_40_lines():
    block = re.findall(r"```python\n(.*?)```", README.read_text(), re.DOTALL)[0]
    assert len(block.splitlines()) <= 40


def test_readme_at_most_200_lines():
    assert len(README.read_text().splitlines()) <= 200
