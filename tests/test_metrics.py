"""Metrics: the paper's agreement and the balanced numbers beside it."""

import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import metrics


def test_counts_and_scores():
    """A hand-checked confusion matrix."""
    p_pred = jnp.array([0.9, 0.5, 0.05, 0.0, 0.2, 0.01])
    label = jnp.array([1.0, 0.0, 1.0, 0.0, 1.0, 0.0])
    s = metrics.scores(p_pred, label)
    # predicted danger: [1,1,0,0,1,0]; TP=2, FP=1, TN=2, FN=1
    np.testing.assert_allclose(
        [s.agreement, s.precision, s.recall, s.balanced_accuracy], [4 / 6, 2 / 3, 2 / 3, (2 / 3 + 2 / 3) / 2]
    )


def test_never_danger_baseline():
    """The always-safe predictor agrees on every safe step and has balanced accuracy 0.5."""
    label = jnp.array([0.0] * 9 + [1.0])
    s = metrics.never_danger(label)
    np.testing.assert_allclose([s.agreement, s.balanced_accuracy, s.recall], [0.9, 0.5, 0.0])
    assert np.isnan(float(s.precision))


def test_mask_and_batch_axis():
    """Scores reduce over the last axis per arm and respect the mask."""
    p = jnp.array([[0.9, 0.9], [0.0, 0.9]])
    y = jnp.array([[1.0, 0.0], [0.0, 0.0]])
    s = metrics.scores(p, y, mask=jnp.array([[1, 0], [1, 1]]))
    np.testing.assert_allclose(s.agreement, [1.0, 0.5])


def test_threshold_is_strict():
    """p_pred exactly at the threshold counts as safe (p_pred > 0.1 is danger)."""
    s = metrics.scores(jnp.array([0.1]), jnp.array([1.0]))
    assert float(s.recall) == 0.0


def test_roc_auc_hand_computed():
    """ROC-AUC by counting pairs: 3 dangerous x 3 safe steps, one tie counted half."""
    score = jnp.array([0.9, 0.4, 0.2, 0.4, 0.1, 0.05])
    label = jnp.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    # pairs (pos > neg): 0.9 beats all 3; 0.4 beats 0.1, 0.05 and ties 0.4 (0.5); 0.2 beats 2
    np.testing.assert_allclose(float(metrics.roc_auc(score, label)), (3 + 2.5 + 2) / 9, rtol=1e-6)


def test_pr_auc_hand_computed():
    """Average precision: positives at ranks 1, 3 (precision 1 and 2/3), a tie at rank 4-5."""
    score = jnp.array([0.9, 0.8, 0.7, 0.3, 0.3, 0.1])
    label = jnp.array([1.0, 0.0, 1.0, 1.0, 0.0, 0.0])
    # thresholds: 0.9 -> P=1 (R 1/3); 0.7 -> P=2/3 (R 2/3); 0.3 (two tied) -> P=3/5 (R 1)
    expected = (1.0 + 2 / 3 + 3 / 5) / 3
    np.testing.assert_allclose(float(metrics.pr_auc(score, label)), expected, rtol=1e-6)


def test_auc_absent_class_is_nan_and_mask_drops_steps():
    """No dangerous step (after the mask) gives NaN; masked steps do not count."""
    score = jnp.array([[0.9, 0.1, 0.8], [0.2, 0.1, 0.3]])
    label = jnp.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    mask = jnp.array([[1, 1, 0], [1, 1, 1]])
    auc = metrics.roc_auc(score, label, mask)
    assert float(auc[0]) == 1.0  # the 0.8 safe step that would have tied is masked out
    assert np.isnan(float(auc[1])) and np.isnan(float(metrics.pr_auc(score, label, mask)[1]))


def test_histogram_auc_matches_exact():
    """Streaming (chunked histogram) AUCs equal the exact ones on scores in distinct bins."""
    rng = np.random.default_rng(0)
    z = rng.choice(np.arange(-500, 500) * 0.03125, size=400, replace=False)  # one score per bin
    p = 1 / (1 + np.exp(-(z + 0.015625)))
    y = (rng.random(400) < 1 / (1 + np.exp(-z))).astype(np.float32)
    pos = neg = 0
    for sl in (slice(0, 150), slice(150, 400)):
        hp, hn = metrics.histogram(jnp.asarray(p[sl]), jnp.asarray(y[sl]))
        pos, neg = pos + hp, neg + hn
    np.testing.assert_allclose(float(metrics.auc_from_histogram(pos, neg)), float(metrics.roc_auc(p, y)), rtol=1e-5)
    np.testing.assert_allclose(float(metrics.ap_from_histogram(pos, neg)), float(metrics.pr_auc(p, y)), rtol=1e-5)


def test_tally_reports_auc_per_arm():
    """experiments.Tally accumulates the binned counts chunk by chunk and reports per-arm AUCs."""
    from types import SimpleNamespace

    from dan_jax import experiments

    p = np.array([[0.9, 0.2, 0.6, 0.1], [0.3, 0.7, 0.2, 0.1]], np.float32)
    y = np.array([[1, 0, 1, 0], [1, 0, 0, 0]], np.float32)

    def rec(sl):
        n = p[:, sl].shape
        z = np.zeros(n)
        return SimpleNamespace(
            label=y[:, sl],
            p_pred=p[:, sl],
            added=z,
            updated=z,
            modified=z.astype(bool),
            mod_dist=z,
            tension_max=z,
            finite=np.ones(n, bool),
        )

    t, prev = experiments.Tally.zeros(2), np.zeros(2, bool)
    for sl in (slice(0, 1), slice(1, 4)):
        t, prev = t.add(rec(sl), prev)
    np.testing.assert_allclose(t.roc_auc(), [1.0, 2 / 3], rtol=1e-6)  # arm 1: 0.3 beats 0.2, 0.1 but not 0.7
    np.testing.assert_allclose(t.roc_auc(), np.asarray(metrics.roc_auc(p, y)), rtol=1e-6)
    summary = experiments.summarize(t, 1.0)
    assert summary["roc_auc"]["n"] == 2 and summary["pr_auc"]["n"] == 2


def test_best_threshold_picks_the_balanced_best_grid_value_per_row():
    """best_threshold returns, per row, the grid value of best balanced accuracy; masked steps do not count."""
    p = jnp.array([[0.05, 0.2, 0.4, 0.9, 0.1], [0.6, 0.2, 0.3, 0.3, 0.02]])
    y = jnp.array([[0.0, 0.0, 1.0, 1.0, 0.0], [1.0, 1.0, 0.0, 0.0, 0.0]])
    grid = jnp.array([0.125, 0.25, 0.5])
    # row 2: 0.5 balances best (TPR 0.5, TNR 1) against 0.125 (1, 1/3) ...
    np.testing.assert_array_equal(metrics.best_threshold(p, y, grid), [0.25, 0.5])
    # ... until its two safe steps at 0.3 are masked: then 0.125 separates the rest
    mask = jnp.array([[True] * 5, [True, True, False, False, True]])
    np.testing.assert_array_equal(metrics.best_threshold(p, y, grid, mask), [0.25, 0.125])
    with pytest.raises(ValueError, match="thresholds"):
        metrics.best_threshold(p, y, jnp.zeros((0,)))
