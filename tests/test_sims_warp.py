"""The MuJoCo Warp physics backend of the simulated arm (``ArmConfig(impl="warp")``).

The warp tests need ``warp-lang`` (MuJoCo Warp itself ships inside ``mujoco-mjx`` as
``mujoco.mjx.third_party.mujoco_warp``) and skip without it, as in CI. They run on the CPU
(MuJoCo Warp compiles its kernels for the CPU with Warp's LLVM; the first run compiles for
about a minute, later runs load them from Warp's kernel cache) and on a CUDA GPU alike.
"""

import importlib.util

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sims import scenarios
from sims.arm import Extras, make_arm
from sims.config import ArmConfig
from sims.randomize import randomize, stack
from sims.rollout import open_loop


def _warp_importable() -> bool:
    try:
        import warp  # noqa: F401
        from mujoco.mjx.third_party import mujoco_warp  # noqa: F401
    except (ImportError, RuntimeError):
        return False
    return True


HAVE_WARP = importlib.util.find_spec("warp") is not None and _warp_importable()
needs_warp = pytest.mark.skipif(not HAVE_WARP, reason="warp-lang (MuJoCo Warp) not installed")

# Danger scripts compared between backends: antagonists fighting, forearm into torso, foam
# sandwiched (contact diagnostics of both kinds), 60 control steps (0.48 s), ramp 40.
CASES = ("a_fight", "b_contact", "c_thick_foam")
STEPS, RAMP = 60, 40


def test_config_rejects_unknown_backend():
    with pytest.raises(ValueError, match="impl"):
        ArmConfig(impl="cuda")
    with pytest.raises(ValueError, match="warp_max_arms"):
        ArmConfig(impl="warp", warp_max_arms=0)


def test_auto_backend_is_jax_off_gpu():
    """impl="auto" (the default) resolves to MJX's JAX implementation when JAX has no GPU."""
    from sims.arm import resolve_impl

    assert ArmConfig().impl == "auto"
    if jax.default_backend() != "gpu":
        assert resolve_impl("auto") == "jax"
    assert resolve_impl("jax") == "jax" and resolve_impl("warp") == "warp"
    with pytest.raises(ValueError, match="impl"):
        resolve_impl("cuda")


@pytest.mark.skipif(HAVE_WARP, reason="warp-lang is installed")
def test_missing_warp_names_the_install():
    with pytest.raises(ImportError, match="pip install warp-lang"):
        make_arm(config=ArmConfig(impl="warp"))


@pytest.fixture(scope="module")
def warp_arm():
    if not HAVE_WARP:
        pytest.skip("warp-lang (MuJoCo Warp) not installed")
    return make_arm(config=ArmConfig(impl="warp", warp_max_arms=8))


def _danger_runs(arm):
    cases = {c.name: c for c in scenarios.danger_cases(arm)}
    sel = [cases[n] for n in CASES]
    models, in_axes = stack([c.model for c in sel])
    n = len(sel)
    cmds = scenarios.ramp_commands(arm, [c.target for c in sel], steps=STEPS, ramp=RAMP)
    states = jax.vmap(arm.plant.init, in_axes=(0, in_axes))(jax.random.split(jax.random.key(0), n), models)
    run = jax.jit(open_loop(arm.plant, in_axes))
    _, meas = run(jax.random.split(jax.random.key(1), n), cmds, states, models)
    return jax.device_get(meas)


@needs_warp
def test_warp_step_shapes_and_finite(warp_arm):
    arm, n = warp_arm, 3
    assert type(arm.model._impl).__name__ == "ModelWarp"
    models, in_axes = randomize(arm.nominal, jax.random.split(jax.random.key(1), n))
    keys = jax.random.split(jax.random.key(2), n)
    state = jax.vmap(arm.plant.init, in_axes=(0, in_axes))(keys, models)
    step = jax.jit(jax.vmap(arm.plant.step, in_axes=(0, 0, 0, in_axes)))
    cmd = jnp.broadcast_to(arm.wire0, (n, arm.plant.n_muscles))
    for _ in range(3):
        state, meas = step(keys, cmd, state, models)
    m, j = arm.plant.n_muscles, arm.plant.n_joints
    assert meas.length.shape == (n, m) and meas.tension.shape == (n, m) and meas.theta.shape == (n, j)
    assert isinstance(meas.extras, Extras) and meas.extras.tension_true.shape == (n, m)
    assert bool(jnp.all(meas.extras.finite))
    for leaf in jax.tree_util.tree_leaves(meas):
        assert bool(jnp.all(jnp.isfinite(leaf)))
    # the contact buffer stays shared by the arms (no arm axis): MuJoCo Warp's layout
    assert state.data._impl.contact__dist.ndim == 1 and state.data.qpos.shape == (n, j)


