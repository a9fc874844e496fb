"""Inspect a tendon-driven MJCF arm and suggest the safety / learning constants for it.

    python -m sims.inspect MODEL.xml            # a table
    python -m sims.inspect MODEL.xml --json     # the same report as JSON

Reports the muscles (spatial tendons, `sims.mjcf`) and joints found, each muscle's length
range over the joint limits, its tension at rest, and suggests ``f_thre``, ``C_diff`` and
the initial-training noise ``C_st`` scaled to this model.

What is measured (the geometric model of `sims.geometric`, evaluated with MuJoCo's C
library, which takes milliseconds, instead of MJX, which compiles for a minute on a CPU):

* **length range** [mm]: the muscle length ``l = g(theta, f_target)`` (path length minus
  the elastic stretch that carries the holding tension) over joint angles drawn uniformly
  within the geometric model's limits (and every corner of the limit box for up to 8
  joints), with ``f_target = PretrainParams.f_target``, as the initial training uses it.
* **resting tension** [N]: the tension that holds the default posture against gravity
  with the initial target tension (``ArmConfig.init_tension``), as the arm starts.
* **motion tension** [N]: the median and 99th percentile of the holding tension over the
  sampled postures with target tensions drawn from ``CommandParams``' range.

The scaling rule. The paper's constants are Musashi's, in mm and N: ``f_thre = 200 N``,
``C_diff = 20 mm``, ``C_st = 3 mm``. The built-in arm stands in for Musashi, so the same
measurements on it are the reference, and

* ``C_diff`` and ``C_st`` scale with the length scale ``s_l``: the median over muscles of
  the length range, this model's over the built-in arm's. ``C_diff`` is a distance between
  muscle-length vectors and ``C_st`` a noise on them; on an arm whose muscles move a tenth
  as far, 20 mm keeps almost no data and 3 mm noise hides the posture.
* ``f_thre`` keeps the built-in arm's margin above normal tensions: the tension scale
  ``T`` is the largest 99th-percentile motion tension of any muscle, and
  ``f_thre = T + (200 N - T_built-in)``. Danger in the paper's sense is a tension
  excess from model error, contact or jam (a few mm of stretch error times the
  stiffness), which does not grow with the arm's load; what grows is the tension needed
  to merely hold a posture. Scaling 200 N by a ratio would lift the margin too (a heavy
  arm then never sees danger); not moving it labels a heavy arm dangerous whenever it
  holds itself up.

A suggestion is a starting point, not a calibration: danger also comes from contacts and
model error, which this does not simulate. The examples apply it with ``--auto-scale``
(``sims.scripts``); an explicitly typed ``--f-thre`` / ``--c-diff`` wins.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from typing import Any

import mujoco
import numpy as np

from dan_jax import cli
from dan_jax.params import CommandParams, OnlineParams, PretrainParams, SafetyParams
from sims import cli as sims_cli
from sims import mjcf
from sims.config import ArmConfig

#: samples of joint angles over the limit box
N_SAMPLES = 2048


def _stretch(f, k_lin, k_quad):
    """``sims.muscle.stretch_for_tension`` in NumPy [mm] (f [N])."""
    f = np.maximum(f, 0.0)
    return 2.0 * f / (k_lin + np.sqrt(k_lin * k_lin + 4.0 * k_quad * f))


class _Geometric:
    """The geometric model of `sims.geometric.make_geometric` on MuJoCo's C library."""

    def __init__(self, mj_model, info, config: ArmConfig):
        self.m, self.info, self.config = mj_model, info, config
        self.d = mujoco.MjData(mj_model)
        self.mt = np.asarray(info.muscle_tendon)
        self.adr = np.asarray(info.qpos_adr)

    def _lengths_bias(self, theta):
        d = self.d
        d.qpos[:] = self.m.qpos0
        d.qpos[self.adr] = theta
        d.qvel[:] = 0.0
        mujoco.mj_forward(self.m, d)
        return d.ten_length[self.mt] * 1e3, d.qfrc_bias[self.adr].copy()

    def lengths_jac_grav(self, theta, h: float = 1e-5):
        """Path lengths [mm], dL/dtheta [m/rad] (central differences) and gravity torque."""
        length, tau = self._lengths_bias(theta)
        jac = np.empty((len(self.mt), len(theta)))
        for j in range(len(theta)):
            e = np.zeros(len(theta))
            e[j] = h
            jac[:, j] = (self._lengths_bias(theta + e)[0] - self._lengths_bias(theta - e)[0]) * 1e-3 / (2 * h)
        return length, jac, tau

    def holding(self, jac, tau_g, f_target):
        f_t = np.broadcast_to(np.asarray(f_target, float), (len(self.mt),)).copy()
        if self.config.gravity_comp:
            a = -jac.T
            r = tau_g - a @ f_t
            f_t = f_t + a.T @ np.linalg.solve(a @ a.T + 1e-6 * np.eye(a.shape[0]), r)
        f_min = self.config.f_min
        return f_min + np.logaddexp(0.0, 2.0 * (f_t - f_min)) / 2.0  # softplus: the smooth floor


