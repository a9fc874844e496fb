"""benchmarks/learnability.py --merge: phases of one config combine, and keep their devices named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dan_jax.testing import load_script

ROOT = Path(__file__).resolve().parents[1]
#: the learners' keys of a learnability.json (the rest is the recording's and the ceilings')
LEARNER_KEYS = ("online", "kernel_grid", "online_times_s", "replay_timing")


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
    ceil = {k: v for k, v in whole.items() if k not in LEARNER_KEYS}
    ceil["config"] = dict(whole["config"], phases="ceilings")
    learn = {k: v for k, v in whole.items() if k not in ("ceilings", "causes")}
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
