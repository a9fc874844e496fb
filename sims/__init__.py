"""Simulated tendon-driven arms (MJX) that stand in for the robot.

* `sims.arm.make_arm` -> `Arm` (plant, nominal model, geometric model) from the built-in
  Musashi-like arm (`musashi_arm.xml`) or any MJCF with spatial-tendon muscles
  (`sims.mjcf` loader).
* `sims.muscle`: the series-elastic muscle law (pure JAX).
* `sims.randomize.randomize`: batched, seeded actual arms + ``in_axes``.
* `sims.scenarios`: scripted commands producing each danger cause.
* `sims.controllability`: can positive tensions produce any joint torque?
* `sims.render`: offscreen pictures.

`sims` imports `dan_jax`; `dan_jax` never imports `sims` or MuJoCo.
"""
