"""--threshold tuned's grid as one batched program: each pair's arms run as they would alone."""

from pathlib import Path

import jax
import numpy as np
import pytest

from dan_jax import ModifyParams, experiments, loop
from dan_jax import testing as tp
from dan_jax.loop import LoopConfig

ROOT = Path(__file__).resolve().parents[1]
PAIRS = [(1.0, 0.05), (float("inf"), 0.2)]  # (leash [mm], p_threshold)
N = 60


@pytest.fixture(scope="module")
def runs():
    """The toy arms' grid in one batched rollout, and each pair run alone."""
    mm = tp.load_script(ROOT / "examples/muscle_modification.py")
    states = tp.toy_states(3)
    _, models = tp.toy_loop()
    params = tp.TOY_PARAMS.replace(modify=ModifyParams(method="approach", slew=2.0))
    cfg = LoopConfig(learn=False, modify=True)
    s_g, m_g, p_g, v_g = mm.grid_batch(PAIRS, states, models, 0, params, states.learner.variables)
    _, rec_g = loop.batched_rollout(tp.PLANT, tp.GEOMETRIC, cfg, params_axes=0)(
        loop.set_variables(s_g, v_g), m_g, p_g, N
    )
    alone = loop.batched_rollout(tp.PLANT, tp.GEOMETRIC, cfg)
    recs = []
    for leash, thr in PAIRS:
        p = params.replace(modify=params.modify.replace(p_threshold=thr, leash=leash))
        recs.append(jax.device_get(alone(states, models, p, N)[1]))
    return mm, jax.device_get(rec_g), recs


def tally(rec):
    t = experiments.Tallier(rec.label.shape[0], keep_arms=rec.label.shape[0])
    t(rec)
    return t.tally, t.timeline()


def test_each_pair_runs_as_alone(runs):
    """Pair j's slice of the grid has the labels, flags and moves of pair j run alone."""
    _, rec_g, recs = runs
    a = tp.TOY_ARMS
    for j, rec in enumerate(recs):
        part = jax.tree.map(lambda x: x[j * a : (j + 1) * a], rec_g)
        np.testing.assert_array_equal(part.label, rec.label)
        np.testing.assert_array_equal(part.modified, rec.modified)
        np.testing.assert_allclose(part.mod_dist, rec.mod_dist, rtol=1e-5, atol=1e-5)
    assert recs[0].modified.any()
    assert not np.allclose(recs[0].mod_dist, recs[1].mod_dist)  # the pairs differ: each slice got its own params


def test_grid_split_gives_each_pair_its_tally(runs):
    """grid_split cuts a grid run's tally and timeline into the runs of its pairs."""
    mm, rec_g, recs = runs
    for (t_j, r_j), rec in zip(mm.grid_split(tally(rec_g), len(PAIRS)), recs):
        t, _ = tally(rec)
        np.testing.assert_array_equal(t_j.danger, t.danger)
        np.testing.assert_array_equal(t_j.steps, t.steps)
        np.testing.assert_array_equal(r_j.label, rec.label)
