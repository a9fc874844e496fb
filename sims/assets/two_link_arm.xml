<!-- A small planar arm for "bring your own arm": 2 hinges (shoulder, elbow), 4 muscles
     (an antagonist pair per joint), each a spatial tendon from an origin site to an
     insertion site. Short moment arms (about 1.2 cm) and heavy links: short muscles, large tensions. -->
<mujoco model="two_link_arm">
  <compiler angle="radian"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="torso" pos="0 0 1">
      <geom name="torso" type="box" size="0.05 0.05 0.05" pos="0 0 0.07" mass="5"/>
      <site name="sh_front" pos="0.02 0 0.01"/>
      <site name="sh_back" pos="-0.02 0 0.01"/>
      <body name="upper_arm">
        <joint name="shoulder" type="hinge" axis="0 1 0" range="-1.2 1.2" limited="true" damping="0.5"/>
        <geom name="upper_arm" type="capsule" fromto="0 0 0 0 0 -0.25" size="0.02" mass="2.0"/>
        <site name="up_front" pos="0.012 0 -0.08"/>
        <site name="up_back" pos="-0.012 0 -0.08"/>
        <site name="el_front" pos="0.012 0 -0.12"/>
        <site name="el_back" pos="-0.012 0 -0.12"/>
        <body name="forearm" pos="0 0 -0.25">
          <joint name="elbow" type="hinge" axis="0 1 0" range="0 2.0" limited="true" damping="0.5"/>
          <geom name="forearm" type="capsule" fromto="0 0 0 0 0 -0.22" size="0.015" mass="1.5"/>
          <site name="fo_front" pos="0.012 0 -0.06"/>
          <site name="fo_back" pos="-0.012 0 -0.06"/>
          <site name="hand" pos="0 0 -0.22"/>
        </body>
      </body>
    </body>
  </worldbody>
  <tendon>
    <spatial name="shoulder_front"><site site="sh_front"/><site site="up_front"/></spatial>
    <spatial name="shoulder_back"><site site="sh_back"/><site site="up_back"/></spatial>
    <spatial name="elbow_front"><site site="el_front"/><site site="fo_front"/></spatial>
    <spatial name="elbow_back"><site site="el_back"/><site site="fo_back"/></spatial>
  </tendon>
</mujoco>
