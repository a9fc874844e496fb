"""One formatter and linter for the whole tree: ``ruff format --check`` and ``ruff check`` pass."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _ruff(*args):
    exe = shutil.which("ruff")
    cmd = [exe] if exe else [sys.executable, "-m", "ruff"]
    return subprocess.run(cmd + list(args), cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("args", [("check", "."), ("format", "--check", ".")], ids=["check", "format"])
def test_ruff(args):
    """The config is pyproject.toml's [tool.ruff]; a file out of line fails CI, not a reader."""
    r = _ruff(*args)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
