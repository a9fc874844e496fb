"""python -m sims.inspect on a model other than the built-in: the report, and suggestions that
follow the model's lengths and tensions."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dan_jax.testing import load_script
from sims import inspect

MODEL = str(Path(__file__).resolve().parents[1] / "sims" / "assets" / "two_link_arm.xml")

N = 256  # postures per report: enough for ranges, quick


def arm_xml(scale: float = 1.0, mass: float = 1.0) -> str:
    """A planar 2-hinge arm with 4 muscles (an antagonist pair per joint); ``scale`` multiplies
    every length (links, attachment offsets), ``mass`` every link mass."""

    def s(*v):
        return " ".join(f"{x * scale:g}" for x in v)

    return f"""<mujoco model="scaled_arm"><compiler angle="radian"/>
  <worldbody><body name="torso" pos="0 0 1">
    <geom type="box" size="{s(0.05, 0.05, 0.05)}" pos="{s(0, 0, 0.07)}" mass="5"/>
    <site name="o1" pos="{s(0.03, 0, 0.01)}"/><site name="o2" pos="{s(-0.03, 0, 0.01)}"/>
    <body name="upper">
      <joint name="shoulder" type="hinge" axis="0 1 0" range="-1 1" limited="true"/>
      <geom type="capsule" fromto="{s(0, 0, 0, 0, 0, -0.25)}" size="{s(0.02)}" mass="{mass:g}"/>
      <site name="i1" pos="{s(0.02, 0, -0.08)}"/><site name="i2" pos="{s(-0.02, 0, -0.08)}"/>
      <site name="o3" pos="{s(0.02, 0, -0.12)}"/><site name="o4" pos="{s(-0.02, 0, -0.12)}"/>
      <body name="fore" pos="{s(0, 0, -0.25)}">
        <joint name="elbow" type="hinge" axis="0 1 0" range="0 1.8" limited="true"/>
        <geom type="capsule" fromto="{s(0, 0, 0, 0, 0, -0.2)}" size="{s(0.015)}" mass="{0.6 * mass:g}"/>
        <site name="i3" pos="{s(0.02, 0, -0.06)}"/><site name="i4" pos="{s(-0.02, 0, -0.06)}"/>
      </body></body></body></worldbody>
  <tendon>
    <spatial name="sh_flex"><site site="o1"/><site site="i1"/></spatial>
    <spatial name="sh_ext"><site site="o2"/><site site="i2"/></spatial>
    <spatial name="el_flex"><site site="o3"/><site site="i3"/></spatial>
    <spatial name="el_ext"><site site="o4"/><site site="i4"/></spatial>
  </tendon></mujoco>"""


@pytest.fixture(scope="module")
def reports():
    return {k: inspect.inspect(arm_xml(*k), n_samples=N) for k in [(1.0, 1.0), (2.0, 1.0), (1.0, 4.0)]}


def test_report_lists_the_models_muscles_joints_and_ranges(reports):
    r = reports[(1.0, 1.0)]
    assert [m["name"] for m in r["muscles"]] == ["sh_flex", "sh_ext", "el_flex", "el_ext"]
    assert [j["name"] for j in r["joints"]] == ["shoulder", "elbow"]
    for m in r["muscles"]:
        assert 0 < m["length_min_mm"] < m["length_max_mm"]
        assert m["length_range_mm"] == pytest.approx(m["length_max_mm"] - m["length_min_mm"])
        assert np.isfinite(m["rest_tension_N"]) and m["rest_tension_N"] > 0
        assert m["motion_tension_median_N"] <= m["motion_tension_p99_N"]
    # the shoulder pair straddles the joint: one shortens as the other lengthens
    assert r["muscles"][0]["length_range_mm"] == pytest.approx(r["muscles"][1]["length_range_mm"], rel=0.2)


def test_suggestions_follow_the_models_lengths(reports):
    """Twice every length: C_diff and C_st double; tensions (lever and load both double) stay."""
    a, b = reports[(1.0, 1.0)]["suggestion"], reports[(2.0, 1.0)]["suggestion"]
    assert b["c_diff"] / a["c_diff"] == pytest.approx(2.0, rel=0.1)
    assert b["noise_std"] / a["noise_std"] == pytest.approx(2.0, rel=0.1)
    assert b["f_thre"] / a["f_thre"] == pytest.approx(1.0, rel=0.1)


def test_suggestions_follow_the_models_tensions(reports):
    """Heavier links need more tension to hold: f_thre rises with it, keeping its margin above it."""
    ra, rc = reports[(1.0, 1.0)], reports[(1.0, 4.0)]
    a, c = ra["suggestion"], rc["suggestion"]
    assert rc["tension_scale_N"] > 1.3 * ra["tension_scale_N"]
    assert c["f_thre"] - a["f_thre"] == pytest.approx(rc["tension_scale_N"] - ra["tension_scale_N"])
    margin = a["reference"]["f_thre"] - a["reference"]["tension_scale_N"]
    for r in (ra, rc):
        assert r["suggestion"]["f_thre"] == pytest.approx(r["tension_scale_N"] + margin)
        assert max(m["motion_tension_p99_N"] for m in r["muscles"]) < r["suggestion"]["f_thre"]


def test_the_built_in_arm_is_its_own_reference():
    s = inspect.suggest(inspect.measure(None))
    assert s["length_scale"] == pytest.approx(1.0) and s["tension_shift_N"] == pytest.approx(0.0)
    assert (s["f_thre"], s["c_diff"], s["noise_std"]) == pytest.approx((200.0, 20.0, 3.0))


def test_table_and_json_from_the_command_line(tmp_path, capsys):
    path = tmp_path / "arm.xml"
    path.write_text(arm_xml())
    assert inspect.main([str(path), "--samples", str(N)]) == 0
    text = capsys.readouterr().out
    assert "4 muscles, 2 joints" in text and "sh_flex" in text and "--f-thre" in text
    assert inspect.main([str(path), "--json", "--samples", str(N)]) == 0
    r = json.loads(capsys.readouterr().out)
    assert len(r["muscles"]) == 4 and {"f_thre", "c_diff", "noise_std"} <= set(r["suggestion"])


def test_a_model_without_tendons_is_one_line(tmp_path, capsys):
    path = tmp_path / "bare.xml"
    path.write_text(
        '<mujoco><worldbody><body><joint type="hinge" range="-1 1" limited="true"/>'
        '<geom type="sphere" size="0.1"/></body></worldbody></mujoco>'
    )
    with pytest.raises(SystemExit) as e:
        inspect.main([str(path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and len(err.strip().splitlines()) == 1 and "tendons" in err


def test_lengths_and_tensions_are_the_geometric_models():
    """The C-library evaluation equals sims.geometric's MJX model at a posture."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    from sims import geometric, mjcf
    from sims.arm import nominal_muscle_params
    from sims.config import ArmConfig

    cfg = ArmConfig()
    m, info = mjcf.prepare(arm_xml(), cfg)
    mx = mjx.put_model(m)
    fns = geometric.make_geometric(mx, mjx.make_data(mx), info, nominal_muscle_params(info, cfg), cfg)
    th = np.array([0.3, 1.0])
    # compiled: a few seconds, where op-by-op evaluation of the MJX model takes half a minute
    l_mjx = np.asarray(jax.jit(fns.muscle_length)(jnp.asarray(th, jnp.float32), jnp.float32(10.0)))
    g = inspect._Geometric(m, info, cfg)
    length, jac, tau = g.lengths_jac_grav(th)
    l_c = length - inspect._stretch(g.holding(jac, tau, 10.0), cfg.k_lin, cfg.k_quad)
    np.testing.assert_allclose(l_c, l_mjx, atol=1e-3)


