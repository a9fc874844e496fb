"""The experiment helpers on the toy plant: snapshots, evaluation and the metrics.json keys."""

import jax
import numpy as np

from dan_jax import CommandParams, OnlineParams, experiments, loop, network
from dan_jax import testing as tp
from dan_jax.loop import LoopConfig, LoopParams

PARAMS = LoopParams(online=OnlineParams(c_diff=5.0, n_thre=5), commands=CommandParams(period=0.4))
KEYS = ["agreement", "balanced_accuracy", "precision", "recall", "never_danger", "danger_fraction", "data_kept"]


def test_learn_evaluate_and_metrics_keys():
    """learn() snapshots at the asked times; metrics carry the online-learning keys per snapshot."""
    models = tp.models(jax.random.key(1), 2)
    v = network.init(jax.random.key(0), tp.M)
    init = jax.vmap(lambda k, m: loop.init(k, tp.PLANT, tp.GEOMETRIC, v, m, PARAMS))
    state = init(jax.random.split(jax.random.key(2), 2), models)
    learn_fn = loop.batched_rollout(tp.PLANT, tp.GEOMETRIC, LoopConfig())
    eval_fn = loop.batched_rollout(tp.PLANT, tp.GEOMETRIC, LoopConfig(learn=False))
    dt, chunk = tp.PLANT.dt, 25
    _, snaps, tally, timeline = experiments.learn(
        learn_fn, state, models, PARAMS, 1.2, [0.0, 0.6, 1.2], dt, chunk, progress=False
    )
    assert sorted(snaps) == [0.0, 0.6, 1.2]
    assert timeline.label.shape == (1, 150) and int(tally.steps[0]) == 150
    eval_state = init(jax.random.split(jax.random.key(3), 2), models)
    results = {
        t: experiments.summarize(
            experiments.evaluate(eval_fn, eval_state, models, PARAMS, s, 0.4, dt, chunk, progress=False)[0], 0.4
        )
        for t, s in snaps.items()
    }
    m = experiments.online_learning_metrics(results, tally, 1.2)
    for k in KEYS:
        assert k in m, k
    assert set(m["agreement"]) == {"0", "0.6", "1.2"}
    assert 0.0 <= m["agreement"]["1.2"]["mean"] <= 1.0
    np.testing.assert_allclose(  # the baseline agrees exactly on the safe steps
        m["never_danger"]["0"]["agreement"]["mean"], 1.0 - m["eval_danger_fraction"]["0"]["mean"], rtol=1e-6
    )
    # one batch of all snapshots scores every snapshot exactly as its own run does
    batched = experiments.evaluate_snapshots(eval_fn, eval_state, models, PARAMS, snaps, 0.4, dt, chunk, progress=False)
    for t, s in snaps.items():
        one = experiments.evaluate(eval_fn, eval_state, models, PARAMS, s, 0.4, dt, chunk, progress=False)[0]
        for name, a, b in zip(experiments.Tally._fields, one, batched[t]):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6, err_msg=name)


def test_tile_state_keeps_shared_leaves_once():
    """tile_state copies per-arm leaves K times and leaves a batch-shared buffer (MuJoCo Warp's contacts) alone."""
    models = tp.models(jax.random.key(1), 3)
    v = network.init(jax.random.key(0), tp.M)
    state = jax.vmap(lambda k, m: loop.init(k, tp.PLANT, tp.GEOMETRIC, v, m, PARAMS))(
        jax.random.split(jax.random.key(2), 3), models
    )
    shared = {"_impl": {"contact__dist": np.zeros((7,), np.float32), "contact__pos": np.zeros((3, 3), np.float32)}}
    state = state._replace(plant=(state.plant, shared))  # a stand-in for warp's shared contact buffer
    axes = experiments.state_axes(state)
    assert axes.plant[1]["_impl"]["contact__dist"] is None and axes.plant[1]["_impl"]["contact__pos"] is None
    tiled = experiments.tile_state(state, 2)
    assert tiled.plant[1]["_impl"]["contact__pos"].shape == (3, 3)  # leading 3 = arms, but a contact buffer
    assert tiled.plant[1]["_impl"]["contact__dist"].shape == (7,)
    np.testing.assert_array_equal(np.asarray(tiled.t), np.concatenate([np.asarray(state.t)] * 2))
    for a, b in zip(jax.tree.leaves(tiled.learner), jax.tree.leaves(state.learner)):
        assert a.shape[0] == 2 * b.shape[0]


def test_fleet_folds_never_put_an_arm_in_its_own_prior():
    """Every arm is evaluated once, by a fold whose prior arms exclude it."""
    folds = experiments.fleet_folds(7, 2)
    evaluated = np.concatenate([e for _, e in folds])
    assert sorted(evaluated.tolist()) == list(range(7))
    for prior, ev in folds:
        assert not set(prior.tolist()) & set(ev.tolist()) and len(prior) > 0


def test_stream_rows_take_only_the_chosen_arms_segments_and_labels():
    """Rows come from the given arms and segments only; unlabelled (NaN) steps are dropped."""
    A, S, T = 3, 4, 6
    x = np.zeros((A, S, T, 2), np.float32)
    x[..., 0] = np.arange(A)[:, None, None]  # arm id
    x[..., 1] = np.arange(S)[None, :, None]  # segment id
    p = np.ones((A, S, T), np.float32)
    p[0, 1, 2] = np.nan
    rows_x, rows_p = experiments.stream_rows(x, p, arms=[0, 2], segments=[1, 3], stride=2)
    assert set(rows_x[:, 0].tolist()) == {0.0, 2.0} and set(rows_x[:, 1].tolist()) == {1.0, 3.0}
    assert len(rows_p) == 2 * 2 * 3 - 1 and np.all(np.isfinite(rows_p))


def test_masked_mean_per_arm_ignores_unmasked_values():
    """masked_mean: per row over the masked steps; NaN outside the mask ignored; an empty row is NaN."""
    x = np.array([[1.0, 2.0, np.nan, 4.0], [5.0, 6.0, 7.0, 8.0]])
    mask = np.array([[True, False, False, True], [False, False, False, False]])
    m = experiments.masked_mean(x, mask)
    assert m[0] == 2.5
    assert np.isnan(m[1])
