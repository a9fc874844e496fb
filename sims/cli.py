"""Command-line argument type for a user's MJCF arm (impure boundary: reads the file).

``--model PATH`` is checked while the command line is read: the file must load as MJCF
and have the muscles `sims.mjcf.prepare` needs (named spatial tendons, hinge or slide
joints, joint ranges wider than ``ArmConfig.limit_margin``). Compiling the MuJoCo model takes milliseconds; nothing is jitted.
"""

from __future__ import annotations

from dan_jax import cli


def _model(text: str) -> str:
    from sims import geometric, mjcf
    from sims.config import ArmConfig

    path = str(cli._readable_file(text))
    try:
        mj_model, _ = mjcf.prepare(path)
        geometric.joint_limits(mj_model, ArmConfig().limit_margin)  # what make_arm would refuse later
    except ValueError as e:
        raise ValueError(" ".join(str(e).split())[:300]) from None
    return path


#: ``--model``: an MJCF file of a tendon-driven arm
model = cli.ArgType(
    _model, "an MJCF file of a tendon-driven arm", ["{missing}", "{dir}", "{notxml}", "{notendon}"], "{model}"
)
