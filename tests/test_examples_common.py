"""The examples' shared setup: a slice of a saved DAN population is the same arms."""

import argparse

import jax
import numpy as np
import pytest

from sims import scripts as common


def _args(**kw):
    base = dict(arms=8, seed=3, model=None, dan=None, dan_arms=None)
    base.update(kw)
    return argparse.Namespace(**base)


def test_first_arms_of_a_population_are_the_same_arms(monkeypatch):
    """make_arms with population N and arms K randomizes with the first K keys of the N-arm population."""
    from sims import arm as arm_lib
    from sims import randomize as rnd

    seen = []
    monkeypatch.setattr(arm_lib, "make_arm", lambda model, config=None: argparse.Namespace(nominal=None))
    monkeypatch.setattr(rnd, "randomize", lambda model, keys, params: (seen.append(keys), (None, None))[1])
    common.make_arms(_args(arms=8))
    sub_args = _args(arms=3)
    sub_args.population = 8
    common.make_arms(sub_args)
    full, sub = (np.asarray(jax.random.key_data(k)) for k in seen)
    assert sub.shape[0] == 3
    np.testing.assert_array_equal(sub, full[:3])
    assert not np.array_equal(sub[0], sub[1])  # distinct arms, not one repeated


def test_dan_arms_without_dan_is_refused():
    """--dan-arms alone is a clear error, not a silent full population."""
    with pytest.raises(ValueError, match="--dan-arms needs --dan"):
        common.adopt_dan_population(_args(dan_arms=2))


def test_durations_off_a_typed_chunk_are_refused_before_running():
    """A typed --chunk that the typed durations do not fill is refused (the sweep once learned 4 min, then failed)."""
    p = argparse.ArgumentParser()
    ok = argparse.Namespace(seconds=300.0, eval_seconds=40.0, chunk=500)  # 37500 and 5000 steps
    common.fit_durations(p, ok, eval_fraction=0.5, snapshot_fractions=(1.0,))
    assert ok.chunk == 500 and ok.eval_seconds == 40.0
    with pytest.raises(SystemExit):
        common.fit_durations(
            p,
            argparse.Namespace(seconds=300.0, eval_seconds=30.0, chunk=500),  # 3750 steps
            eval_fraction=0.5,
            snapshot_fractions=(1.0,),
        )


def test_duration_error_message_names_the_flag(capsys):
    """The error says which flag, its steps and the chunk."""
    p = argparse.ArgumentParser()
    with pytest.raises(SystemExit):
        common.fit_durations(p, argparse.Namespace(seconds=300.0, eval_seconds=30.0, chunk=500), eval_fraction=0.5)
    err = capsys.readouterr().err
    assert "--eval-seconds 30 s is 3750 control steps" in err and "--chunk 500" in err


def test_prior_rows_pair_each_command_with_the_reading_before_it():
    """--fleet-prior with the tension input: row k is (l at step k*stride + 1, f at step k*stride)."""
    from types import SimpleNamespace

    A, T, m, stride = 2, 50, 3, 25
    t = np.arange(T, dtype=np.float32)[None, :, None] * np.ones((A, 1, m), np.float32)
    r = SimpleNamespace(
        vectors={"l_target": 1000.0 + t, "tension": t},
        label=np.zeros((A, T), np.float32),
        fault=np.zeros((A, T), np.int32),
        finite=np.ones((A, T), bool),
    )
    rows = common._prior_rows(r, stride, tension=True)
    np.testing.assert_array_equal(rows["l"][0, :, 0], [1001.0, 1026.0])
    np.testing.assert_array_equal(rows["f"][0, :, 0], [0.0, 25.0])
    assert rows["ok"].shape == (A, 2) and rows["ok"].all()
    r.finite[1, 25] = False  # a bad reading makes the row after it unusable
    assert common._prior_rows(r, stride, tension=True)["ok"].tolist() == [[True, True], [True, False]]
    r.vectors["length"] = 500.0 + t
    wired = common._prior_rows(r, stride, tension=True, wire=True)
    np.testing.assert_array_equal(wired["w"][0, :, 0], [500.0, 525.0])  # the wire beside the reading
    assert wired["ok"].tolist() == [[True, True], [True, False]]
    plain = common._prior_rows(r, stride, tension=False)
    assert set(plain) == {"l", "p", "ok"} and plain["l"][0, :, 0].tolist() == [1000.0, 1025.0]


def test_prior_rows_horizon_labels_danger_ahead():
    """--prior-horizon H: a row is dangerous if any of its step and the H - 1 after it is, faults skipped."""
    from types import SimpleNamespace

    A, T, stride = 1, 50, 25
    label = np.zeros((A, T), np.float32)
    label[0, 30] = 1.0  # danger 5 steps after the row at step 25
    r = SimpleNamespace(
        vectors={"l_target": np.zeros((A, T, 2), np.float32), "tension": np.zeros((A, T, 2), np.float32)},
        label=label,
        fault=np.zeros((A, T), np.int32),
        finite=np.ones((A, T), bool),
    )
    assert np.asarray(common._prior_rows(r, stride, False)["p"]).tolist() == [[0.0, 0.0]]
    assert np.asarray(common._prior_rows(r, stride, False, horizon=5)["p"]).tolist() == [[0.0, 0.0]]
    assert np.asarray(common._prior_rows(r, stride, False, horizon=6)["p"]).tolist() == [[0.0, 1.0]]
    r.fault[0, 30] = 1  # a faulted step's label is not danger ahead
    assert np.asarray(common._prior_rows(r, stride, False, horizon=10)["p"]).tolist() == [[0.0, 0.0]]
    r.fault[0, 30] = 0
    assert np.asarray(common._prior_rows(r, stride, True, horizon=6)["p"]).tolist() == [[0.0, 1.0]]  # row at step 26
    label[0, 49], label[0, 30] = 1.0, 0.0  # the chunk's last step
    assert np.asarray(common._prior_rows(r, stride, False, horizon=40)["p"]).tolist() == [[0.0, 1.0]]  # past the end


def test_candidate_rows_pair_each_candidate_with_its_steps_reading():
    """--prior-label lookahead: every candidate row carries its step's tension and health, in order."""
    A, S, K, m = 2, 3, 4, 2
    step = np.arange(A * S, dtype=np.float32).reshape(A, S)
    rec = {
        "l": np.broadcast_to(step[:, :, None, None] * 10 + np.arange(K)[None, None, :, None], (A, S, K, m)),
        "p": np.broadcast_to(np.arange(K, dtype=np.float32), (A, S, K)),
        "f": np.broadcast_to(step[:, :, None], (A, S, m)),
        "ok": step != 4,
    }
    rows = common._candidate_rows(rec)
    assert rows["l"].shape == (A * S * K, m) and rows["f"].shape == (A * S * K, m)
    np.testing.assert_array_equal(rows["l"][:, 0] // 10, rows["f"][:, 0])  # the candidate's own step's reading
    np.testing.assert_array_equal(rows["p"][:K], np.arange(K))
    assert rows["ok"].sum() == (A * S - 1) * K and not rows["ok"][4 * K : 5 * K].any()
    assert "w" not in rows
    wired = common._candidate_rows({**rec, "w": rec["f"] + 100.0})
    np.testing.assert_array_equal(wired["w"], rows["f"] + 100.0)