def test_auto_scale_applies_the_suggestion_unless_a_value_is_typed(capsys):
    """--auto-scale in the examples: f_thre with the tensions, C_diff and C_st with the lengths."""
    root = Path(__file__).resolve().parents[1]
    ol = load_script(root / "examples" / "online_learning.py")
    s = inspect.suggest(inspect.measure(MODEL))
    args = ol.parse_args(["--model", MODEL, "--auto-scale"])
    assert args.f_thre == pytest.approx(200.0 + s["tension_shift_N"]) and args.c_diff == pytest.approx(
        20.0 * s["length_scale"]
    )
    assert args.pretrain_noise == pytest.approx(s["noise_std"])
    assert "auto-scale" in capsys.readouterr().out
    typed = ol.parse_args(["--model", MODEL, "--auto-scale", "--f-thre", "200"])  # typed, though equal to the default
    assert typed.f_thre == 200.0 and typed.c_diff == pytest.approx(args.c_diff)
    plain = ol.parse_args(["--model", MODEL])
    assert plain.f_thre == 200.0 and plain.c_diff == 20.0 and plain.pretrain_noise is None
    sweep = load_script(root / "examples" / "sweep.py").parse_args(["--model", MODEL, "--auto-scale"])
    assert sweep.f_thre == pytest.approx([150.0 + s["tension_shift_N"], 200.0 + s["tension_shift_N"]])