@needs_warp
def test_warp_matches_jax_on_danger_scripts(warp_arm):
    """Same scripted commands, same arms: tension and diagnostics agree between backends.

    Tolerance 1 N + 1 % of the tension. Both backends run the same model in float32 with
    the same Newton solver and integrator, and the warp substep computes the muscle force
    from the same state as the JAX one (no lag), so only rounding differs: on the CPU the
    largest gap over these runs (up to 560 N) is 0.01 N. The margin (~100x) leaves room
    for GPU reduction order and the solver's early exit, and 1 N is 0.5 % of the safety
    threshold (200 N) that the danger label compares tension with.
    """
    w = _danger_runs(warp_arm)
    j = _danger_runs(make_arm())
    tw, tj = w.extras.tension_true, j.extras.tension_true
    assert np.max(tj) > 400.0  # the scripts do reach dangerous tension
    np.testing.assert_allclose(tw, tj, atol=1.0, rtol=0.01)
    np.testing.assert_allclose(w.theta, j.theta, atol=np.radians(0.5))
    for f in ("torso_contact", "foam_contact", "pulley_jam", "joint_limit", "finite"):
        a, b = getattr(w.extras, f), getattr(j.extras, f)
        assert np.mean(a == b) >= 0.95, f
    i_torso, i_foam = CASES.index("b_contact"), CASES.index("c_thick_foam")
    assert w.extras.torso_contact[i_torso].any() and w.extras.foam_contact[i_foam].any()
    assert not w.extras.torso_contact[i_foam].any() and not w.extras.foam_contact[i_torso].any()
    for f in ("torso_force", "foam_force"):
        np.testing.assert_allclose(getattr(w.extras, f), getattr(j.extras, f), atol=1.0, rtol=0.02)


@needs_warp
def test_warp_contact_overflow_is_flagged():
    """More touching arms than the shared contact buffer holds: no arm passes silently.

    MuJoCo Warp counts contacts (and broadphase candidates) over all arms of the batch,
    so an overflow cannot be pinned on one arm: every arm is flagged and frozen.
    """
    arm = make_arm(config=ArmConfig(impl="warp", warp_max_arms=1), theta0=scenarios.TORSO)
    fat = scenarios._scale_radius(arm.nominal, arm.info.body_geoms, scale=1.5)  # touches at t=0
    qpos0 = np.asarray(arm.plant.init(None, arm.nominal).data.qpos)
    for n, overflow in ((1, False), (6, True)):
        models, in_axes = stack([fat] * n)
        keys = jax.random.split(jax.random.key(0), n)
        state = jax.vmap(arm.plant.init, in_axes=(0, in_axes))(keys, models)
        step = jax.jit(jax.vmap(arm.plant.step, in_axes=(0, 0, 0, in_axes)))
        cmd = jnp.broadcast_to(arm.wire0, (n, arm.plant.n_muscles))
        state, meas = step(keys, cmd, state, models)
        if overflow:
            assert not np.any(meas.extras.finite)
            np.testing.assert_array_equal(np.asarray(state.data.qpos), np.broadcast_to(qpos0, (n, qpos0.size)))
        else:
            assert np.all(meas.extras.finite) and np.all(meas.extras.torso_contact)


@needs_warp
def test_tiled_warp_loop_state_steps(warp_arm):
    """experiments.tile_state keeps MuJoCo Warp's shared contact buffer once, so the tiled
    state (the snapshot evaluation's K x N arms) steps; tiling it per arm was refused by MJX."""
    from dan_jax import experiments, loop, network
    from dan_jax.loop import LoopConfig, LoopParams

    arm, n = warp_arm, 2
    models, axes = randomize(arm.nominal, jax.random.split(jax.random.key(1), n))
    v = network.init(jax.random.key(0), arm.plant.n_muscles)
    state = jax.vmap(lambda k, m: loop.init(k, arm.plant, arm.geometric, v, m, LoopParams()), in_axes=(0, axes))(
        jax.random.split(jax.random.key(2), n), models
    )
    tiled = experiments.tile_state(state, 2)
    assert tiled.plant.data._impl.contact__dist.shape == state.plant.data._impl.contact__dist.shape
    assert tiled.plant.data.qpos.shape == (2 * n, arm.plant.n_joints)
    fn = loop.batched_rollout(arm.plant, arm.geometric, LoopConfig(learn=False), model_axes=axes)
    out, rec = fn(tiled, experiments._tile(models, 2, axes), LoopParams(), 3)
    assert bool(jnp.all(jnp.isfinite(out.plant.data.qpos)))
    # the copies of an arm start alike and see the same keys: they stay identical
    np.testing.assert_array_equal(np.asarray(out.plant.data.qpos[:n]), np.asarray(out.plant.data.qpos[n:]))
