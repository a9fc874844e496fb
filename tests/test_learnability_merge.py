"""benchmarks/learnability.py --merge: phases of one config combine, and keep their devices named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dan_jax.testing import load_script

ROOT = Path(__file__).resolve().parents[1]
CEILINGS = ROOT / "benchmarks" / "results" / "learnability_h100_256arms_7x300s_ceilings.json"
LEARNERS = ROOT / "benchmarks" / "results" / "learnability_cpu_16arms_7x60s.json"


@pytest.fixture(scope="module")
def script():
    return load_script(ROOT / "benchmarks" / "learnability.py")


def _parts(tmp_path, learners_config=None):
    """The committed ceilings file, and a learners file of the same config from another device."""
    c = json.loads(CEILINGS.read_text())
    o = json.loads(LEARNERS.read_text())
    part = {k: v for k, v in o.items() if k not in ("ceilings", "causes")}
    part["config"] = dict(learners_config or c["config"], phases="learners")
    part.update(device="gpu:another", date="2026-12-22T05:00:00+00:00")
    a, b = tmp_path / "c.json", tmp_path / "l.json"
    a.write_text(json.dumps(c))
    b.write_text(json.dumps(part))
    return a, b


def test_merge_names_each_phase_device(script, tmp_path):
    """Phases run on two machines: the merged result names both devices and dates."""
    a, b = _parts(tmp_path)
    script.main(["--merge", str(a), str(b), "--out", str(tmp_path / "m")])
    r = json.loads((tmp_path / "m" / "learnability.json").read_text())
    assert r["config"]["phases"] == "all"
    assert r["devices_by_phase"] == {
        "ceilings": {"device": "gpu:NVIDIA H100 80GB HBM3", "date": "2026-12-21"},
        "learners": {"device": "gpu:another", "date": "2026-12-22"},
    }
    assert "H100" in r["device"] and "gpu:another" in r["device"]
    assert "ceilings" in r and "online" in r


def test_merge_refuses_files_of_other_configs(script, tmp_path):
    """Files of different configs are not merged (exit 2, nothing written)."""
    c = json.loads(CEILINGS.read_text())["config"]
    a, b = _parts(tmp_path, learners_config=dict(c, arms=c["arms"] // 2))
    with pytest.raises(SystemExit) as e:
        script.main(["--merge", str(a), str(b), "--out", str(tmp_path / "m")])
    assert e.value.code == 2
    assert not (tmp_path / "m" / "learnability.json").exists()
