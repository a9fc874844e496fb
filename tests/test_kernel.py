"""The kernel-perceptron peer: corrects what it gets wrong, within a fixed support set."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import kernel, replay

P = kernel.KernelParams(gamma=2.0)


def _state(S=4):
    return kernel.init(jnp.zeros(2), jnp.ones(2), support_size=S)


def test_misclassified_datum_is_corrected():
    """A wrong prediction becomes a support point that classifies it right (f = r y)."""
    s, info = kernel.step(jnp.array([1.0, 0.0]), 0.0, _state(), P)  # empty set: f = 0, y = -1: wrong
    assert bool(info.added)
    np.testing.assert_allclose(float(kernel.score(s, jnp.array([1.0, 0.0]), P)), -1.0, rtol=1e-6)
    s, info = kernel.step(jnp.array([1.0, 0.0]), 0.0, s, P)
    assert not bool(info.added)  # right now: nothing to learn


def test_conditional_bias_scales_danger():
    """beta sets the score a dangerous point is corrected to."""
    s, _ = kernel.step(jnp.array([0.0, 1.0]), 1.0, _state(), kernel.KernelParams(gamma=2.0, beta=3.0))
    np.testing.assert_allclose(float(kernel.score(s, jnp.array([0.0, 1.0]), P)), 3.0, rtol=1e-6)


def test_full_support_set_evicts_the_most_redundant_point():
    """With the set full, the point best classified by the others goes, not the newest."""
    s = _state(S=3)
    # two safe points close together (each redundant given the other), one far dangerous point
    for x, p in (([0.0, 0.0], 0.0), ([5.0, 5.0], 1.0)):
        s, _ = kernel.step(jnp.array(x), p, s, kernel.KernelParams(gamma=0.05))
    s = s._replace(
        support=s.support.at[2].set(jnp.array([0.1, 0.0])),
        alpha=s.alpha.at[2].set(-1.0),
        label=s.label.at[2].set(-1.0),
        used=s.used.at[2].set(True),
    )
    new = kernel.add(jnp.array([-5.0, 5.0]), 1.0, 0.0, s, kernel.KernelParams(gamma=0.05))
    assert int(new.used.sum()) == 3
    kept = {tuple(np.round(np.asarray(v), 2)) for v in new.support}
    assert (5.0, 5.0) in kept and (-5.0, 5.0) in kept  # the lone dangerous point stays


def test_step_rejects_bad_shapes():
    """A command of the wrong size is refused at the boundary."""
    with pytest.raises(ValueError, match="l must be"):
        kernel.step(jnp.zeros(3), 1.0, _state(), P)


def test_replay_equals_step_by_step():
    """Replayed event by event, the peer ends where a plain scan of kernel.step ends."""
    key = jax.random.key(0)
    x = jnp.cumsum(0.05 * jax.random.normal(key, (400, 2)), 0)
    p = (jnp.linalg.norm(x, axis=1) > 0.6).astype(jnp.float32)
    s0 = _state(S=16)

    def body(s, xp):
        s, info = kernel.step(xp[0], xp[1], s, P)
        return s, info.added

    end, added = jax.lax.scan(body, s0, (x, p))
    res = replay.replay(kernel.learner(), s0, x, p, (0, 400), P, window=32)
    np.testing.assert_array_equal(np.asarray(res.kept), np.asarray(added))
    np.testing.assert_allclose(np.asarray(res.state.alpha), np.asarray(end.alpha), rtol=1e-5, atol=1e-6)
    assert int(added.sum()) > 5
