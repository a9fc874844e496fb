"""The built-in Musashi-like arm: dangers from physics, geometric model, randomization, errors."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sims import controllability, scenarios
from sims.arm import Extras, make_arm
from sims.config import ArmConfig
from sims.muscle import default_params, stretch_for_tension, tension
from sims.randomize import MJX_FIELDS, MUSCLE_FIELDS, RandomizeParams, randomize, stack
from sims.rollout import open_loop

F_THRE = 200.0  # [N] the paper's safety threshold


@pytest.fixture(scope="module")
def arm():
    return make_arm()


@pytest.fixture(scope="module")
def runs(arm):
    """One batched rollout (compiled once) of every danger case plus a non-finite arm."""
    cases = scenarios.danger_cases(arm)
    broken = scenarios.with_fields(arm.nominal, body_mass=np.full(arm.mj_model.nbody, np.nan))
    models, in_axes = stack([c.model for c in cases] + [broken])
    targets = [c.target for c in cases] + [scenarios.NEUTRAL]
    cmds = scenarios.ramp_commands(arm, targets, steps=100, ramp=50)
    n = len(targets)
    states = jax.vmap(arm.plant.init, in_axes=(0, in_axes))(jax.random.split(jax.random.key(0), n), models)
    run = jax.jit(open_loop(arm.plant, in_axes))
    _, meas = run(jax.random.split(jax.random.key(1), n), cmds, states, models)
    meas = jax.device_get(meas)
    names = [c.name for c in cases] + ["broken"]
    return {name: jax.tree_util.tree_map(lambda x, i=i: x[i], meas) for i, name in enumerate(names)}


def _hold_peak(meas):
    return float(np.max(meas.extras.tension_true[50:]))


def test_antagonists_fight_when_wires_are_short(runs):
    """(a) Two antagonist wires 12 mm shorter than g assumes pass f_thre at a free posture."""
    bad, ok = runs["a_fight"], runs["a_removed"]
    assert _hold_peak(bad) > F_THRE and _hold_peak(ok) < F_THRE
    for m in (bad, ok):
        assert not (m.extras.torso_contact.any() or m.extras.foam_contact.any() or m.extras.pulley_jam.any())


def test_forearm_torso_contact_raises_tension(runs):
    """(b) The forearm driven into the torso passes f_thre; without the torso it does not."""
    bad, ok = runs["b_contact"], runs["b_removed"]
    assert _hold_peak(bad) > F_THRE and bad.extras.torso_contact[50:].any()
    assert _hold_peak(ok) < F_THRE and not ok.extras.torso_contact.any()


def test_foam_sandwich_at_deep_flexion_raises_tension(runs):
    """(c) Thick foam squeezed at deep elbow flexion passes f_thre; without foam it does not."""
    bad, ok = runs["c_thick_foam"], runs["c_removed"]
    assert _hold_peak(bad) > F_THRE and bad.extras.foam_contact[50:].any()
    assert _hold_peak(ok) < F_THRE and not ok.extras.foam_contact.any()


def test_pulley_jam_raises_tension(runs):
    """(d) An elastic unit jammed in its pulley passes f_thre; without the jam it does not."""
    bad, ok = runs["d_jam"], runs["d_removed"]
    assert _hold_peak(bad) > F_THRE and bad.extras.pulley_jam[50:].any()
    assert _hold_peak(ok) < F_THRE and not ok.extras.pulley_jam.any()


def test_nominal_arm_tracks_free_posture(runs):
    """The nominal arm commanded by g (gravity-compensated) settles near the target."""
    err = np.abs(runs["a_removed"].theta[-1] - scenarios.NEUTRAL)
    assert np.degrees(err[:4]).max() < 6.0 and np.degrees(err[4]) < 15.0


def test_non_finite_physics_is_held_and_flagged(runs):
    """An arm whose physics goes NaN reports finite=False; its outputs and other arms stay finite."""
    bad = runs["broken"]
    assert not bad.extras.finite[-1]
    for leaf in jax.tree_util.tree_leaves(bad):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    assert all(runs[k].extras.finite.all() for k in runs if k != "broken")


def test_measurement_has_shapes_and_extras(runs, arm):
    """Measurements are per muscle / per joint and extras is the diagnostics NamedTuple."""
    m = runs["a_removed"]
    assert m.length.shape == (100, arm.plant.n_muscles) and m.tension.shape == (100, arm.plant.n_muscles)
    assert m.theta.shape == (100, arm.plant.n_joints)
    assert isinstance(m.extras, Extras)


def test_g_matches_nominal_tendon_lengths(arm):
    """g(theta, f) + s(holding tension) equals MuJoCo's nominal tendon length [mm]."""
    rng = np.random.default_rng(0)
    lo, hi = np.asarray(arm.geometric.joint_lower), np.asarray(arm.geometric.joint_upper)
    g = jax.jit(arm.geometric.muscle_length)
    hold = jax.jit(arm.fns.holding_tension)
    d = mujoco.MjData(arm.mj_model)
    for _ in range(3):
        theta = rng.uniform(lo, hi).astype(np.float32)
        f_t = jnp.float32(20.0)
        l = np.asarray(g(jnp.asarray(theta), f_t))
        s = np.asarray(stretch_for_tension(hold(jnp.asarray(theta), f_t), arm.muscle))
        d.qpos[np.asarray(arm.info.qpos_adr)] = theta
        mujoco.mj_fwdPosition(arm.mj_model, d)
        ref = d.ten_length[np.asarray(arm.info.muscle_tendon)] * 1e3
        np.testing.assert_allclose(l + s, ref, atol=0.05)


