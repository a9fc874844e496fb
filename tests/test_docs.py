"""The docs site builds strictly, and every result file the README and the docs cite exists."""

import itertools
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), ROOT / "benchmarks" / "RESULTS.md"]


def test_mkdocs_build_strict(tmp_path):
    pytest.importorskip("mkdocstrings")
    # --strict: a broken link, a missing nav page or an unresolvable API reference fails the build.
    out = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        check=False,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert (tmp_path / "site" / "api" / "dan_jax" / "index.html").exists()


def _expand(path: str) -> list[str]:
    """``a_{x,y}.json`` -> ``a_x.json``, ``a_y.json`` (the pages cite file families that way)."""
    parts = re.split(r"\{([^}]*)\}", path)
    choices = [[p] if i % 2 == 0 else p.split(",") for i, p in enumerate(parts)]
    return ["".join(c) for c in itertools.product(*choices)]


def test_cited_result_files_exist():
    cited = set()
    for page in PAGES:
        for m in re.finditer(r"benchmarks/results/[\w.{},/-]*[\w}/]", page.read_text()):
            cited.update(_expand(m.group(0)))
    assert cited, "no result file cited anywhere"
    missing = sorted(p for p in cited if not (ROOT / p).exists())
    assert not missing, missing
