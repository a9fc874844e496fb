<!--
  A 5-DOF, 10-muscle tendon-driven right arm modelled on Musashi's (Kawaharazuka et al.).

  Frame: z up, x forward, the right arm on -y. Shoulder centre S = (0, -0.20, 1.35) [m].
  Joints: sh_flex (forward flexion), sh_abd (abduction), sh_rot (internal rotation),
          el_flex (elbow flexion), fa_rot (forearm rotation).
  Muscles are spatial tendons from origin to insertion through via-point sites (and one
  cylinder wrap, the triceps around the elbow). The simulator (sims/arm.py) applies the
  series-elastic muscle law through one <motor tendon=...> per muscle; the actuators here
  are placeholders that the loader replaces.

  Dangers that this geometry can produce (physics only):
    (a) antagonists fight when the actual attachments / wires differ from this nominal model;
    (b) the forearm / hand hits the torso or the waist (contact pairs "body_*");
    (c) the foam covers on the front of upper arm and forearm are sandwiched at deep elbow
        flexion (contact pair "foam_elbow", soft solref/solimp);
    (d) brachialis runs over a pulley (site br_pulley); its elastic unit jams against the
        pulley when the distal segment gets short. Tendon "brachialis__jam" is the proximal
        segment (origin -> pulley) the simulator needs to model the jam.
  Joint ranges here are the ACTUAL arm's; the geometric model uses them shrunk by a margin.
