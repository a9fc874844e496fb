"""Which command each label, prediction and buffered datum of ``loop.make_step`` belongs to.

The paper learns danger of the command *before* the safety mechanism relaxes it
(``l_target``), not of the relaxed command sent to the motors; a loop that mixed the
two would learn the mechanism's own correction. These tests pin the pairing on the
toy plant, on steps where relaxation makes the two commands differ.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import (
    CommandParams,
    OnlineParams,
    PretrainParams,
    SafetyParams,
    labels,
    loop,
    network,
    pretrain,
    safety,
)
from dan_jax import testing as tp
from dan_jax.loop import LoopConfig, LoopParams

GEO = tp.GEOMETRIC
N_STEPS = 500
# A low threshold makes the safety mechanism relax often, so `sent` differs from `l_target`.
PARAMS = LoopParams(
    online=OnlineParams(c_diff=2.0, n_thre=5, n_max=1000),
    commands=CommandParams(period=0.4),
    safety=SafetyParams(f_thre=60.0),
)


@pytest.fixture(scope="module")
def dan():
    return jax.jit(lambda k: pretrain.pretrain(k, GEO, PretrainParams(n_samples=2000, epochs=20))[0])(jax.random.key(0))


@pytest.fixture(scope="module", params=[False, True], ids=["no-modify", "modify"])
def run(request, dan):
    """One arm for N_STEPS; beside each record, what the pre-step state predicts and labels."""
    cfg = LoopConfig(learn=True, modify=request.param, record_vectors=True)
    step = loop.make_step(tp.PLANT, GEO, cfg)
    model = jax.tree.map(lambda x: x[0], tp.models(jax.random.key(1), 1))
    model["limit"] = jnp.array([0.75, 1.3])

    def body(state, _):
        new, rec = step(state, model, PARAMS)
        v = rec.vectors
        seen = {
            "p_target": network.predict(state.learner.variables, v["l_target"]),
            "p_sent": network.predict(state.learner.variables, v["sent"]),
            "p_ref": network.predict(state.learner.variables, v["l_ref"]),
            "label": labels.safety_active(safety.step(state.safety, v["tension"], PARAMS.safety)[1]),
            "sent": safety.command(v["l_target"], state.safety),
        }
        return new, (rec, seen)

    state0 = loop.init(jax.random.key(2), tp.PLANT, GEO, dan, model, PARAMS)
    final, (rec, seen) = jax.jit(lambda s: jax.lax.scan(body, s, None, length=N_STEPS))(state0)
    rec, seen = jax.tree.map(np.asarray, (rec, seen))
    relaxed = np.any(rec.vectors["sent"] != rec.vectors["l_target"], axis=-1)
    assert relaxed.sum() > 10, "the test needs steps where relaxation changes the command"
    return request.param, final, rec, seen, relaxed


def test_sent_is_l_target_relaxed_by_the_previous_safety_state(run):
    _, _, rec, seen, _ = run
    np.testing.assert_array_equal(rec.vectors["sent"], seen["sent"])


def test_label_is_the_safety_mechanism_on_the_new_tension(run):
    _, _, rec, seen, _ = run
    np.testing.assert_array_equal(rec.label, seen["label"])
    assert 0 < rec.label.sum() < N_STEPS


def test_p_pred_is_the_dan_on_l_target_not_on_the_sent_command(run):
    modify, _, rec, seen, relaxed = run
    np.testing.assert_allclose(rec.p_pred, seen["p_target"], atol=1e-6)
    np.testing.assert_allclose(rec.p_ref, seen["p_ref"], atol=1e-6)
    # On relaxed steps the DAN of the sent command is another number, well beyond that tolerance.
    assert np.max(np.abs(rec.p_pred - seen["p_sent"])[relaxed]) > 1e-5
    if not modify:
        np.testing.assert_array_equal(rec.vectors["l_target"], rec.vectors["l_ref"])


def test_learner_buffers_l_target_with_its_label(run):
    _, final, rec, _, relaxed = run
    added = rec.added.astype(bool)
    n = int(final.learner.count)
    assert n == added.sum() and 3 <= n < PARAMS.online.n_max  # FIFO never wrapped: rows in time order
    np.testing.assert_array_equal(np.asarray(final.learner.buffer_l[:n]), rec.vectors["l_target"][added])
    np.testing.assert_array_equal(np.asarray(final.learner.buffer_p[:n]), rec.label[added])
    # Some kept data were relaxed when sent, so buffering `sent` would have differed.
    assert (added & relaxed).any()
