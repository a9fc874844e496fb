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


def test_replay_ranks_by_another_judges_p(tool, tmp_path):
    """replay(p=...): the order follows the given danger, so a judge that ranks the safe row first needs one try."""
    cands = tool.load(_file(tmp_path))
    p = np.ones((1, 3, 4), np.float32)
    p[0, 0, 1] = 0.0  # row 1 of pair 0 is safe
    assert tool.replay(cands, 1)["made_safe"] == 0
    assert tool.replay(cands, 1, p=p)["made_safe"] == 1


def test_offline_judges_never_see_the_pair_they_rank(tool, tmp_path):
    """Flipping one pair's labels leaves both offline judges' predictions for that pair unchanged."""
    import jax.numpy as jnp

    from dan_jax.params import FitParams, PretrainParams
    from dan_jax.plant import GeometricModel

    geo = GeometricModel(
        jnp.full(2, -1.0), jnp.full(2, 1.0), lambda th, f: 300.0 + 20.0 * jnp.concatenate([th, -th]), 4, 2
    )
    rng = np.random.default_rng(0)
    A, T, K = 2, 2, 3
    thetas = rng.uniform(-1, 1, (A, T, K, 2)).astype(np.float32)
    safe = thetas[..., 0] > 0  # (A, T, K)
    cands = {
        "thetas": thetas,
        "candidate_safe": np.moveaxis(safe, -1, 0),
        "ik_status": np.full((A, T, K), int(ik.Status.CONVERGED), np.int32),
    }
    small = {"fit_params": FitParams(epochs=2), "pretrain_params": PretrainParams(n_samples=200)}
    base = tool.offline_judges(cands, geo, 10.0, **small)
    flipped = dict(cands, candidate_safe=cands["candidate_safe"].copy())
    flipped["candidate_safe"][:, 0, 0] ^= True  # arm 0, target 0
    other = tool.offline_judges(flipped, geo, 10.0, **small)
    for name in ("posture prior", "per-arm offline"):
        assert base[name].shape == (A, T, K) and np.all((base[name] >= 0) & (base[name] <= 1))
        np.testing.assert_array_equal(base[name][0, 0], other[name][0, 0])
        assert not np.array_equal(base[name], other[name])  # the labels are used: elsewhere they change p


def test_tension_judge_learns_from_the_readings(tool, tmp_path):
    """--tension-judge: readings that fall with the first angle rank the safe row of pair 0 first."""
    from types import SimpleNamespace

    import jax.numpy as jnp

    path = _file(tmp_path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z}
    t0 = 300.0 - 250.0 * arrays["thetas"][..., :1]  # [N], dangerous where the first angle is small
    np.savez(path, **arrays, hold_tension=np.concatenate([t0, t0 * 0.5], -1).astype(np.float16))
    cands = tool.load(path)
    geo = SimpleNamespace(n_muscles=2, muscle_length=lambda th, f: jnp.stack([100.0 + 10.0 * th[0], 100.0 - th[1]]))
    judge = tool.tension_judge(cands, geo, 20.0, 200.0)
    first = cands["hold_tension"][:, :, 0]
    assert tool.replay(cands, 1)["made_safe"] == 0  # the file's judge tries the dangerous row 2 first
    assert tool.replay(cands, 1, relearn=judge, tension=first)["made_safe"] == 1
    with pytest.raises(ValueError, match="hold_tension"):
        tool.tension_judge({k: v for k, v in cands.items() if k != "hold_tension"}, geo, 20.0, 200.0)


def test_lookup_executor_reads_the_files_tensions(tool, tmp_path):
    """The lookup executor returns each posture's hold_tension from its row; an unknown posture reads NaN."""
    path = _file(tmp_path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z}
    ten = np.arange(24, dtype=np.float16).reshape(1, 3, 4, 2)
    np.savez(path, **arrays, hold_tension=ten)
    cands = tool.load(path)
    theta = cands["thetas"][:, :, 2].copy()
    theta[0, 1] = 99.0  # no such candidate
    out = tool.lookup_executor(cands)(None, None, theta, None)
    assert out["hold_tension"][0, 0].tolist() == [4.0, 5.0] and np.isnan(out["hold_tension"][0, 1]).all()
