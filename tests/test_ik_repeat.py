"""benchmarks/tools/ik_repeat.py: the candidates' labels under new noise draws."""

from pathlib import Path

import numpy as np
import pytest

from dan_jax.testing import load_script

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tool():
    return load_script(ROOT / "benchmarks" / "tools" / "ik_repeat.py")


def test_the_run_json_is_found_beside_the_candidates(tool, tmp_path):
    """RUN_candidates.npz pairs with RUN.json, candidates.npz with metrics.json; another name needs --run."""
    assert tool.run_json(tmp_path / "ik_h100_candidates.npz") == tmp_path / "ik_h100.json"
    assert tool.run_json(tmp_path / "candidates.npz") == tmp_path / "metrics.json"
    with pytest.raises(ValueError, match="--run"):
        tool.run_json(tmp_path / "other.npz")


def test_flips_count_only_reached_candidates(tool):
    """A label that differs between draws counts, on reached candidates only."""
    a = np.array([[[True, False]], [[True, True]]])  # (K=2, A=1, T=2)
    b = np.array([[[False, False]], [[True, False]]])
    reached = np.array([[[True, True], [True, False]]])  # (A, T, K): pair 1's row 1 never reached
    assert tool.flips(a, b, reached) == pytest.approx(1 / 3)
    assert tool.flips(a, a, reached) == 0.0


def test_known_odds_are_the_share_of_draws_a_candidate_was_safe(tool):
    """p is 1 minus the share of the draws in which the candidate executed safely, laid out (A, T, K)."""
    draws = np.zeros((4, 2, 1, 1), bool)  # (D, K, A, T)
    draws[:3, 0] = True  # row 0 safe in 3 of 4 draws, row 1 never
    p = tool.known_odds(draws)
    assert p.shape == (1, 1, 2)
    np.testing.assert_allclose(p[0, 0], [0.25, 1.0])


def test_another_draws_labels_set_what_is_fixable(tool):
    """with_labels: fixable follows the new labels of rows 1.., the first solution left out."""
    cands = {"candidate_safe": np.zeros((2, 1, 1), bool), "safe_any": np.ones((1, 1), bool)}
    safe = np.array([[[True]], [[False]]])  # only row 0, the first solution, is safe
    assert not tool.with_labels(cands, safe)["safe_any"].any()
    assert tool.with_labels(cands, safe[::-1])["safe_any"].all()


def test_tensions_file_keeps_every_field_and_never_overwrites(tool, tmp_path):
    """write_with_tensions copies the candidates file, adds hold_tension, and refuses an existing file."""
    src, dst = tmp_path / "c.npz", tmp_path / "t.npz"
    np.savez(src, thetas=np.zeros((1, 2, 3, 5)), order=np.arange(3))
    tension = np.full((1, 2, 3, 4), 201.5)  # [N]
    tool.write_with_tensions(src, dst, tension)
    with np.load(dst) as z:
        assert set(z.files) == {"thetas", "order", "hold_tension"}
        assert z["hold_tension"].dtype == np.float16 and z["hold_tension"].shape == (1, 2, 3, 4)
        np.testing.assert_allclose(z["hold_tension"], 201.5)
    with pytest.raises(FileExistsError):
        tool.write_with_tensions(src, dst, tension)
    with pytest.raises(ValueError, match="hold_tension"):
        tool.write_with_tensions(src, tmp_path / "u.npz", tension[:, :1])
