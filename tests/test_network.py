"""DAN network and initial training (paper Sec. III-A, III-C)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import toy_geometric

from dan_jax import DANConfig, PretrainParams, network, pretrain


@pytest.fixture(scope="module")
def variables():
    return network.init(jax.random.key(0), 6)


@pytest.fixture(scope="module")
def trained():
    geo = toy_geometric(gain=60.0)
    pp = PretrainParams()
    v, info = jax.jit(lambda k: pretrain.pretrain(k, geo, pp))(jax.random.key(1))
    return geo, pp, v, info


def test_shapes(variables):
    """One sample gives a scalar, a batch gives a vector."""
    assert network.predict(variables, jnp.zeros(6)).shape == ()
    assert network.predict(variables, jnp.zeros((5, 6))).shape == (5,)


def test_layer_widths(variables):
    """Layers are m -> 64 -> 64 -> 1 with BatchNorm on the two hidden layers."""
    p = variables["params"]
    assert p["Dense_0"]["kernel"].shape == (6, 64)
    assert p["Dense_1"]["kernel"].shape == (64, 64)
    assert p["Dense_2"]["kernel"].shape == (64, 1)
    assert set(variables["batch_stats"]) == {"BatchNorm_0", "BatchNorm_1"}


def test_custom_widths():
    """Hidden widths are configurable."""
    v = network.init(jax.random.key(0), 4, DANConfig(hidden=(8, 16, 8)))
    assert v["params"]["Dense_3"]["kernel"].shape == (8, 1)


def test_output_is_probability(variables):
    """Outputs lie in [0, 1] even for huge inputs."""
    l = jnp.concatenate([jnp.full((1, 6), -1e6), jnp.full((1, 6), 1e6), jnp.zeros((1, 6))])
    p = network.predict(variables, l)
    assert bool(jnp.all((p >= 0) & (p <= 1)))


def test_batchnorm_train_updates_running_stats(variables):
    """Train mode uses batch statistics and moves the running averages; eval mode does not."""
    l = 300.0 + 10.0 * jax.random.normal(jax.random.key(2), (10, 6))
    _, new_stats = network.loss_fn(variables["params"], variables, l, jnp.zeros(10))
    old = variables["batch_stats"]["BatchNorm_0"]["mean"]
    assert not np.allclose(new_stats["BatchNorm_0"]["mean"], old)
    z_train = network.module_of(variables).apply(variables, l, train=True, mutable=["batch_stats"])[0]
    assert not np.allclose(z_train, network.logit(variables, l))


def test_eval_is_per_sample(variables):
    """In eval mode a sample's prediction does not depend on the rest of the batch."""
    l = jax.random.normal(jax.random.key(3), (4, 6))
    np.testing.assert_allclose(network.predict(variables, l)[0], network.predict(variables, l[:1])[0], rtol=1e-5)


def test_pretrain_loss_decreases(trained):
    """Adam reduces the training loss over the 100 epochs."""
    info = trained[3]
    assert info.loss.shape == (100,)
    assert float(info.loss[-1]) < 0.6 * float(info.loss[0])


def test_pretrain_generalises(trained):
    """The initially trained DAN is accurate on held-out joint-limit samples."""
    geo, pp, v, _ = trained
    test = pretrain.make_dataset(jax.random.key(99), geo, pp, n=4000)
    acc = float(jnp.mean((network.predict(v, test.l) > 0.5) == (test.p > 0.5)))
    assert acc > 0.9
    assert 0.2 < float(test.p.mean()) < 0.8  # both classes are present


def test_dataset_labels_follow_limits(geo):
    """p = 1 exactly when a joint is outside the geometric model's limits."""
    d = pretrain.make_dataset(jax.random.key(0), geo, PretrainParams(n_samples=500), n=500)
    outside = np.any((np.asarray(d.theta) < -1.0) | (np.asarray(d.theta) > 1.0), axis=1)
    np.testing.assert_array_equal(np.asarray(d.p) > 0.5, outside)
    assert float(np.abs(d.theta).max()) <= 1.0 + np.radians(10.0) + 1e-6


def test_bad_config_raises():
    """Bad sizes are refused with the field's name."""
    with pytest.raises(ValueError, match="batch_size"):
        PretrainParams(batch_size=0)
    with pytest.raises(ValueError, match="hidden"):
        DANConfig(hidden=(64, 0))
    with pytest.raises(ValueError, match="n_muscles"):
        network.init(jax.random.key(0), 0)
    with pytest.raises(ValueError, match="l_mean"):
        network.init(jax.random.key(0), 3, l_mean=jnp.zeros(4))


def test_with_tension_starts_from_the_length_dans_predictions(trained):
    """A DAN widened to [l, f] predicts what the length DAN predicts, whatever the tension."""
    v = trained[2]
    w = network.with_tension(v)
    m = network.n_inputs(v)
    assert network.n_inputs(w) == 2 * m
    l = 300.0 + 20.0 * jax.random.normal(jax.random.key(3), (16, m))
    f = 400.0 * jax.random.uniform(jax.random.key(4), (16, m))
    np.testing.assert_array_equal(network.predict(w, jnp.concatenate([l, f], -1)), network.predict(v, l))
    stacked = jax.tree.map(lambda x: jnp.stack([x, x]), v)
    assert network.n_inputs(network.with_tension(stacked)) == 2 * m
    with pytest.raises(ValueError, match="f_scale"):
        network.with_tension(v, f_scale=0.0)


def test_with_wire_starts_from_the_tension_dans_predictions(trained):
    """A DAN widened to [l, f, travel] predicts what the [l, f] DAN predicts, whatever the travel."""
    v = trained[2]
    m = network.n_inputs(v)
    t = network.with_tension(v)
    t = {
        **t,
        "params": {
            **t["params"],
            "Dense_0": {**t["params"]["Dense_0"], "kernel": t["params"]["Dense_0"]["kernel"] + 0.1},
        },
    }
    w = network.with_wire(t)
    assert network.n_inputs(w) == 3 * m
    x = jnp.concatenate([300.0 + 20.0 * jax.random.normal(jax.random.key(3), (16, m)), jnp.full((16, m), 150.0)], -1)
    travel = 3.0 * jax.random.normal(jax.random.key(4), (16, m))
    np.testing.assert_array_equal(network.predict(w, jnp.concatenate([x, travel], -1)), network.predict(t, x))
    with pytest.raises(ValueError, match="2m inputs"):
        network.with_wire(network.init(jax.random.key(0), 3))
    with pytest.raises(ValueError, match="w_scale"):
        network.with_wire(t, w_scale=-1.0)
