"""benchmarks/learnability.py --merge: phases of one config combine, and keep their devices named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dan_jax.testing import load_script

ROOT = Path(__file__).resolve().parents[1]
#: the learners' keys of a learnability.json (the rest is the recording's and the ceilings')
LEARNER_KEYS = ("online", "kernel_grid", "online_times_s", "replay_timing")
#: the keys a merge adds (a whole run written by one process has none)
MERGE_KEYS = ("devices_by_phase", "commands_by_phase")


@pytest.fixture(scope="module")
def script():
    return load_script(ROOT / "benchmarks" / "learnability.py")


@pytest.fixture(scope="module")
def whole() -> dict:
    """Any committed result of a whole run (ceilings and learners in one file)."""
    for path in sorted((ROOT / "benchmarks" / "results").glob("learnability_*.json")):
        r = json.loads(path.read_text())
        if "ceilings" in r and "online" in r:
            return r
    pytest.fail("no committed learnability result holds both the ceilings and the online learners")


def _parts(whole, tmp_path, learners_config=None):
    """The run split into its ceilings and learners phases, the learners from another device."""
    single = {k: v for k, v in whole.items() if k not in MERGE_KEYS}
    ceil = {k: v for k, v in single.items() if k not in LEARNER_KEYS}
    ceil["config"] = dict(whole["config"], phases="ceilings")
    learn = {k: v for k, v in single.items() if k not in ("ceilings", "causes")}
    learn["config"] = dict(learners_config or whole["config"], phases="learners")
    learn.update(device="gpu:another", date="2026-12-22T05:00:00+00:00")
    a, b = tmp_path / "c.json", tmp_path / "l.json"
    a.write_text(json.dumps(ceil))
    b.write_text(json.dumps(learn))
    return a, b


def test_merge_names_each_phase_device(script, whole, tmp_path):
    """Phases run on two machines: the merged result holds both and names both devices and dates."""
    a, b = _parts(whole, tmp_path)
    script.main(["--merge", str(a), str(b), "--out", str(tmp_path / "m")])
    r = json.loads((tmp_path / "m" / "learnability.json").read_text())
    assert r["config"]["phases"] == "all"
    assert r["devices_by_phase"] == {
        "ceilings": {"device": whole["device"], "date": whole["date"][:10]},
        "learners": {"device": "gpu:another", "date": "2026-12-22"},
    }
    assert whole["device"] in r["device"] and "gpu:another" in r["device"]
    assert set(r["commands_by_phase"]) == {"ceilings", "learners"}
    assert r["ceilings"] == whole["ceilings"] and r["online"] == whole["online"]


def test_merge_refuses_files_of_other_configs(script, whole, tmp_path):
    """Files of different configs are not merged (exit 2, nothing written)."""
    a, b = _parts(whole, tmp_path, learners_config=dict(whole["config"], arms=whole["config"]["arms"] + 1))
    with pytest.raises(SystemExit) as e:
        script.main(["--merge", str(a), str(b), "--out", str(tmp_path / "m")])
    assert e.value.code == 2
    assert not (tmp_path / "m" / "learnability.json").exists()


def test_merge_of_a_merge_keeps_its_phases_and_adds_learners(script, whole, tmp_path):
    """A merged result merged with an ``--only`` online part: its phases stay named, the new learners join."""
    a, b = _parts(whole, tmp_path)
    script.main(["--merge", str(a), str(b), "--out", str(tmp_path / "m")])
    first = tmp_path / "m" / "learnability.json"
    name = next(iter(whole["online"]))
    extra = {k: v for k, v in whole.items() if k not in ("ceilings", "causes", *MERGE_KEYS)}
    extra["config"] = dict(whole["config"], phases="online", only=["fleet_prior,frozen"])
    extra["online"] = {"fleet_prior,frozen": whole["online"][name]}
    extra.update(device="gpu:third", date="2026-12-23T01:00:00+00:00", command="python learnability.py --only ...")
    c = tmp_path / "o.json"
    c.write_text(json.dumps(extra))
    script.main(["--merge", str(first), str(c), "--out", str(tmp_path / "m2")])
    r = json.loads((tmp_path / "m2" / "learnability.json").read_text())
    assert set(r["devices_by_phase"]) == {"ceilings", "learners", "online[1 learners]"}
    assert r["devices_by_phase"]["online[1 learners]"] == {"device": "gpu:third", "date": "2026-12-23"}
    assert r["devices_by_phase"]["learners"] == {"device": "gpu:another", "date": "2026-12-22"}
    assert r["commands_by_phase"]["online[1 learners]"] == "python learnability.py --only ..."
    assert r["learners_by_phase"] == {"online[1 learners]": ["fleet_prior,frozen"]}
    assert set(r["online"]) == set(whole["online"]) | {"fleet_prior,frozen"}
    assert r["ceilings"] == whole["ceilings"]


def test_only_refuses_unknown_learners(script, tmp_path):
    """--only names learners of the online phase: an unknown name is an error before anything runs."""
    with pytest.raises(SystemExit) as e:
        script.parse_args(["--only", "no_such_learner", "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        script.parse_args(["--only", "paper", "--phases", "ceilings", "--out", str(tmp_path / "o")])
    assert e.value.code == 2
    assert script.parse_args(["--only", "paper", "balanced", "--out", str(tmp_path / "o")]).only == [
        "paper",
        "balanced",
    ]
