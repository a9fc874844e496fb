"""Compare randomization spreads side by side: groups of arms, one `RandomizeParams` each,
in one batch of the calibration protocol (`sim_calibration.py`), one compile.

The two sets below are the exploratory runs behind docs/experiments/calibration.md,
"Choosing the default spreads" (group ``i`` of a set draws its arms from ``fold_in(key(0), offset + i)``):

    python benchmarks/calibration_spreads.py --set first            # 8 arms per group
    python benchmarks/calibration_spreads.py --set second --arms 12 # 12 arms per group
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dan_jax import cli
from dan_jax.params import CommandParams, SafetyParams  # noqa: E402
from sims import calibration as sc  # noqa: E402
from sims.arm import make_arm  # noqa: E402
from sims.randomize import RandomizeParams, randomize  # noqa: E402

WIRE1 = dict(wire_std=1.0)  # [mm] wire offsets of 1.0 mm, other spreads at their defaults
#: name -> (RandomizeParams overrides, scale of the actual arms' stiffness), key offset
SETS = {
    "first": (
        0,
        {
            "wire1": (WIRE1, 1.0),
            "wire2_site2.5": (dict(wire_std=2.0, site_std=0.0025), 1.0),
            "wire3_site3": (dict(wire_std=3.0, site_std=0.003), 1.0),
            "wire1, stiffness x1.25": (WIRE1, 1.25),
        },
    ),
    "second": (
        10,
        {
            "wire1.5 (default)": (dict(wire_std=1.5), 1.0),
            "wire1.25_site2": (dict(wire_std=1.25, site_std=0.002), 1.0),
            "wire1, stiffness log-std 0.45": (dict(WIRE1, stiffness_log_std=0.45), 1.0),
        },
    ),
}


def build_parser():
    ap = cli.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", choices=sorted(SETS), default="first")
    ap.add_argument("--arms", type=cli.arms, default=8, help="arms per group")
    ap.add_argument("--seconds", type=cli.seconds, default=40.0)
    return ap


def parse_args(argv=None):
    """Every flag checked before anything is built or compiled."""
    ap = build_parser()
    args = ap.parse_args(argv)
    return args


def main(argv=None):
    args = parse_args(argv)
    offset, groups = SETS[args.set]
    arm = make_arm()
    dt = arm.plant.dt
    parts = []
    for i, (over, k_scale) in enumerate(groups.values()):
        keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(0), offset + i), args.arms)
        m, axes = randomize(arm.nominal, keys, RandomizeParams(**over))
        parts.append(
            m.replace(muscle=m.muscle.replace(k_lin=m.muscle.k_lin * k_scale, k_quad=m.muscle.k_quad * k_scale))
        )
    # stack the groups along the arm axis of the batched fields only
    is_none = lambda x: x is None  # noqa: E731
    ax, treedef = jax.tree.flatten(axes, is_leaf=is_none)
    flat = [jax.tree.flatten(m, is_leaf=is_none)[0] for m in parts]
    models = jax.tree.unflatten(
        treedef, [jnp.concatenate([f[j] for f in flat]) if a == 0 else flat[0][j] for j, a in enumerate(ax)]
    )
    n = args.arms * len(groups)
    cp, sp = CommandParams(), SafetyParams()
    chunk = int(round(5.0 / dt))
    carry = sc.init_carry(arm, jax.random.split(jax.random.PRNGKey(1), n), models, axes, cp)
    run = sc.make_runner(arm, axes, chunk, cp, sp)
    recs = []
    for c in range(int(np.ceil(args.seconds / 5.0))):
        carry, rec = run(carry, jax.random.split(jax.random.fold_in(jax.random.PRNGKey(2), c), n), models)
        recs.append(jax.device_get(rec))
    rec = {k: np.concatenate([r[k] for r in recs], axis=1) for k in recs[0]}
    for i, name in enumerate(groups):
        sl = slice(i * args.arms, (i + 1) * args.arms)
        r = sc.analyse({k: v[sl] for k, v in rec.items()}, dt)
        causes = " / ".join(f"{c} {r['causes'][c]['share_of_all_episodes']:.0%}" for c in sc.CAUSES)
        print(
            f"{name:40s} danger {r['danger_fraction']['mean']:.3f}  episodes/300s "
            f"{r['episodes_per_300s']['mean']:.1f}  {causes}"
        )


if __name__ == "__main__":
    main()