def test_geometric_model_is_differentiable(arm):
    """dg/dtheta is finite (the IK and modification steps differentiate g)."""
    jac = jax.jit(jax.jacfwd(arm.geometric.muscle_length))(arm.theta0, jnp.float32(20.0))
    assert jac.shape == (arm.plant.n_muscles, arm.plant.n_joints) and np.all(np.isfinite(jac))


def test_layout_is_controllable_over_workspace(arm):
    """Positive tensions produce every joint torque direction at >= 95% of postures."""
    frac = controllability.controllable_fraction(
        arm.mj_model, arm.info, np.asarray(arm.geometric.joint_lower), np.asarray(arm.geometric.joint_upper), n=60
    )
    assert frac >= 0.95


def test_arm_has_biarticular_muscle(arm):
    """Biceps has moment arms at both the shoulder and the elbow."""
    jac = controllability.moment_arms(arm.mj_model, arm.info, np.asarray(arm.theta0))
    b = arm.muscle_names.index("biceps")
    assert np.abs(jac[b, :3]).max() > 5.0 and abs(jac[b, 3]) > 5.0


def test_elastic_law_inverse_and_slack():
    """stretch_for_tension inverts the static law; a slack unit carries no tension."""
    p = default_params(3)
    f = jnp.array([0.0, 20.0, 300.0])
    s = stretch_for_tension(f, p)
    np.testing.assert_allclose(tension(s, jnp.zeros(3), p), f, rtol=1e-5, atol=1e-4)
    assert float(tension(jnp.array([-1.0]), jnp.array([50.0]), default_params(1))[0]) == 0.0


def test_randomize_batches_only_changed_fields(arm):
    """in_axes is 0 exactly at the randomized fields; every other leaf is the nominal one."""
    models, in_axes = randomize(arm.nominal, jax.random.split(jax.random.key(0), 3))
    ax_mjx = {k: getattr(in_axes.mjx, k) for k in MJX_FIELDS}
    assert all(v == 0 for v in ax_mjx.values())
    batched = [a for a in jax.tree_util.tree_leaves(in_axes) if a == 0]
    assert len(batched) == len(MJX_FIELDS) + len(MUSCLE_FIELDS)
    for f in MJX_FIELDS:
        assert getattr(models.mjx, f).shape[0] == 3
    assert models.mjx.geom_friction is arm.nominal.mjx.geom_friction


def test_randomize_identical_and_distinct_keys(arm):
    """Equal keys give equal arms; different keys give different arms."""
    k = jax.random.key(3)
    models, _ = randomize(arm.nominal, jnp.stack([k, k, jax.random.key(4)]))
    for f in ("site_pos", "geom_size", "body_mass"):
        x = np.asarray(getattr(models.mjx, f))
        assert np.array_equal(x[0], x[1]) and not np.array_equal(x[0], x[2])
    o = np.asarray(models.muscle.offset)
    assert np.array_equal(o[0], o[1]) and not np.array_equal(o[0], o[2])


def test_randomize_rejects_non_finite_params(arm):
    """A NaN spread is a ValueError naming the parameter."""
    with pytest.raises(ValueError, match="site_std"):
        randomize(arm.nominal, jax.random.split(jax.random.key(0), 2), RandomizeParams(site_std=float("nan")))


def test_wrong_command_shape_is_rejected(arm):
    """A command with the wrong number of muscles raises before any physics runs."""
    state = arm.plant.init(jax.random.key(0), arm.nominal)
    with pytest.raises(ValueError, match="command must have shape"):
        arm.plant.step(jax.random.key(0), jnp.zeros(3), state, arm.nominal)


def test_model_without_tendons_is_rejected():
    """An MJCF with no spatial tendons is a ValueError."""
    xml = "<mujoco><worldbody><body><joint type='hinge'/><geom size='.1'/></body></worldbody></mujoco>"
    with pytest.raises(ValueError, match="no spatial tendons"):
        make_arm(xml)


def test_non_finite_config_is_rejected():
    """A non-finite ArmConfig number is a ValueError naming the field."""
    with pytest.raises(ValueError, match="k_lin"):
        make_arm(config=dataclasses.replace(ArmConfig(), k_lin=float("inf")))
