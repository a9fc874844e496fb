"""``examples/quickstart.py`` runs as a user would run it and prints what its docstring says."""

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]


def test_quickstart_runs_and_prints_its_numbers():
    # PYTHONPATH: the suite runs from a checkout whether or not the package is installed.
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "quickstart.py")],
        check=False,
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    learn = re.search(r"learning, 12 s: ([\d.]+)% of steps dangerous, (\d+) updates", out.stdout)
    assert learn, out.stdout
    assert 0 < float(learn[1]) < 50 and int(learn[2]) > 0  # danger occurred and the learner trained
    for name in ("initial", "learned"):
        m = re.search(rf"{name} DAN on new motions: agreement ([\d.]+)%, balanced accuracy ([\d.]+)%", out.stdout)
        assert m, out.stdout
        assert all(0 <= float(x) <= 100 for x in m.groups())
