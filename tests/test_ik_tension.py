"""dan_jax.ik.tension: each muscle's tension learned from the postures an arm executed."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax.ik import tension


def _rows(n=12, q=3, m=2, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, q)).astype(np.float32) * 10.0  # [mm]
    W = rng.normal(size=(q, m)).astype(np.float32)
    return x, x @ W + np.array([50.0, 80.0], np.float32), W  # [N]


def test_fit_recovers_a_linear_map():
    """Noise-free rows of a linear map are predicted exactly away from them (ridge 0)."""
    x, t, W = _rows()
    model = tension.fit(x, t, np.ones(len(x), bool), ridge=0.0)
    q = np.array([[3.0, -2.0, 1.0]], np.float32)
    np.testing.assert_allclose(tension.predict(model, q), q @ W + [50.0, 80.0], rtol=1e-3, atol=1e-2)


def test_masked_and_non_finite_rows_are_left_out():
    """A masked row and a NaN reading change nothing: the fit equals the one without them."""
    x, t, _ = _rows()
    mask = np.ones(len(x), bool)
    mask[0] = False
    t_bad = t.copy()
    t_bad[0] = 1e6  # masked out
    t_bad[1, 0] = np.nan  # a diverged execution
    ref = tension.fit(x[2:], t[2:], np.ones(len(x) - 2, bool))
    got = tension.fit(x, t_bad, mask)  # row 1 is in the mask: its NaN must leave it out
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-3)
    assert np.isfinite(tension.predict(got, x)).all()


def test_ridge_shrinks_toward_the_mean_tension():
    """A huge ridge predicts each muscle's mean tension of the fitted rows everywhere."""
    x, t, _ = _rows()
    model = tension.fit(x, t, np.ones(len(x), bool), ridge=1e9)
    np.testing.assert_allclose(tension.predict(model, x[:3] * 5.0), np.broadcast_to(t.mean(0), (3, 2)), rtol=1e-3)


def test_corrected_adds_the_nearest_executed_residual():
    """A candidate next to an executed posture inherits that posture's residual; without one, the plain fit."""
    x, t, _ = _rows()
    model = tension.fit(x, t, np.ones(len(x), bool), ridge=0.0)
    seen = np.array([[0.0, 0.0, 0.0], [40.0, 40.0, 40.0]], np.float32)
    t_seen = np.asarray(tension.predict(model, seen)) + np.array([[30.0, -5.0], [0.0, 0.0]], np.float32)
    cand = np.array([[0.5, 0.0, 0.0]], np.float32)
    got = tension.corrected(model, cand, seen, t_seen, np.array([True, True]))
    np.testing.assert_allclose(got, np.asarray(tension.predict(model, cand)) + [30.0, -5.0], atol=1e-2)
    plain = tension.corrected(model, cand, seen, t_seen, np.array([False, False]))
    np.testing.assert_allclose(plain, tension.predict(model, cand), atol=1e-4)
    nan_seen = t_seen.copy()
    nan_seen[0] = np.nan  # a NaN reading is never the nearest posture
    far = tension.corrected(model, cand, seen, nan_seen, np.array([True, True]))
    np.testing.assert_allclose(far, tension.predict(model, cand), atol=1e-2)


def test_score_is_the_peak_over_the_threshold():
    """score: the largest predicted tension over f_thre."""
    assert float(tension.score(jnp.array([100.0, 300.0]), 200.0)) == 1.5


def test_fit_vmaps_over_arms_with_one_trace():
    """One compiled fit serves a batch of arms (vmap), traced once."""
    x, t, _ = _rows()
    xs, ts = np.stack([x, x + 1.0]), np.stack([t, t * 2.0])

    @jax.jit
    @chex.assert_max_traces(n=1)
    def fit_all(x, t, m):
        return jax.vmap(tension.fit)(x, t, m)

    model = fit_all(xs, ts, np.ones((2, len(x)), bool))
    chex.assert_shape((model.mean, model.coef, model.bias), [(2, 3), (2, 3, 2), (2, 2)])
    fit_all(xs, ts, np.ones((2, len(x)), bool))


def test_bad_shapes_are_refused():
    """Rows that disagree in count, or a mask of another length, fail with the shapes."""
    x, t, _ = _rows()
    with pytest.raises(ValueError, match="tension"):
        tension.fit(x, t[:-1], np.ones(len(x), bool))
    with pytest.raises(ValueError, match="mask"):
        tension.fit(x, t, np.ones(len(x) - 1, bool))
