"""Quickstart: 8 toy tendon arms learn danger online, then are judged on new motions.

    JAX_PLATFORMS=cpu python examples/quickstart.py     # under a minute on a CPU

A pure-JAX arm (2 joints, 4 muscles) written here shows the plant contract. Each arm's
muscle paths differ from the controller's model by a few mm and joint 0 stops short of
the model's limit. The printout shows the mechanics, not a result: on this toy the
initial DAN is already a fair judge. The paper's protocol on MJX arms: online_learning.py.
"""

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import CommandParams, OnlineParams, PretrainParams, loop, metrics, pretrain, runner
from dan_jax.loop import LoopConfig, LoopParams
from dan_jax.plant import GeometricModel, Measurement, Plant

W = jnp.array([[30.0, 0.0], [-30.0, 0.0], [0.0, 30.0], [0.0, -30.0]])  # [mm/rad] path length per joint angle
K = 20.0  # [N/mm] elastic unit in series with each wire


def step(key, l, theta, model):  # quasi-static: minimum of elastic energy plus stiff joint stops
    def energy(th):
        stretch = jax.nn.relu(300.0 + W @ th + model["offset"] - l)  # [mm]
        return 0.5 * K * jnp.sum(stretch**2) + 1e5 * jnp.sum(jax.nn.relu(jnp.abs(th) - model["limit"]) ** 2)

    theta = jax.lax.fori_loop(0, 20, lambda _, th: th - 2e-5 * jax.grad(energy)(th), theta)
    return theta, Measurement(length=l, tension=K * jax.nn.relu(300.0 + W @ theta + model["offset"] - l), theta=theta)


plant = Plant(init=lambda key, model: jnp.zeros(2), step=step, n_muscles=4, n_joints=2, dt=0.008)
geometric = GeometricModel(jnp.full(2, -1.0), jnp.full(2, 1.0), lambda th, f: 300.0 + W @ th - f / K, 4, 2)
n_arms = 8
offset = 3.0 * jax.random.normal(jax.random.key(0), (n_arms, 4))  # [mm]
models = {"offset": offset, "limit": jnp.tile(jnp.array([0.75, 1.3]), (n_arms, 1))}  # [rad]
# Smaller C_diff / N_thre than the paper's 20 mm / 30: this arm moves only a few cm of wire.
params = LoopParams(online=OnlineParams(c_diff=5.0, n_thre=10), commands=CommandParams(period=0.4))
pre = PretrainParams(n_samples=2000, epochs=20)
dan = jax.jit(lambda k: pretrain.pretrain(k, geometric, pre)[0])(jax.random.key(1))


def states(seed):
    keys = jax.random.split(jax.random.key(seed), n_arms)
    return jax.vmap(lambda k, m: loop.init(k, plant, geometric, dan, m, params))(keys, models)


def run(config, state, seconds):
    fn = loop.batched_rollout(plant, geometric, config)  # jit(vmap) over the arms, compiled once
    state, kept = runner.run(fn, state, models, params, int(seconds / plant.dt), chunk=125, progress=False)
    return state, runner.concat(kept)


learned, rec = run(LoopConfig(learn=True), states(2), 12.0)
print(f"learning, 12 s: {float(jnp.mean(rec.label)):.1%} of steps dangerous, {int(jnp.sum(rec.updated))} updates")
for name, s in (("initial", states(3)), ("learned", loop.set_variables(states(3), learned.learner.variables))):
    _, rec = run(LoopConfig(learn=False), s, 6.0)  # the same new motions for both DANs
    sc = metrics.scores(rec.p_pred, rec.label)  # p_pred > 0.1 against the label, per arm
    ba, agree = float(np.mean(sc.balanced_accuracy)), float(np.mean(sc.agreement))
    print(f"{name} DAN on new motions: agreement {agree:.1%}, balanced accuracy {ba:.1%}")