def _postures(lower, upper, n: int, seed: int):
    rng = np.random.default_rng(seed)
    th = rng.uniform(lower, upper, size=(n, len(lower)))
    if len(lower) <= 8:  # the extremes of a length are often at a corner of the limit box
        corners = np.array(np.meshgrid(*zip(lower, upper), indexing="ij")).reshape(len(lower), -1).T
        th = np.concatenate([th, corners])
    return th


def measure(model: Any = None, config: ArmConfig | None = None, n_samples: int = N_SAMPLES, seed: int = 0) -> dict:
    """Muscles, joints, length ranges and tensions of an MJCF arm (None: the built-in one).

    Raises:
      ValueError: the model has no muscles or does not load (`sims.mjcf.prepare`).
    """
    from sims import geometric as geo
    from sims.arm import default_posture

    config = ArmConfig() if config is None else config
    mj_model, info = mjcf.prepare(model, config)
    lower, upper = geo.joint_limits(mj_model, config.limit_margin)
    g = _Geometric(mj_model, info, config)
    f_pre = PretrainParams().f_target
    cmd = CommandParams()
    rng = np.random.default_rng(seed + 1)
    lengths, motion = [], []
    for th in _postures(lower, upper, n_samples, seed):
        length, jac, tau = g.lengths_jac_grav(th)
        lengths.append(length - _stretch(g.holding(jac, tau, f_pre), config.k_lin, config.k_quad))
        motion.append(g.holding(jac, tau, rng.uniform(cmd.f_low, cmd.f_high, len(info.muscle_names))))
    lengths, motion = np.asarray(lengths), np.asarray(motion)
    theta0 = default_posture(lower, upper, info.joint_names)
    _, jac0, tau0 = g.lengths_jac_grav(theta0)
    rest = g.holding(jac0, tau0, config.init_tension)
    muscles = [
        {
            "name": n,
            "length_min_mm": float(lengths[:, k].min()),
            "length_max_mm": float(lengths[:, k].max()),
            "length_range_mm": float(np.ptp(lengths[:, k])),
            "rest_tension_N": float(rest[k]),
            "motion_tension_median_N": float(np.median(motion[:, k])),
            "motion_tension_p99_N": float(np.percentile(motion[:, k], 99)),
        }
        for k, n in enumerate(info.muscle_names)
    ]
    joints = [
        {"name": n, "lower_rad": float(lo), "upper_rad": float(hi)} for n, lo, hi in zip(info.joint_names, lower, upper)
    ]
    name = "built-in" if model is None else "MJCF string" if str(model).lstrip().startswith("<") else str(model)
    return {
        "model": name,
        "muscles": muscles,
        "joints": joints,
        "postures_sampled": len(lengths),
        "length_scale_mm": float(np.median([m["length_range_mm"] for m in muscles])),
        "tension_scale_N": float(max(m["motion_tension_p99_N"] for m in muscles)),
    }


