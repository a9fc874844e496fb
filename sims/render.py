"""Offscreen pictures of the arm in a safe and in a dangerous posture (README figure).

The posture comes from simulation, not from setting joint angles: the scripted command of
`sims.scenarios` is run through the plant and the final physics state is drawn with
MuJoCo's renderer, muscles coloured by tension (green 0 N -> red >= f_thre).

Usage (CPU, EGL or OSMesa)::

    MUJOCO_GL=egl python -m sims.render --out docs/img
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from sims import scenarios  # noqa: E402
from sims.arm import make_arm  # noqa: E402
from sims.randomize import stack  # noqa: E402
from sims.rollout import open_loop  # noqa: E402


def simulate(arm, cases, steps: int = 100):
    """Final qpos and per-muscle tension [N] of each case after its scripted command."""
    models, in_axes = stack([c.model for c in cases])
    cmds = scenarios.ramp_commands(arm, [c.target for c in cases], steps=steps, ramp=steps // 2)
    n = len(cases)
    states = jax.vmap(arm.plant.init, in_axes=(0, in_axes))(jax.random.split(jax.random.key(0), n), models)
    final, meas = jax.jit(open_loop(arm.plant, in_axes))(jax.random.split(jax.random.key(1), n), cmds, states, models)
    return np.asarray(final.data.qpos), np.asarray(meas.extras.tension_true[:, -1])


def draw(mj_model, qpos, tension, path, f_thre=200.0, size=(640, 640), geom_size=None):
    """Render one posture to ``path`` (PNG); tendons coloured by tension."""
    import matplotlib.image as mpimg

    m = mj_model
    if geom_size is not None:
        m.geom_size[:] = geom_size
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    for k, f in enumerate(tension):
        u = float(np.clip(f / f_thre, 0.0, 1.0))
        m.tendon_rgba[k] = (u, 1.0 - 0.8 * u, 0.1, 1.0)
        m.tendon_width[k] = 0.003 + 0.004 * u
    cam = mujoco.MjvCamera()
    cam.lookat[:] = (0.05, -0.12, 1.1)
    cam.distance, cam.azimuth, cam.elevation = 1.3, 140.0, -12.0  # front-right view
    with mujoco.Renderer(m, size[1], size[0]) as r:
        r.update_scene(d, camera=cam)
        img = r.render()
    mpimg.imsave(path, img)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/img")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    arm = make_arm()
    by_name = {c.name: c for c in scenarios.danger_cases(arm)}
    safe = scenarios.Case("safe", "none", arm.nominal, scenarios.NEUTRAL)
    danger = by_name["b_contact"]
    qpos, ten = simulate(arm, [safe, danger])
    for i, (name, case) in enumerate((("arm_safe", safe), ("arm_danger", danger))):
        m = arm.mj_model
        draw(m, qpos[i], ten[i], os.path.join(args.out, name + ".png"), geom_size=np.asarray(case.model.mjx.geom_size))
        print(name, "max tension %.0f N" % ten[i].max(), "->", os.path.join(args.out, name + ".png"))


if __name__ == "__main__":
    main()
