"""benchmarks/tools/judge_inputs.py: the candidates' ranking scores."""

from pathlib import Path

import numpy as np

from dan_jax.testing import load_script

TOOL = load_script(Path(__file__).resolve().parents[1] / "benchmarks" / "tools" / "judge_inputs.py")


def test_scores_count_hard_steps_and_the_safe_pick():
    """Only steps with a dangerous l_ref and some safe candidate are hard; the pick is the least-danger candidate."""
    p = np.array([[1, 0, 1], [1, 1, 1], [0, 0, 1], [1, 1, 0]], np.float32)
    q = np.array([[0.9, 0.1, 0.8], [0.9, 0.9, 0.9], [0.0, 0.1, 0.5], [0.3, 0.2, 0.4]], np.float32)
    s = TOOL.scores(p, q)
    assert s["hard_steps"] == 2  # rows 0 and 3
    assert s["argmin_safe"] == 0.5  # row 0 picks the safe candidate 1; row 3 picks the dangerous 1
    assert s["within_step_auc"] == 0.5  # row 0 orders both pairs right, row 3 none
    assert s["l_ref_recall_0.1"] == 1.0 and s["candidates"] == 12


def test_within_step_auc_is_the_share_of_pairs_ordered_right_with_ties_half():
    """Dangerous candidates scored [2, 1] against safe ones scored [1, 0]: (1 + 1 + 0.5 + 1) / 4."""
    s = TOOL.scores(np.array([[1, 1, 0, 0]], np.float32), np.array([[2.0, 1.0, 1.0, 0.0]], np.float32))
    assert s["within_step_auc"] == 0.875 and s["roc_auc"] == 0.875
    assert TOOL.scores(np.zeros((2, 3)), np.zeros((2, 3)))["within_step_auc"] is None  # no hard step
