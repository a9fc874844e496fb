"""Any MJCF with spatial-tendon muscles becomes a length-controlled arm (second model)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from sims.arm import make_arm
from sims.config import ArmConfig
from sims.randomize import MJX_FIELDS, RandomizeParams, randomize
from sims.rollout import open_loop

# A planar 2-DOF arm: shoulder and elbow hinges, 4 tendons (one biarticular, one wrapping a
# cylinder at the elbow), an old position actuator that the loader must replace.
XML = """
<mujoco model="planar2">
  <compiler angle="radian"/>
  <option timestep="0.005"/>
  <default><joint damping="0.1"/><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <site name="o_flex" pos="0.04 0 0.08"/>
    <site name="o_ext" pos="-0.04 0 0.08"/>
    <body name="upper">
      <joint name="shoulder" axis="0 -1 0" range="-1 1.5"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.25" size="0.02" mass="0.5"/>
      <site name="i_flex" pos="0.02 0 -0.08"/>
      <site name="i_ext" pos="-0.02 0 -0.08"/>
      <site name="eo_flex" pos="0.02 0 -0.12"/>
      <site name="eo_ext" pos="-0.02 0 -0.12"/>
      <site name="side" pos="-0.04 0 -0.25"/>
      <geom name="wrap" type="cylinder" pos="0 0 -0.25" zaxis="0 1 0" size="0.015 0.01"/>
      <body name="fore" pos="0 0 -0.25">
        <joint name="elbow" axis="0 -1 0" range="0 2.2"/>
        <geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.02" mass="0.3"/>
        <site name="ei_flex" pos="0.015 0 -0.06"/>
        <site name="ei_ext" pos="-0.02 0 0.01"/>
        <site name="tip" pos="0 0 -0.2"/>
      </body>
    </body>
  </worldbody>
  <tendon>
    <spatial name="flexor"><site site="o_flex"/><site site="i_flex"/></spatial>
    <spatial name="extensor"><site site="o_ext"/><site site="i_ext"/></spatial>
    <spatial name="bi_flexor"><site site="o_flex"/><site site="eo_flex"/><site site="ei_flex"/></spatial>
    <spatial name="el_ext"><site site="eo_ext"/><geom geom="wrap" sidesite="side"/><site site="ei_ext"/></spatial>
  </tendon>
  <actuator><position joint="shoulder" kp="10"/></actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def arm2():
    return make_arm(XML, ArmConfig(jam_lengths={}, ee_site="tip"))


def test_loader_replaces_actuators_with_muscle_motors(arm2):
    """Every spatial tendon is a muscle driven by one tendon motor; old actuators are gone."""
    m = arm2.mj_model
    assert arm2.muscle_names == ("flexor", "extensor", "bi_flexor", "el_ext")
    assert m.nu == 4 and all(int(t) == int(mujoco.mjtTrn.mjTRN_TENDON) for t in m.actuator_trntype)
    assert arm2.joint_names == ("shoulder", "elbow") and m.opt.timestep == pytest.approx(0.002)


def test_loader_geometric_model_matches_its_tendons(arm2):
    """The second model's g + stretch equals its own MuJoCo tendon lengths."""
    theta = jnp.array([0.4, 1.0], jnp.float32)
    # compiled: op-by-op evaluation of the MJX model takes most of a minute
    l = jax.jit(arm2.geometric.muscle_length)(theta, jnp.float32(15.0))
    s = jax.jit(arm2.fns.holding_tension)(theta, jnp.float32(15.0))
    from sims.muscle import stretch_for_tension

    d = mujoco.MjData(arm2.mj_model)
    d.qpos[:] = np.asarray(theta)
    mujoco.mj_fwdPosition(arm2.mj_model, d)
    np.testing.assert_allclose(np.asarray(l + stretch_for_tension(s, arm2.muscle)), d.ten_length * 1e3, atol=0.05)
    tip = np.asarray(jax.jit(arm2.geometric.forward_kinematics)(theta))
    np.testing.assert_allclose(
        tip, d.site_xpos[mujoco.mj_name2id(arm2.mj_model, mujoco.mjtObj.mjOBJ_SITE, "tip")], atol=1e-5
    )


def test_loader_arm_randomizes_and_reaches_target(arm2):
    """The second model randomizes (batched fields) and its nominal copies track g's target."""
    # small spreads: this light arm has ~2 cm moment arms, so the default payload and
    # friction (sized for the Musashi arm) would dominate it
    models, _ = randomize(arm2.nominal, jax.random.split(jax.random.key(0), 2))
    assert all(getattr(models.mjx, f).shape[0] == 2 for f in MJX_FIELDS)
    assert not np.array_equal(np.asarray(models.mjx.site_pos[0]), np.asarray(models.mjx.site_pos[1]))
    zero = RandomizeParams(
        site_std=0.0,
        wire_std=0.0,
        stiffness_log_std=0.0,
        foam_lo=1.0,
        foam_hi=1.0,
        body_grow=0.0,
        jam_shift=0.0,
        friction_lo=0.02,
        friction_hi=0.02,
        damping_lo=1.0,
        damping_hi=1.0,
        payload=0.0,
    )
    models, in_axes = randomize(arm2.nominal, jax.random.split(jax.random.key(0), 2), zero)
    target = jnp.array([0.5, 1.2], jnp.float32)
    l = jax.jit(arm2.geometric.muscle_length)(target, jnp.float32(15.0))
    cmds = jnp.tile(l, (2, 150, 1))
    states = jax.vmap(arm2.plant.init, in_axes=(0, in_axes))(jax.random.split(jax.random.key(1), 2), models)
    _, meas = jax.jit(open_loop(arm2.plant, in_axes))(jax.random.split(jax.random.key(2), 2), cmds, states, models)
    assert bool(np.all(meas.extras.finite))
    assert np.all(np.abs(np.asarray(meas.theta[:, -1]) - np.asarray(target)) < 0.25)
