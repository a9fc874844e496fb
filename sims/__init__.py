"""Simulated tendon-driven arms (MJX) that stand in for the robot.

* `sims.arm.make_arm` -> `Arm` (plant, nominal model, geometric model) from the built-in
  Musashi-like arm (`musashi_arm.xml`) or any MJCF with spatial-tendon muscles
  (`sims.mjcf` loader).
* `sims.muscle`: the series-elastic muscle law (pure JAX).
* `sims.randomize.randomize`: batched, seeded actual arms + ``in_axes``.
* `sims.scenarios`: scripted commands producing each danger cause.
* `sims.controllability`: can positive tensions produce any joint torque?
* `sims.render`: offscreen pictures.
* `sims.inspect`: a user's MJCF -> muscles, length ranges, tensions and the constants
  scaled to it (``python -m sims.inspect MODEL.xml``).

Shared by the scripts (impure: arguments, files, printing): `sims.scripts` (the
examples' setup), `sims.bench` (benchmark plumbing), `sims.calibration` (the
calibration protocol), `sims.cli` (the ``--model`` argument type).

`sims` imports `dan_jax`; `dan_jax` never imports `sims` or MuJoCo.
"""
