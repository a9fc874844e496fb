"""Metrics: the paper's agreement and the balanced numbers beside it."""

import jax.numpy as jnp
import numpy as np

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
