"""Danger labels: the paper's (eq. 2, 1 while any muscle is relaxed) and the hindsight label `ahead`."""

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import SafetyParams, labels, safety

PARAMS = SafetyParams()  # f_thre 200 N


def run(tensions):
    """Labels of a sequence of (m,) tension readings through the safety mechanism."""

    def body(s, f):
        s, info = safety.step(s, f, PARAMS)
        return s, (labels.safety_active(info), info.dl, info.over)

    _, out = jax.lax.scan(body, safety.init(3), jnp.asarray(tensions, jnp.float32))
    return jax.tree.map(np.asarray, out)


def test_zero_below_threshold_one_when_a_single_muscle_passes_it():
    label, _, _ = run([[10.0, 10.0, 10.0], [10.0, 199.0, 10.0], [10.0, 10.0, 250.0]])
    np.testing.assert_array_equal(label, [0.0, 0.0, 1.0])


def test_stays_one_while_relaxation_remains_after_tension_falls():
    # The label follows dl > 0, not f > f_thre: relaxation is taken back over several
    # steps, and the command is still dangerous-labelled until it is gone.
    label, dl, over = run([[10.0, 10.0, 400.0]] + [[10.0, 10.0, 195.0]] * 200)
    assert over[0].any() and not over[1:].any()
    relaxed = dl.max(axis=-1) > 0
    np.testing.assert_array_equal(label, relaxed.astype(np.float32))
    assert relaxed[1:5].all(), "relaxation outlives the over-threshold step"
    assert label[-1] == 0.0, "and is taken back in the end"


def test_non_finite_reading_is_dangerous():
    label, _, _ = run([[10.0, jnp.nan, 10.0], [10.0, 10.0, 10.0]])
    assert label[0] == 1.0


def test_float32_scalar_and_ignores_the_measurement():
    _, info = safety.step(safety.init(3), jnp.array([10.0, 300.0, 10.0]), PARAMS)
    p = labels.safety_active(info, measurement=object())
    assert p.shape == () and p.dtype == jnp.float32 and float(p) == 1.0
    assert float(labels.safety_active(info._replace(active=jnp.zeros(3, bool)))) == 0.0


def test_ahead_looks_forward_within_the_horizon_only():
    """ahead() is 1 where danger follows within `horizon` steps (per stream row), and checks the horizon."""
    import jax.numpy as jnp
    import numpy as np
    import pytest

    over = jnp.array([[0, 0, 0, 0, 1, 0, 0, 1], [1, 0, 0, 0, 0, 0, 0, 0]], bool)
    np.testing.assert_array_equal(
        np.asarray(labels.ahead(over, 3)).astype(int), [[0, 0, 1, 1, 1, 1, 1, 1], [1, 0, 0, 0, 0, 0, 0, 0]]
    )
    np.testing.assert_array_equal(np.asarray(labels.ahead(over, 1)), np.asarray(over))
    with pytest.raises(ValueError, match="horizon"):
        labels.ahead(over, 0)
