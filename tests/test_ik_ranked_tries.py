"""examples/prioritized_ik.py's multistart_executed driver: candidates tried in the judge's order."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from dan_jax import ik
from dan_jax.testing import load_script

ROOT = Path(__file__).resolve().parents[1]
REACHED, MISSED = int(ik.Status.CONVERGED), int(ik.Status.LEVEL1_INFEASIBLE)


@pytest.fixture(scope="module")
def ranked_tries():
    return load_script(ROOT / "examples" / "prioritized_ik.py").ranked_tries


def _case():
    """One arm, three targets, four candidates; a posture is dangerous when its first angle is < 0.5."""
    thetas = np.zeros((1, 3, 4, 2), np.float32)
    thetas[0, 0, :, 0] = [0.0, 1.0, 0.1, 1.0]  # rows 1 and 3 safe; the judge ranks row 2 first
    thetas[0, 1, :, 0] = [0.0, 1.0, 0.2, 1.0]  # row 1 safe but misses the target
    thetas[0, 2, :, 0] = [0.0, 0.0, 0.0, 1.0]  # first solution was safe: nothing to try
    thetas[..., 1] = np.arange(4)  # which row a returned posture came from
    status = np.full((1, 3, 4), REACHED, np.int32)
    status[0, 1, 1] = MISSED
    info = SimpleNamespace(
        order=np.array([[[0, 2, 1, 3], [1, 0, 2, 3], [3, 2, 1, 0]]], np.int32),
        ik_status=status,
        thetas=thetas,
        ee_all=np.arange(12, dtype=np.float32).reshape(1, 3, 4) * 1e-3,
    )
    calls = []

    def executor(models, variables, theta, keys):
        calls.append(np.asarray(theta))
        return {"danger_hold": np.asarray(theta)[..., 0] < 0.5}

    return info, executor, calls, np.array([[True, True, False]])


def test_tries_follow_the_judge_and_stop_at_the_first_safe(ranked_tries):
    """Row 0 and rows that miss the target are skipped; a pair stops once a try is safe."""
    info, executor, calls, dangerous = _case()
    rt = ranked_tries(executor, None, None, info, None, dangerous, 3)
    assert rt["safe"].tolist() == [[True, True, False]]
    assert rt["tries"].tolist() == [[2, 2, 0]]
    assert rt["theta"][0, :, 1].tolist() == [1.0, 3.0, 0.0]  # rows tried last; pair 2 keeps row 0
    np.testing.assert_allclose(rt["ee_error"][0], [1e-3, 7e-3, 8e-3])  # those rows' errors
    assert rt["candidates"].tolist() == [[3, 2, 3]]
    assert len(calls) == 2  # everything safe after the second try


def test_rounds_cap_the_tries(ranked_tries):
    """With one try allowed, a pair whose best-ranked candidate is dangerous stays dangerous."""
    info, executor, _, dangerous = _case()
    rt = ranked_tries(executor, None, None, info, None, dangerous, 1)
    assert rt["safe"].tolist() == [[False, False, False]] and rt["tries"].tolist() == [[1, 1, 0]]


def test_avoid_skips_candidates_near_a_dangerous_posture(ranked_tries):
    """avoid=d: the best-ranked candidate within d of the dangerous first solution waits; a farther one goes first."""
    info, executor, _, dangerous = _case()
    info.thetas[..., 1] *= 1e-3  # the row tag, now [mrad]: the first angle sets the distances
    # pair 0: row 2 (0.1 rad from the dangerous first solution) is ranked first, row 1 (1 rad) next
    rt = ranked_tries(executor, None, None, info, None, dangerous, 3, avoid=0.5)
    assert rt["safe"].tolist() == [[True, True, False]]
    assert rt["tries"].tolist() == [[1, 1, 0]]  # both pairs go to a far, safe row at once
    np.testing.assert_allclose(rt["theta"][0, :, 1] * 1e3, [1.0, 3.0, 0.0])
    plain = ranked_tries(executor, None, None, info, None, dangerous, 3)
    assert plain["tries"].tolist() == [[2, 2, 0]]


def test_embed_sets_the_space_of_the_distance(ranked_tries):
    """embed: distances are measured between the embedded postures (e.g. muscle lengths), not the angles."""
    info, executor, _, dangerous = _case()
    info.thetas[..., 1] *= 1e-3
    # ten times the first angle: row 2 is now 1.0 from the first solution, beyond avoid=0.5, so nothing is skipped
    rt = ranked_tries(executor, None, None, info, None, dangerous, 3, avoid=0.5, embed=lambda th: 10.0 * th[..., :1])
    assert rt["tries"].tolist() == [[2, 2, 0]]
    assert rt["safe"].tolist() == [[True, True, False]]


def test_farthest_rule_tries_away_from_the_dangerous_postures(ranked_tries):
    """rule="farthest" ignores the judge: the first try is the candidate farthest from the first solution."""
    info, executor, calls, dangerous = _case()
    rt = ranked_tries(executor, None, None, info, None, dangerous, 3, rule="farthest")
    assert rt["safe"].tolist() == [[True, True, False]]
    assert rt["tries"].tolist() == [[1, 1, 0]]
    assert rt["theta"][0, :, 1].tolist() == [3.0, 3.0, 0.0]  # row 3 is farthest in both pairs
    assert len(calls) == 1


def test_danger_weight_trades_distance_against_the_judge(ranked_tries):
    """rule="farthest" with danger_weight: a far candidate the judge finds dangerous waits for a near safe one."""
    info, _, _, dangerous = _case()
    info.thetas[..., 1] *= 1e-3
    info.thetas[0, 0, :, 0] = [0.0, 0.6, 0.1, 0.9]  # row 3 farthest and dangerous (> 0.8), row 1 safe
    danger = lambda th: (th[..., 0] < 0.5) | (th[..., 0] > 0.8)  # noqa: E731

    def executor(models, variables, theta, keys):
        return {"danger_hold": danger(np.asarray(theta))}

    info.p_all = np.zeros((1, 3, 4), np.float32)
    info.p_all[0, 0] = [1.0, 0.0, 1.0, 1.0]  # the judge: only row 1 safe
    far = ranked_tries(executor, None, None, info, None, dangerous, 3, rule="farthest")
    traded = ranked_tries(executor, None, None, info, None, dangerous, 3, rule="farthest", danger_weight=1.0)
    assert far["tries"][0, 0] == 2 and traded["tries"][0, 0] == 1  # 0.9 - 1.0 < 0.6 - 0.0
    assert traded["safe"][0, 0] and traded["theta"][0, 0, 0] == np.float32(0.6)
    info.p_all[0, 0, 1] = np.nan  # a non-finite prediction counts as dangerous, never as a pick
    nan = ranked_tries(executor, None, None, info, None, dangerous, 1, rule="farthest", danger_weight=1.0)
    assert nan["theta"][0, 0, 0] == np.float32(0.9)
    for bad in ({"rule": "judge", "danger_weight": 1.0}, {"rule": "farthest", "danger_weight": -1.0}):
        with pytest.raises(ValueError, match="danger_weight"):
            ranked_tries(executor, None, None, info, None, dangerous, 3, **bad)


def test_random_rule_tries_only_reaching_candidates(ranked_tries):
    """rule="random" shuffles the order, never tries row 0 or a candidate that misses, and is seeded."""
    info, executor, _, dangerous = _case()
    runs = [ranked_tries(executor, None, None, info, None, dangerous, 3, rule="random", seed=s) for s in (0, 0, 1)]
    for rt in runs:
        assert rt["safe"].tolist() == [[True, True, False]]
        assert rt["theta"][0, 0, 1] in (1.0, 3.0) and rt["theta"][0, 1, 1] == 3.0
    assert runs[0]["tries"].tolist() == runs[1]["tries"].tolist()
    with pytest.raises(ValueError, match="rule"):
        ranked_tries(executor, None, None, info, None, dangerous, 3, rule="best")


def test_posture_rows_label_every_reaching_candidate():
    """posture_rows: each candidate executed with its pair's key; a missed target or a non-finite run is unusable."""
    rows = load_script(ROOT / "examples" / "prioritized_ik.py").posture_rows
    info, _, _, _ = _case()
    seen = []

    def executor(models, variables, theta, keys):
        seen.append(keys)
        theta = np.asarray(theta)
        tension = np.stack([theta[..., 0], 2 * theta[..., 0]], -1)  # (A, T, m=2) [N]
        return {"danger_hold": theta[..., 0] < 0.5, "finite": theta[..., 1] != 2, "hold_tension": tension}

    usable, danger, tension = rows(executor, None, None, info.thetas, info.ik_status, "pair keys")
    assert usable.shape == danger.shape == (1, 3, 4) and seen == ["pair keys"] * 4
    assert tension.shape == (1, 3, 4, 2)  # each candidate's muscles, laid out as its thetas
    np.testing.assert_array_equal(tension[..., 1], 2 * np.asarray(info.thetas)[..., 0])
    assert usable[0].tolist() == [[True, True, False, True], [True, False, False, True], [True, True, False, True]]
    assert danger[0, 0].tolist() == [True, False, True, False]


