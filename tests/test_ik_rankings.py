"""benchmarks/tools/ik_rankings.py: the multistart tries replayed from saved labels."""

from pathlib import Path

import numpy as np
import pytest

from dan_jax import ik
from dan_jax.testing import load_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tool():
    return load_script(ROOT / "benchmarks" / "tools" / "ik_rankings.py")


def _file(tmp_path):
    """One arm, three targets, four candidates; a posture is safe when its first angle is >= 0.5."""
    thetas = np.zeros((1, 3, 4, 2), np.float32)
    thetas[0, 0, :, 0] = [0.0, 1.0, 0.1, 1.0]  # the judge ranks the dangerous row 2 first
    thetas[0, 1, :, 0] = [0.0, 0.0, 0.2, 0.1]  # nothing safe to reach
    thetas[0, 2, :, 0] = [0.9, 0.0, 0.0, 1.0]  # first solution safe
    thetas[..., 1] = np.arange(4)
    safe = np.moveaxis(thetas[..., 0] >= 0.5, -1, 0)  # (K, A, T)
    path = tmp_path / "candidates.npz"
    np.savez(
        path,
        thetas=thetas,
        p_all=np.zeros((1, 3, 4), np.float32),
        order=np.array([[[0, 2, 1, 3], [0, 1, 2, 3], [0, 1, 2, 3]]], np.int32),
        ik_status=np.full((1, 3, 4), int(ik.Status.CONVERGED), np.int32),
        ee_all=np.zeros((1, 3, 4), np.float32),
        dangerous_first=~safe[0],
        candidate_safe=safe,
        safe_any=safe[1:].any(0),
    )
    return path


def test_replay_counts_what_the_order_makes_safe(tool, tmp_path):
    """The judge's order needs two tries for pair 0; the pair with no safe candidate stays dangerous."""
    cands = tool.load(_file(tmp_path))
    r = tool.replay(cands, 3)
    assert (r["dangerous_first"], r["fixable"], r["made_safe_of_fixable"]) == (2, 1, 1)
    assert r["tries_mean"] == 2.5  # pair 0: rows 2 then 1; pair 1: all three tried
    assert tool.replay(cands, 1)["made_safe"] == 0  # one try: the judge's first pick is dangerous
    assert tool.replay(cands, 1, rule="farthest")["made_safe"] == 1  # row 3, safe, is farthest from the first solution
    assert tool.ceiling(cands)["made_safe_of_fixable"] == 1


def test_a_file_without_labels_is_refused(tool, tmp_path):
    """A file that is not a candidates file fails with the flag that writes one."""
    bad = tmp_path / "bad.npz"
    np.savez(bad, thetas=np.zeros((1, 1, 2, 2)))
    with pytest.raises(ValueError, match="--save-candidates"):
        tool.load(bad)


def test_without_the_search_the_candidates_set_what_is_fixable(tool, tmp_path):
    """A file written without --search-starts counts as fixable the pairs whose candidates include a safe one."""
    path = _file(tmp_path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z if k != "safe_any"}
    np.savez(path, **arrays)
    cands = tool.load(path)
    assert cands["safe_any"].tolist() == [[True, False, True]]
    assert tool.replay(cands, 3)["fixable"] == 1
