"""Every flag of every example and benchmark script: a bad value ends in one line naming the
flag, exit status 2, no traceback, before anything is built; the defaults work together.

The flags are discovered from each script's ``build_parser()``; bad values come from each
flag's argument type (`dan_jax.cli.ArgType.invalid`), so a new flag is covered as soon as it
exists, and a flag without a checked type fails ``test_every_flag_has_a_checked_type``.
Nothing here compiles: ``parse_args`` returns (or exits) before any model is built.
"""

from __future__ import annotations

import argparse
import importlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dan_jax import cli
from dan_jax.testing import load_script

ROOT = Path(__file__).resolve().parents[1]
#: scripts that take no command line at all (checked: they never build a parser)
NO_FLAGS = {"examples/quickstart.py"}
SCRIPTS = sorted(
    str(p.relative_to(ROOT))
    for d in ("examples", "benchmarks", "benchmarks/tools")
    for p in (ROOT / d).glob("*.py")
    if str(p.relative_to(ROOT)) not in NO_FLAGS
)
MODULES = ["sims/inspect.py"]  # run as python -m sims.inspect
#: flags a script needs beyond its parser's required ones (checked after parsing)
EXTRA = {"benchmarks/modification_study.py": ["--dan", "{checkpoint}"]}

NO_TENDONS = """<mujoco><worldbody><body><joint type="hinge" range="-1 1" limited="true"/>
<geom type="capsule" fromto="0 0 0 0 0 -0.2" size="0.02"/></body></worldbody></mujoco>"""


def _load(path: str):
    if path in MODULES:
        return importlib.import_module(path[:-3].replace("/", "."))
    if path.endswith("peer.py"):
        pytest.importorskip("torch")
    return load_script(ROOT / path)


@pytest.fixture(scope="module")
def paths(tmp_path_factory) -> dict[str, str]:
    """The kinds of path the argument types' samples name (``{missing}``, ``{file}``, ...)."""
    d = tmp_path_factory.mktemp("cli")
    (d / "file.txt").write_text("text\n")
    (d / "empty").mkdir()
    (d / "notjson.json").write_text("{not json")
    (d / "plain.json").write_text('{"a": 1}')
    (d / "metrics.json").write_text('{"paper_case": {}}')
    (d / "run").mkdir()
    (d / "run" / "long_run.json").write_text("{}")
    (d / "ckpt" / "step_250").mkdir(parents=True)
    (d / "noxml.xml").write_text("hello")
    (d / "notendon.xml").write_text(NO_TENDONS)
    return {
        "missing": str(d / "missing"),
        "file": str(d / "file.txt"),
        "dir": str(d / "empty"),
        "notjson": str(d / "notjson.json"),
        "json": str(d / "plain.json"),
        "json_paper_case": str(d / "metrics.json"),
        "dir_long_run_json": str(d / "run"),
        "checkpoint": str(d / "ckpt"),
        "notxml": str(d / "noxml.xml"),
        "notendon": str(d / "notendon.xml"),
        "model": str(ROOT / "sims" / "assets" / "two_link_arm.xml"),
        "new": str(d / "new"),
    }


def _fill(text: str, paths) -> str:
    return text.format(**paths) if "{" in text and not text.lstrip().startswith("[") else text


def _name(action) -> str:
    return action.option_strings[0] if action.option_strings else (action.metavar or action.dest)


def _actions(path):
    return [a for a in _load(path).build_parser()._actions if not isinstance(a, argparse._HelpAction)]


def _base(path, paths) -> list[str]:
    """The smallest valid command line: required arguments from their types' valid samples."""
    pos, opt = [], []
    for a in _actions(path):
        if a.required and isinstance(a.type, cli.ArgType):
            v = _fill(a.type.valid, paths)
            (opt.extend([a.option_strings[0], v]) if a.option_strings else pos.append(v))
    return pos + opt + [_fill(x, paths) for x in EXTRA.get(path, [])]


def _cases():
    out = []
    for path in SCRIPTS + MODULES:
        if path.endswith("peer.py") and importlib.util.find_spec("torch") is None:
            out.append(pytest.param(path, None, None, marks=pytest.mark.skip("needs PyTorch (.[peer])")))
            continue
        for a in _actions(path):
            if isinstance(a, (argparse._StoreTrueAction, argparse._StoreFalseAction)):
                out.append(pytest.param(path, _name(a), "=x", id=f"{path}:{_name(a)}=x"))
            elif a.choices is not None:
                out.append(pytest.param(path, _name(a), "bogus", id=f"{path}:{_name(a)}:bogus"))
            elif isinstance(a.type, cli.ArgType):
                for bad in a.type.invalid:
                    out.append(pytest.param(path, _name(a), bad, id=f"{path}:{_name(a)}:{bad!r}"))
    return out