-->
<mujoco model="musashi_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" solver="Newton" iterations="4"
          ls_iterations="8" gravity="0 0 -9.81"/>

  <default>
    <joint damping="0.5" armature="0.01" frictionloss="0.05" limited="true"
           solreflimit="0.01 1"/>
    <geom contype="0" conaffinity="0" condim="1" rgba="0.75 0.75 0.8 1"/>
    <site size="0.005" rgba="0.9 0.2 0.2 1"/>
    <tendon width="0.003" rgba="0.9 0.5 0.1 1"/>
    <default class="foam">
      <geom rgba="0.95 0.9 0.5 0.7"/>
    </default>
  </default>

  <visual>
    <global offwidth="800" offheight="800"/>
  </visual>

  <worldbody>
    <light pos="1.0 -1.0 2.5" dir="-0.4 0.4 -1" directional="true"/>
    <geom name="floor" type="plane" size="1 1 0.01" pos="0 0 0" rgba="0.3 0.3 0.35 1"/>
    <!-- torso (chest+belly) and waist: what the forearm and hand can hit -->
    <geom name="torso" type="capsule" fromto="0 0 1.0 0 0 1.28" size="0.15" rgba="0.55 0.6 0.7 1"/>
    <geom name="waist" type="capsule" fromto="0.02 -0.04 0.93 0.02 0.04 0.93" size="0.12" rgba="0.5 0.55 0.65 1"/>
    <geom name="shoulder_girdle" type="capsule" fromto="0 0.2 1.35 0 -0.16 1.35" size="0.04" rgba="0.55 0.6 0.7 1"/>
    <!-- muscle origins on the torso (world frame) -->
    <site name="da_o" pos="0.025 -0.18 1.45"/>
    <site name="dp_o" pos="-0.025 -0.18 1.45"/>
    <site name="dm_o" pos="0.0 -0.215 1.44"/>
    <site name="pe_o" pos="0.08 -0.05 1.25"/>
    <site name="la_o" pos="-0.08 -0.08 1.12"/>
    <site name="is_o" pos="-0.10 -0.12 1.33"/>
    <site name="bi_o" pos="0.035 -0.19 1.40"/>

    <body name="sh1" pos="0 -0.20 1.35">
      <joint name="sh_flex" axis="0 -1 0" range="-0.55 1.45"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
      <body name="sh2">
        <joint name="sh_abd" axis="-1 0 0" range="-0.15 1.25"/>
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-4 1e-4 1e-4"/>
        <!-- via-points over the humeral head: follow elevation, not axial rotation -->
        <site name="da_v" pos="0.045 0 -0.01"/>
        <site name="dp_v" pos="-0.045 0 -0.01"/>
        <site name="dm_v" pos="0 -0.05 -0.01"/>
        <site name="bi_v1" pos="0.045 0 -0.03"/>
        <body name="upper_arm">
          <joint name="sh_rot" axis="0 0 1" range="-0.75 1.05"/>
          <inertial pos="0 0 -0.14" mass="0.8" diaginertia="0.006 0.006 0.0006"/>
          <geom name="upper_arm" type="capsule" fromto="0 0 0 0 0 -0.28" size="0.03"/>
          <geom name="foam_upper" class="foam" type="capsule" fromto="0.032 0 -0.09 0.032 0 -0.185" size="0.016"/>
          <geom name="elbow_wrap" type="cylinder" pos="0 0 -0.28" zaxis="0 1 0" size="0.02 0.02" rgba="0.6 0.6 0.6 0.3"/>
          <site name="da_i" pos="0.012 -0.03 -0.13"/>
          <site name="dp_i" pos="-0.03 0 -0.13"/>
          <site name="dm_i" pos="0 -0.032 -0.13"/>
          <site name="pe_i" pos="0.02 -0.03 -0.08"/>
          <site name="la_i" pos="0.02 0.025 -0.09"/>
          <site name="is_v" pos="-0.03 -0.035 -0.01"/>
          <site name="is_i" pos="0.0 -0.035 -0.03"/>
          <site name="bi_v2" pos="0.035 0 -0.22"/>
          <site name="br_o" pos="0.02 0 -0.05"/>
          <site name="br_pulley" pos="0.03 0 -0.15" size="0.008" rgba="0.2 0.6 0.9 1"/>
          <site name="tr_o" pos="-0.03 0 -0.08"/>
          <site name="tr_v" pos="-0.035 0 -0.23"/>
          <site name="tr_side" pos="-0.04 0 -0.28"/>
          <body name="forearm" pos="0 0 -0.28">
            <joint name="el_flex" axis="0 -1 0" range="0 2.55"/>
            <inertial pos="0 0 -0.11" mass="0.45" diaginertia="0.003 0.003 0.0003"/>
            <geom name="forearm" type="capsule" fromto="0 0 0 0 0 -0.23" size="0.028"/>
            <geom name="foam_fore" class="foam" type="capsule" fromto="0.030 0 -0.095 0.030 0 -0.19" size="0.016"/>
            <site name="br_i" pos="0.015 0 -0.08"/>
            <site name="tr_i" pos="-0.025 0 0.012"/>
            <site name="pr_o" pos="0.0 0.045 -0.04"/>
            <body name="radius">
              <joint name="fa_rot" axis="0 0 1" range="-1.15 1.15"/>
              <inertial pos="0 0 -0.12" mass="0.05" diaginertia="2e-4 2e-4 1e-4"/>
              <site name="bi_i" pos="-0.0035 -0.0197 -0.045"/>
              <site name="pr_i" pos="-0.022 0 -0.11"/>
              <body name="hand" pos="0 0 -0.25">
                <inertial pos="0 0 0" mass="0.3" diaginertia="3e-4 3e-4 3e-4"/>
                <geom name="hand" type="sphere" size="0.035" rgba="0.8 0.7 0.6 1"/>
                <site name="hand" pos="0 0 0" size="0.01" rgba="0.1 0.8 0.1 1"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- (b) link-body interference: rigid-ish contacts -->
    <pair name="body_forearm_torso" geom1="forearm" geom2="torso" condim="1" solref="0.005 1"/>
    <pair name="body_forearm_waist" geom1="forearm" geom2="waist" condim="1" solref="0.005 1"/>
    <pair name="body_hand_torso" geom1="hand" geom2="torso" condim="1" solref="0.005 1"/>
    <pair name="body_hand_waist" geom1="hand" geom2="waist" condim="1" solref="0.005 1"/>
    <!-- (c) soft foam sandwiched at deep elbow flexion: soft, progressively stiffening -->
    <pair name="foam_elbow" geom1="foam_upper" geom2="foam_fore" condim="1"
          solref="0.02 1" solimp="0.3 0.99 0.02 0.5 2"/>
  </contact>

  <tendon>
    <spatial name="delt_ant"><site site="da_o"/><site site="da_v"/><site site="da_i"/></spatial>
    <spatial name="delt_post"><site site="dp_o"/><site site="dp_v"/><site site="dp_i"/></spatial>
    <spatial name="delt_mid"><site site="dm_o"/><site site="dm_v"/><site site="dm_i"/></spatial>
    <spatial name="pectoralis"><site site="pe_o"/><site site="pe_i"/></spatial>
    <spatial name="latissimus"><site site="la_o"/><site site="la_i"/></spatial>
    <spatial name="infraspinatus"><site site="is_o"/><site site="is_v"/><site site="is_i"/></spatial>
    <!-- biarticular: shoulder flexion + elbow flexion + supination -->
    <spatial name="biceps"><site site="bi_o"/><site site="bi_v1"/><site site="bi_v2"/><site site="bi_i"/></spatial>
    <spatial name="brachialis"><site site="br_o"/><site site="br_pulley"/><site site="br_i"/></spatial>
    <spatial name="triceps"><site site="tr_o"/><site site="tr_v"/><geom geom="elbow_wrap" sidesite="tr_side"/><site site="tr_i"/></spatial>
    <spatial name="pronator"><site site="pr_o"/><site site="pr_i"/></spatial>
    <!-- proximal segment of brachialis (origin -> pulley): lets the simulator model the jam -->
    <spatial name="brachialis__jam" rgba="0 0 0 0"><site site="br_o"/><site site="br_pulley"/></spatial>
  </tendon>
</mujoco>
