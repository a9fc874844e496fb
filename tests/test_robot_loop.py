"""The stand-in robot: the built-in arm in MuJoCo C at real time, driven through the Robot interface."""

from pathlib import Path

import numpy as np
import pytest

from dan_jax import checkpoint, driver
from dan_jax.testing import load_script

robot_loop = load_script(Path(__file__).resolve().parents[1] / "examples" / "robot_loop.py")


@pytest.fixture(scope="module")
def arm():
    from sims import arm as arm_lib
    from sims.config import ArmConfig

    return arm_lib.make_arm(None, ArmConfig(impl="jax"))


def test_two_seconds_real_time_then_resume(arm, tmp_path):
    """2 s at 8 ms: every period is accounted for, the learner is saved on exit and the next run resumes it."""
    ck = tmp_path / "ckpt"
    args = ["--seconds", "2", "--pretrain-epochs", "1", "--checkpoint", str(ck), "--out", str(tmp_path)]
    first = robot_loop.main(args, arm=arm)
    robot = first["_robot"]
    assert isinstance(robot, driver.Robot)
    assert first["steps"] == 250 and checkpoint.steps(ck) == [250]
    # the robot's thread ran at least one period per control step; each period it took a new
    # command or counted the miss, so missed + fresh periods == periods
    assert robot.periods >= 250 and 0 <= robot.missed <= robot.periods
    assert robot.periods - robot.missed <= 250 + 1  # at most one fresh command per step (+ the initial one)
    assert np.isfinite(first["latency"]["p99_ms"]) and (tmp_path / "robot_loop.json").is_file()
    assert np.all(np.isfinite(np.asarray(robot.theta_log)))
    second = robot_loop.main(args, arm=arm)
    assert second["resumed_from"] == 250 and checkpoint.steps(ck) == [250, 500]
    assert int(second["_state"].t) == 500
    assert int(second["_state"].learner.count) >= int(first["_state"].learner.count)  # the buffer carried over


def test_wire_dan_modifies_on_the_stand_in(arm, tmp_path):
    """--dan-input length+tension+wire --modify: the controller reads (tension, wire length) and runs."""
    args = ["--seconds", "1", "--pretrain-epochs", "1", "--dan-input", "length+tension+wire", "--modify"]
    res = robot_loop.main([*args, "--leash", "20", "--p-threshold", "0.02", "--out", str(tmp_path)], arm=arm)
    assert res["_robot"].reads_wire and res["steps"] == 125 and res["leash_mm"] == 20.0
    state = res["_state"]
    assert np.all(np.isfinite(np.asarray(state.w_prev))) and np.all(np.isfinite(np.asarray(state.l_target)))


def test_modification_flags_need_modify(capsys):
    """--leash / --p-threshold without --modify are refused."""
    with pytest.raises(SystemExit):
        robot_loop.parse_args(["--leash", "20"])
    assert "--modify" in capsys.readouterr().err