def _refused(mod, argv, capsys) -> str:
    """Parse ``argv``; assert a usage error: exit 2 and exactly one line on stderr."""
    with pytest.raises(SystemExit) as e:
        mod.parse_args(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err
    return err


@pytest.mark.parametrize("path", sorted(NO_FLAGS))
def test_scripts_without_flags_read_no_command_line(path):
    """A script left out of the flag checks parses no arguments at all."""
    text = (ROOT / path).read_text()
    assert "argparse" not in text and "sys.argv" not in text and "parse_args" not in text


@pytest.mark.parametrize("path", SCRIPTS + MODULES)
def test_every_flag_has_a_checked_type(path):
    """No option takes a value that nothing checks (a plain ``type=int`` accepts 0 and -5)."""
    if path.endswith("peer.py"):
        pytest.importorskip("torch")
    loose = [
        _name(a) for a in _actions(path) if a.nargs != 0 and a.choices is None and not isinstance(a.type, cli.ArgType)
    ]
    assert not loose, f"{path}: {loose} have no dan_jax.cli type"


@pytest.mark.parametrize("path", SCRIPTS + MODULES)
def test_defaults_work_together(path, paths, capsys):
    """The smallest command line parses: no two defaults conflict."""
    mod = _load(path)
    args = mod.parse_args(_base(path, paths))
    assert args is not None
    assert not capsys.readouterr().err


@pytest.mark.parametrize("path, flag, bad", _cases())
def test_bad_value_is_one_line_naming_the_flag(path, flag, bad, paths, capsys):
    mod = _load(path)
    base = _base(path, paths)
    if bad == "=x":
        argv = base + [flag + "=x"]
    elif flag.startswith("-"):
        argv = base + [flag, _fill(bad, paths)]
    else:  # a positional: replace its valid sample
        action = next(a for a in _actions(path) if _name(a) == flag)
        argv = [_fill(bad, paths) if x == _fill(action.type.valid, paths) else x for x in base]
    err = _refused(mod, argv, capsys)
    assert flag in err, err


def test_model_without_tendons_says_so(paths, capsys):
    ol = _load("examples/online_learning.py")
    err = _refused(ol, ["--model", paths["notendon"]], capsys)
    assert "--model" in err and "tendons" in err


def test_modification_threshold_from_validation_needs_the_dan_judge(capsys):
    """--threshold validation chooses the DAN's threshold: with the look-ahead judge it is refused, naming both flags."""
    mm = _load("examples/muscle_modification.py")
    err = _refused(mm, ["--judge", "lookahead", "--method", "approach", "--threshold", "validation"], capsys)
    assert "--threshold" in err and "--judge" in err
    assert mm.parse_args(["--threshold", "validation"]).threshold == "validation"


def test_one_modification_threshold_excludes_the_others(capsys):
    """--p-threshold is the DAN's one threshold: refused with --threshold validation or the look-ahead judge."""
    mm = _load("examples/muscle_modification.py")
    err = _refused(mm, ["--p-threshold", "0.05", "--threshold", "validation"], capsys)
    assert "--p-threshold" in err and "--threshold validation" in err
    err = _refused(mm, ["--p-threshold", "0.05", "--judge", "lookahead", "--method", "approach"], capsys)
    assert "--p-threshold" in err and "--judge lookahead" in err
    assert mm.parse_args(["--p-threshold", "0.05"]).p_threshold == 0.05


def test_tuned_modification_threshold_is_checked(capsys):
    """--threshold tuned needs the DAN judge and no --p-threshold; its grid must lie in (0, 1]."""
    mm = _load("examples/muscle_modification.py")
    err = _refused(mm, ["--judge", "lookahead", "--method", "approach", "--threshold", "tuned"], capsys)
    assert "--threshold tuned" in err and "--judge" in err
    err = _refused(mm, ["--p-threshold", "0.05", "--threshold", "tuned"], capsys)
    assert "--p-threshold" in err
    for bad in ("0", "1.5", "nan"):
        assert "--tune-grid" in _refused(mm, ["--threshold", "tuned", "--tune-grid", "0.05", bad], capsys)
    args = mm.parse_args(["--threshold", "tuned", "--tune-grid", "0.02", "0.1", "--lag-budget", "3"])
    assert args.tune_grid == [0.02, 0.1] and args.lag_budget == 3.0
    assert mm.parse_args(["--threshold", "tuned"]).tune_grid == list(mm.TUNE_GRID)


@pytest.mark.parametrize("flag", [["--tune-grid", "0.05"], ["--tune-leash", "10"], ["--lag-budget", "3"]])
def test_tuning_flags_without_a_tuned_threshold_are_refused(flag, capsys):
    """--tune-grid / --tune-leash / --lag-budget without --threshold tuned are refused, not silently unused."""
    mm = _load("examples/muscle_modification.py")
    for threshold in ("paper", "validation"):
        err = _refused(mm, ["--threshold", threshold, *flag], capsys)
        assert flag[0] in err and "--threshold tuned" in err


def test_tuned_threshold_is_the_least_danger_within_the_lag_budget():
    """--threshold tuned keeps the grid value of least validation danger whose lag fits; else the least lag."""
    mm = _load("examples/muscle_modification.py")
    row = lambda thr, danger, lag: {  # noqa: E731
        "p_threshold": thr,
        "danger_fraction_pooled": {"with": danger},
        "mod_dist_safe_steps_mean": lag,
    }
    rows = [row(0.01, 0.010, 6.0), row(0.02, 0.012, 4.0), row(0.05, 0.012, 2.0), row(0.1, 0.02, 1.0)]
    assert mm.choose_tuned(rows, 5.0) == (0.05, np.inf)  # 0.01 lags too much; 0.02 and 0.05 tie, the higher wins
    assert mm.choose_tuned(rows, 10.0) == (0.01, np.inf)
    assert mm.choose_tuned(rows, 0.5) == (0.1, np.inf)  # nothing fits: the least lag


def test_tuned_leash_is_the_pair_of_least_danger_within_the_lag_budget():
    """--tune-leash: the (threshold, leash) pair of least danger that fits; a tie goes to the shorter leash."""
    mm = _load("examples/muscle_modification.py")
    row = lambda thr, leash, danger, lag: {  # noqa: E731
        "p_threshold": thr,
        "leash_mm": leash,
        "danger_fraction_pooled": {"with": danger},
        "mod_dist_safe_steps_mean": lag,
    }
    rows = [
        row(0.05, 5.0, 0.07, 0.4),
        row(0.05, 20.0, 0.03, 1.7),
        row(0.05, 40.0, 0.03, 3.0),
        row(0.05, None, 0.01, 99),
    ]
    assert mm.choose_tuned(rows, 5.0) == (0.05, 20.0)
    assert mm.choose_tuned(rows, 100.0) == (0.05, np.inf)


def test_tune_leash_is_parsed_and_excludes_a_fixed_leash(capsys):
    """--tune-leash takes leashes (inf too), defaults to --leash, and is refused beside --leash."""
    mm = _load("examples/muscle_modification.py")
    args = mm.parse_args(["--threshold", "tuned", "--tune-leash", "10", "inf"])
    assert args.tune_leash == [10.0, np.inf] and args.leash == np.inf
    assert mm.parse_args(["--threshold", "tuned", "--leash", "5"]).tune_leash == [5.0]
    assert "--tune-leash" in _refused(mm, ["--threshold", "tuned", "--leash", "5", "--tune-leash", "10"], capsys)
    assert "--tune-leash" in _refused(mm, ["--threshold", "tuned", "--tune-leash", "0"], capsys)


def test_modification_with_learned_dans_takes_no_prior(capsys, tmp_path):
    """--dan brings learned DANs: --fleet-prior or --no-online beside it is refused, naming the flags."""
    mm = _load("examples/muscle_modification.py")
    (tmp_path / "step_100").mkdir()  # what --dan checks before parse_args does
    for extra in (["--fleet-prior"], ["--no-online"]):
        err = _refused(mm, ["--dan", str(tmp_path), *extra], capsys)
        assert "--dan" in err and extra[0] in err
    args = mm.parse_args(["--fleet-prior", "--no-online", "--dan-input", "length+tension"])
    assert args.fleet_prior and args.no_online


def test_relaxed_candidates_need_the_approach(capsys):
    """--n-relax adds candidates to the approach's walk: with another method it is refused, naming both flags."""
    mm = _load("examples/muscle_modification.py")
    err = _refused(mm, ["--n-relax", "4", "--method", "hold"], capsys)
    assert "--n-relax" in err and "--method approach" in err
    args = mm.parse_args(["--n-relax", "4", "--relax", "1.5", "--method", "approach"])
    assert (args.n_relax, args.relax) == (4, 1.5)


def test_ik_with_learned_dans_takes_no_prior(capsys, tmp_path):
    """prioritized_ik: --dan beside --fleet-prior is refused, naming both flags."""
    ik = _load("examples/prioritized_ik.py")
    (tmp_path / "step_100").mkdir()
    err = _refused(ik, ["--dan", str(tmp_path), "--fleet-prior"], capsys)
    assert "--dan" in err and "--fleet-prior" in err
    args = ik.parse_args(["--fleet-prior", "--prior-arms", "16", "--prior-seconds", "10"])
    assert args.fleet_prior and (args.prior_arms, args.prior_seconds) == (16, 10.0)


def test_ik_posture_prior_is_the_only_judge(capsys, tmp_path):
    """prioritized_ik: --posture-prior beside --fleet-prior or --dan, or without --multistart, is refused."""
    ik = _load("examples/prioritized_ik.py")
    (tmp_path / "step_100").mkdir()
    assert "--posture-prior" in _refused(ik, ["--posture-prior", "--fleet-prior", "--multistart", "4"], capsys)
    assert "--posture-prior" in _refused(ik, ["--posture-prior", "--dan", str(tmp_path), "--multistart", "4"], capsys)
    assert "--multistart" in _refused(ik, ["--posture-prior"], capsys)
    args = ik.parse_args(["--posture-prior", "--multistart", "4", "--prior-arms", "8"])
    assert args.posture_prior and args.prior_arms == 8


def test_ik_avoid_grid_needs_the_ranked_tries(capsys):
    """prioritized_ik: --avoid-grid(-mm) without --multistart or with --exec-resolves 0 is refused."""
    ik = _load("examples/prioritized_ik.py")
    for argv in (["--avoid-grid", "0.5"], ["--multistart", "4", "--exec-resolves", "0", "--avoid-grid", "0.5"]):
        assert "--avoid-grid" in _refused(ik, argv, capsys)
    assert _refused(ik, ["--multistart", "4", "--avoid-grid", "-1"], capsys)
    assert ik.parse_args(["--multistart", "4", "--avoid-grid", "0.1", "0.5"]).avoid_grid == [0.1, 0.5]
    assert "--avoid-grid-mm" in _refused(ik, ["--avoid-grid-mm", "5"], capsys)
    assert ik.parse_args(["--multistart", "4", "--avoid-grid-mm", "2", "5"]).avoid_grid_mm == [2.0, 5.0]
    assert "--rank-baselines" in _refused(ik, ["--rank-baselines"], capsys)
    assert ik.parse_args(["--multistart", "4", "--rank-baselines"]).rank_baselines
    assert "--tension-judge" in _refused(ik, ["--tension-judge"], capsys)
    assert ik.parse_args(["--multistart", "4", "--tension-judge"]).tension_judge


def test_huge_and_negative_counts_are_refused(capsys):
    ol = _load("examples/online_learning.py")
    for argv in (["--arms", "10000000000"], ["--arms", "-3"], ["--seconds", "1e300"], ["--seconds", "inf"]):
        assert argv[0] in _refused(ol, argv, capsys)


@pytest.mark.parametrize("seconds", ["30", "60", "7", "100", "0.5", "300", "1234.5", "8.072"])
@pytest.mark.parametrize(
    "path, evals, snaps",
    [
        ("examples/online_learning.py", 0.25, 4),
        ("examples/sweep.py", 0.5, 1),
        ("examples/muscle_modification.py", 0.5, 1),
    ],
)
def test_any_seconds_works_with_the_defaults(path, evals, snaps, seconds, capsys):
    """Every length is whole chunks, the evaluation is near its fraction, and one line says so."""
    args = _load(path).parse_args(["--seconds", seconds])
    out = capsys.readouterr().out
    assert len([line for line in out.splitlines() if line.startswith("durations:")]) == 1, out
    dt, c = 0.008, args.chunk
    assert 1 <= c <= 250
    for s in [args.seconds, args.eval_seconds, *args.snapshots]:
        n = s / dt
        assert abs(n - round(n)) < 1e-6 and round(n) % c == 0, (s, c)
    assert abs(args.seconds - float(seconds)) <= c * dt  # what was typed, to within a chunk
    assert abs(args.eval_seconds - evals * args.seconds) <= c * dt or args.eval_seconds == c * dt
    if snaps > 1:
        assert args.snapshots[0] == 0.0 and args.snapshots[-1] == args.seconds


def test_typed_lengths_that_cannot_fit_a_typed_chunk_are_refused(capsys):
    ol = _load("examples/online_learning.py")
    err = _refused(ol, ["--seconds", "30", "--chunk", "500"], capsys)
    assert "--seconds" in err and "--chunk 500" in err
    err = _refused(ol, ["--seconds", "60", "--eval-seconds", "7", "--chunk", "250"], capsys)
    assert "--eval-seconds" in err


def test_typed_lengths_are_kept_exactly_when_they_fit():
    args = _load("examples/online_learning.py").parse_args(["--seconds", "60", "--eval-seconds", "7"])
    assert args.seconds == 60 and args.eval_seconds == 7 and round(7 / 0.008) % args.chunk == 0


def test_a_script_run_exits_at_the_flag_without_a_traceback():
    """The real entry point, in its own process: ``--arms 0`` is refused before any compile."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    r = subprocess.run(
        [sys.executable, "examples/online_learning.py", "--arms", "0"],
        check=False,
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2, r.stderr
    lines = [x for x in r.stderr.splitlines() if "warp" not in x.lower()]  # MJX's import notice
    assert len(lines) == 1 and "--arms" in lines[0] and "Traceback" not in r.stderr, r.stderr


def test_fitted_durations_are_whole_chunks_for_any_lengths():
    """Property: any typed run (and evaluation) gives whole chunks of at most 250 steps, within a
    chunk of what was typed, snapshots within the run; a typed chunk is kept or refused."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    dt = 0.008
    lengths = st.floats(0.008, 1e4, allow_nan=False)

    @settings(max_examples=300, deadline=None, database=None, derandomize=True)
    @given(lengths, st.none() | lengths, st.none() | st.integers(1, 600), st.sampled_from([1, 1, 8, 10]))
    def check(seconds, eval_seconds, chunk, every):
        try:
            d = cli.fit_durations(
                seconds,
                dt,
                chunk=chunk,
                eval_seconds=eval_seconds,
                eval_fraction=0.25,
                snapshot_fractions=(0.0, 1 / 3, 2 / 3, 1.0),
                multiple_of=("--update-every", every),
            )
        except ValueError as e:
            assert chunk is not None and "--" in str(e)  # only a typed chunk can conflict
            return
        c = d.chunk
        assert c % every == 0 and (c == chunk if chunk is not None else 1 <= c <= 250)
        for s in (d.seconds, d.eval_seconds, *d.snapshots):
            assert abs(s / dt - round(s / dt)) < 1e-6 and round(s / dt) % c == 0
        assert abs(d.seconds - seconds) <= c * dt + 1e-9
        if eval_seconds is not None:
            assert abs(d.eval_seconds - eval_seconds) <= c * dt + 1e-9
        assert d.snapshots[0] == 0.0 and d.snapshots[-1] == d.seconds

    check()


def test_lookahead_prior_labels_the_approachs_candidates_for_a_fleet_prior(capsys):
    """--prior-label lookahead without --fleet-prior, with another method or with --prior-horizon is refused."""
    mm = _load("examples/muscle_modification.py")
    ok = ["--prior-label", "lookahead", "--fleet-prior", "--method", "approach"]
    assert "--prior-label lookahead" in _refused(mm, ["--prior-label", "lookahead", "--method", "approach"], capsys)
    assert "--method approach" in _refused(mm, [*ok[:3], "--method", "hold"], capsys)
    assert "--prior-horizon" in _refused(mm, [*ok, "--prior-horizon", "5"], capsys)
    args = mm.parse_args([*ok, "--horizon", "8"])
    assert (args.prior_label, args.horizon) == ("lookahead", 8)


def test_lookahead_noise_belongs_to_the_lookahead_judge(capsys):
    """--lookahead-noise fresh without --judge lookahead is refused; with it, it is kept."""
    mm = _load("examples/muscle_modification.py")
    assert "--judge lookahead" in _refused(mm, ["--lookahead-noise", "fresh"], capsys)
    args = mm.parse_args(["--judge", "lookahead", "--method", "approach", "--lookahead-noise", "fresh"])
    assert args.lookahead_noise == "fresh"