@functools.lru_cache(maxsize=1)
def _reference() -> dict:
    return measure(None)


def suggest(report: dict, reference: dict | None = None) -> dict:
    """``f_thre`` / ``C_diff`` / ``C_st`` for the measured model (the rule: module docstring)."""
    ref = _reference() if reference is None else reference
    s_l = report["length_scale_mm"] / ref["length_scale_mm"]
    shift = report["tension_scale_N"] - ref["tension_scale_N"]
    return {
        "length_scale": s_l,
        "tension_shift_N": shift,
        "f_thre": SafetyParams().f_thre + shift,
        "c_diff": OnlineParams().c_diff * s_l,
        "noise_std": PretrainParams().noise_std * s_l,
        "reference": {
            "length_scale_mm": ref["length_scale_mm"],
            "tension_scale_N": ref["tension_scale_N"],
            "f_thre": SafetyParams().f_thre,
            "c_diff": OnlineParams().c_diff,
            "noise_std": PretrainParams().noise_std,
        },
    }


def inspect(model: Any = None, n_samples: int = N_SAMPLES, seed: int = 0) -> dict:
    """The report of :func:`measure`, with what :func:`suggest` makes of it under ``"suggestion"``."""
    r = measure(model, n_samples=n_samples, seed=seed)
    r["suggestion"] = suggest(r)
    return r


def table(r: dict) -> str:
    """The report as aligned text."""
    w = max(len(m["name"]) for m in r["muscles"])
    lines = [
        (
            f"{r['model']}: {len(r['muscles'])} muscles, {len(r['joints'])} joints "
            f"({r['postures_sampled']} postures within the joint limits)"
        ),
        "",
        f"{'muscle':<{w}}  {'length min':>10}  {'max':>7}  {'range':>7}  {'rest':>7}  {'motion':>7}  {'p99':>7}",
        f"{'':<{w}}  {'[mm]':>10}  {'[mm]':>7}  {'[mm]':>7}  {'[N]':>7}  {'[N]':>7}  {'[N]':>7}",
    ]
    for m in r["muscles"]:
        lines.append(
            f"{m['name']:<{w}}  {m['length_min_mm']:>10.1f}  {m['length_max_mm']:>7.1f}  "
            f"{m['length_range_mm']:>7.1f}  {m['rest_tension_N']:>7.1f}  {m['motion_tension_median_N']:>7.1f}  "
            f"{m['motion_tension_p99_N']:>7.1f}"
        )
    lines.append("")
    lines += [f"joint {j['name']}: [{j['lower_rad']:.3f}, {j['upper_rad']:.3f}] rad" for j in r["joints"]]
    s = r.get("suggestion")
    if s:
        ref = s["reference"]
        lines += [
            "",
            (
                f"length scale {r['length_scale_mm']:.1f} mm (built-in {ref['length_scale_mm']:.1f} mm): "
                f"x{s['length_scale']:.3g}; tension scale {r['tension_scale_N']:.1f} N "
                f"(built-in {ref['tension_scale_N']:.1f} N): {s['tension_shift_N']:+.1f} N"
            ),
            (
                f"suggested: --f-thre {s['f_thre']:.4g}  (paper {ref['f_thre']:g} N)   "
                f"--c-diff {s['c_diff']:.4g}  (paper {ref['c_diff']:g} mm)   "
                f"noise C_st {s['noise_std']:.3g} mm (paper {ref['noise_std']:g} mm); "
                "the examples apply them with --auto-scale"
            ),
        ]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = cli.ArgumentParser(prog="python -m sims.inspect", description=__doc__.splitlines()[0])
    p.add_argument("model", type=sims_cli.model, help="MJCF file of a tendon-driven arm")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--samples", type=cli.count(1, 10**6), default=N_SAMPLES, help="random postures sampled")
    p.add_argument("--seed", type=cli.seed, default=0)
    return p


def parse_args(argv=None):
    return build_parser().parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    r = inspect(args.model, n_samples=args.samples, seed=args.seed)
    print(json.dumps(r, indent=2) if args.json else table(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
