"""Offline fit and the fleet prior [ours]: supervised training on recorded streams."""

import jax
import jax.numpy as jnp
import pytest

from dan_jax import FitParams, PretrainParams, metrics, network, pretrain
from dan_jax.plant import GeometricModel

GEO = GeometricModel(jnp.full(2, -1.0), jnp.full(2, 1.0), lambda th, f: 300.0 + 20.0 * jnp.concatenate([th, -th]), 4, 2)


def _stream(key, n=2000):
    l = 300.0 + 20.0 * jax.random.uniform(key, (n, 4), minval=-1.0, maxval=1.0)
    return l, (l[:, 0] - l[:, 1] > 15.0).astype(jnp.float32)  # a danger region the geometric model does not know


def test_fit_learns_a_stream():
    """fit() ranks a learnable danger almost perfectly on held-out rows."""
    l, p = _stream(jax.random.key(0))
    v0 = network.init(jax.random.key(1), 4, l_mean=jnp.mean(l, 0), l_scale=jnp.std(l, 0))
    v, loss = jax.jit(lambda k: pretrain.fit(k, v0, l, p, FitParams(batch_size=100, epochs=20)))(jax.random.key(2))
    assert loss[-1] < 0.5 * loss[0]
    lt, pt = _stream(jax.random.key(3), 1000)
    assert float(metrics.roc_auc(network.predict(v, lt), pt)) > 0.97


def test_fleet_prior_knows_the_geometric_model_and_the_streams():
    """The prior flags joint-limit postures (geometric samples) and the other arms' danger."""
    l, p = _stream(jax.random.key(0))
    v, _ = jax.jit(
        lambda k: pretrain.fleet_prior(
            k, GEO, l, p, PretrainParams(n_samples=2000), FitParams(batch_size=100, epochs=15)
        )
    )(jax.random.key(1))
    lt, pt = _stream(jax.random.key(3), 1000)
    assert float(metrics.roc_auc(network.predict(v, lt), pt)) > 0.9
    outside = GEO.muscle_length(jnp.array([1.3, 0.0]), jnp.full(4, 10.0))
    inside = GEO.muscle_length(jnp.array([0.0, -0.1]), jnp.full(4, 10.0))
    assert float(network.predict(v, outside)) > 0.5 > float(network.predict(v, inside))


def test_fleet_prior_refuses_unlabelled_rows():
    """A NaN label (a fault step) must be dropped by the caller, not trained on."""
    l, p = _stream(jax.random.key(0), 10)
    with pytest.raises(ValueError, match="finite"):
        pretrain.fleet_prior(jax.random.key(1), GEO, l, p.at[3].set(jnp.nan))
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        pretrain.fleet_prior(jax.random.key(1), GEO, l[:, :3], p)


def _tension_stream(key, n=2000):
    k_l, k_f = jax.random.split(key)
    l = 300.0 + 20.0 * jax.random.uniform(k_l, (n, 4), minval=-1.0, maxval=1.0)
    f = 150.0 * jax.random.uniform(k_f, (n, 4))  # [N]
    return l, f, (f[:, 2] > 120.0).astype(jnp.float32)  # a danger only the reading shows


def test_fleet_prior_tension_learns_what_only_the_tension_shows():
    """The widened prior ranks a tension-borne danger that the length prior cannot see."""
    l, f, p = _tension_stream(jax.random.key(0))
    v0 = network.init(jax.random.key(1), 4, l_mean=jnp.mean(l, 0), l_scale=jnp.std(l, 0))
    w, _ = jax.jit(lambda k: pretrain.fleet_prior_tension(k, v0, l, f, p, FitParams(batch_size=100, epochs=20)))(
        jax.random.key(2)
    )
    lt, ft, pt = _tension_stream(jax.random.key(3), 1000)
    assert network.n_inputs(w) == 8
    assert float(metrics.roc_auc(network.predict(w, jnp.concatenate([lt, ft], -1)), pt)) > 0.95
    assert float(metrics.roc_auc(network.predict(v0, lt), pt)) < 0.65


def test_fleet_prior_wire_learns_what_only_the_travel_shows():
    """With the wire lengths the prior is a 3m-input DAN that ranks a danger set by the travel (l - w, clipped)."""

    def stream(key, n=2000):
        l, f, _ = _tension_stream(key, n)
        w = l + 1.0 * jax.random.normal(jax.random.fold_in(key, 9), l.shape)  # [mm]
        return l, f, w, ((l - w)[:, 1] < -0.8).astype(jnp.float32)  # a short command on a taut wire

    l, f, w, p = stream(jax.random.key(0))
    v0 = network.init(jax.random.key(1), 4, l_mean=jnp.mean(l, 0), l_scale=jnp.std(l, 0))
    fit = FitParams(batch_size=100, epochs=20)
    v, _ = jax.jit(lambda k: pretrain.fleet_prior_tension(k, v0, l, f, p, fit, w=w))(jax.random.key(2))
    lt, ft, wt, pt = stream(jax.random.key(3), 1000)
    assert network.n_inputs(v) == 12
    x = jnp.concatenate([lt, ft, network.wire_travel(lt, wt)], -1)
    assert float(metrics.roc_auc(network.predict(v, x), pt)) > 0.95
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        pretrain.fleet_prior_tension(jax.random.key(1), v0, l, f, p, w=w[:, :3])
    with pytest.raises(ValueError, match="finite"):
        pretrain.fleet_prior_tension(jax.random.key(1), v0, l, f, p, w=w.at[0, 0].set(jnp.nan))


def test_fleet_prior_tension_refuses_bad_rows():
    """Mismatched shapes, a prior that is not a length DAN's size, or a NaN reading are refused."""
    l, f, p = _tension_stream(jax.random.key(0), 10)
    v0 = network.init(jax.random.key(1), 4, l_mean=jnp.mean(l, 0), l_scale=jnp.std(l, 0))
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        pretrain.fleet_prior_tension(jax.random.key(1), v0, l, f[:, :3], p)
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        pretrain.fleet_prior_tension(jax.random.key(1), v0, l[:, :3], f[:, :3], p)
    with pytest.raises(ValueError, match="finite"):
        pretrain.fleet_prior_tension(jax.random.key(1), v0, l, f.at[2, 1].set(jnp.nan), p)


def test_fleet_prior_tension_traces_under_jit():
    """Rows passed as traced arguments (sliced inside jit) fit as the concrete ones do."""
    l, f, p = _tension_stream(jax.random.key(0), 200)
    v0 = network.init(jax.random.key(1), 4, l_mean=jnp.mean(l, 0), l_scale=jnp.std(l, 0))
    x = jnp.concatenate([l, f], -1)
    fit = FitParams(batch_size=50, epochs=2)
    traced, _ = jax.jit(
        lambda xx, pp: pretrain.fleet_prior_tension(jax.random.key(2), v0, xx[:, :4], xx[:, 4:], pp, fit)
    )(x, p)
    concrete, _ = pretrain.fleet_prior_tension(jax.random.key(2), v0, l, f, p, fit)
    probe = jnp.concatenate([l[:20], f[:20]], -1)
    assert jnp.allclose(network.predict(traced, probe), network.predict(concrete, probe), atol=1e-5)
