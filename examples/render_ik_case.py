"""Render the paper case of a ``prioritized_ik.py`` run: its two postures (impure: files).

    python examples/render_ik_case.py OUT/metrics.json docs/img    # -> ik_first.png, ik_resolved.png

The postures are drawn on the *nominal* arm (the randomized arm they were executed
on differs by a few mm in attachments and sizes). Offscreen MuJoCo rendering
(``MUJOCO_GL=egl`` by default; ``osmesa`` without a GPU driver).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from dan_jax import cli


def build_parser():
    p = cli.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("metrics", type=cli.json_file("paper_case"), help="prioritized_ik.py's metrics.json")
    p.add_argument("out", type=cli.out_dir(), help="folder for ik_first.png and ik_resolved.png")
    return p


def parse_args(argv=None):
    args = build_parser().parse_args(argv)
    args.metrics, args.out = Path(args.metrics), Path(args.out)
    return args


def main(argv=None):
    args = parse_args(argv)
    case = json.loads(args.metrics.read_text())["paper_case"]
    os.environ.setdefault("MUJOCO_GL", "egl")
    from sims import render
    from sims.arm import make_arm

    arm = make_arm()
    args.out.mkdir(parents=True, exist_ok=True)
    for name, key in (("ik_first", "theta_first_rad"), ("ik_resolved", "theta_second_rad")):
        qpos = arm.mj_model.qpos0.copy()
        qpos[np.asarray(arm.info.qpos_adr)] = np.asarray(case[key])
        render.draw(arm.mj_model, qpos, np.zeros(arm.geometric.n_muscles), str(args.out / f"{name}.png"))
    print(
        f"arm {case['arm']}, target {case['target']}: p_pred {case['p_first']:.2f} -> {case['p_second']:.2f}; "
        f"wrote {args.out / 'ik_first.png'} and {args.out / 'ik_resolved.png'}"
    )


if __name__ == "__main__":
    main()