def test_relearn_reranks_between_tries(ranked_tries):
    """relearn: each try takes the untried candidate the re-trained judge finds least dangerous."""
    info, executor, calls, dangerous = _case()
    seen = []

    def relearn(theta, danger, mask):
        seen.append((theta.shape, danger.copy(), mask.copy()))
        p = np.zeros((1, 3, 4), np.float32)
        p[0, :, 3] = -1.0  # row 3 first, against the judge's order for pair 0
        return p

    rt = ranked_tries(executor, None, None, info, None, dangerous, 3, relearn=relearn)
    assert rt["safe"].tolist() == [[True, True, False]]
    assert rt["tries"].tolist() == [[1, 1, 0]]
    assert rt["theta"][0, :, 1].tolist() == [3.0, 3.0, 0.0]
    assert seen[0][0] == (1, 3, 1, 2)  # before the first try: the first solutions of all pairs
    assert seen[0][1].tolist() == [[[True], [True], [False]]] and seen[0][2].all()
    assert len(seen) == 1 and len(calls) == 1


def test_relearn_sees_failed_tries(ranked_tries):
    """A try that failed is passed to relearn, labelled dangerous, before the next one."""
    info, executor, _, dangerous = _case()
    seen = []

    def relearn(theta, danger, mask):
        seen.append((danger.copy(), mask.copy()))
        return np.broadcast_to(np.array([0.0, 0.2, 0.1, 0.3], np.float32), (1, 3, 4))  # the judge's own order

    rt = ranked_tries(executor, None, None, info, None, dangerous, 3, relearn=relearn)
    assert rt["tries"].tolist() == [[2, 2, 0]]
    danger, mask = seen[1]
    assert danger.shape == (1, 3, 2) and mask[0, :, 1].tolist() == [True, True, False]
    assert danger[0, :2, 1].tolist() == [True, True]  # rows 2 of both pairs were dangerous
    with pytest.raises(ValueError, match="relearn"):
        ranked_tries(executor, None, None, info, None, dangerous, 3, rule="farthest", relearn=relearn)


def test_tension_reaches_relearn_with_the_tries_readings(ranked_tries):
    """With tension, relearn gets the first solutions' readings, then each try's hold_tension."""
    info, _, _, dangerous = _case()
    first = np.full((1, 3, 2), 7.0, np.float32)

    def executor(models, variables, theta, keys):
        th = np.asarray(theta)
        return {"danger_hold": th[..., 0] < 0.5, "hold_tension": np.repeat(th[..., 1:], 2, -1)}  # its row, [N]

    seen = []

    def relearn(theta, danger, mask, tension):
        seen.append(tension.copy())
        return np.broadcast_to(np.array([0.0, 0.2, 0.1, 0.3], np.float32), (1, 3, 4))

    rt = ranked_tries(executor, None, None, info, None, dangerous, 3, relearn=relearn, tension=first)
    assert rt["tries"].tolist() == [[2, 2, 0]]
    assert seen[0].shape == (1, 3, 1, 2) and (seen[0] == 7.0).all()
    assert seen[1][0, :2, 1].tolist() == [[2.0, 2.0], [2.0, 2.0]]  # the first try was row 2 of both pairs
    with pytest.raises(ValueError, match="tension"):
        ranked_tries(executor, None, None, info, None, dangerous, 3, relearn=relearn, tension=first[:, :2])
