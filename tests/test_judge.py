"""Judges of danger: the DAN, a user's own, and the simulation-only look-ahead, all through one code path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import ModifyParams, ik, judge, loop, modify, network
from dan_jax import testing as tp
from dan_jax.loop import LoopConfig, LoopParams

GEO = tp.GEOMETRIC
PARAMS = LoopParams()


@pytest.fixture(scope="module")
def pressed():
    """A toy arm at rest whose actual joint-0 limit (0.3 rad) is far inside the model's (1 rad)."""
    model = {"offset": jnp.zeros(tp.M), "limit": jnp.array([0.3, 1.3]), "noise": jnp.zeros(())}
    variables = network.init(jax.random.key(0), tp.M)
    state = loop.init(jax.random.key(1), tp.PLANT, GEO, variables, model, PARAMS)
    f = jnp.full((tp.M,), 10.0)
    safe = GEO.muscle_length(jnp.array([0.0, 0.0]), f)
    into_wall = GEO.muscle_length(jnp.array([0.9, 0.0]), f)  # commands joint 0 far past the actual limit
    return model, state, safe, into_wall


def test_lookahead_flags_a_command_into_the_wall(pressed):
    """Holding a command past the actual joint limit raises tension above f_thre; rest does not."""
    model, state, safe, into_wall = pressed
    h = judge.lookahead(tp.PLANT, horizon=20)(state, model, PARAMS, jax.random.key(2))
    h = jax.jit(h)
    assert float(h(into_wall)) == 1.0 and float(h(safe)) == 0.0


def test_lookahead_leaves_the_arm_state_untouched(pressed):
    """The judge steps a copy: the loop state's leaves are bit-identical after any number of calls."""
    model, state, safe, into_wall = pressed

    def host(t):
        return [
            np.array(jax.random.key_data(x) if jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else x)
            for x in jax.tree.leaves(t)
        ]

    before = host(state)
    h = jax.jit(judge.lookahead(tp.PLANT, horizon=5)(state, model, PARAMS, jax.random.key(2)))
    for l in (safe, into_wall, into_wall):
        h(l)
    for a, b in zip(before, host(state)):
        np.testing.assert_array_equal(a, b)


def test_every_judge_plugs_into_modification(pressed):
    """The same modify() takes the DAN, a user's function and the look-ahead; approach stops before danger."""
    model, state, safe, into_wall = pressed
    mp = ModifyParams(method="approach", n_iter=10)
    wall = lambda l: (l[0] > 300.0 + 30.0 * 0.5).astype(jnp.float32)  # noqa: E731  user's rule: theta_0 > 0.5 rad
    for name, build in (
        ("dan", judge.dan()),
        ("user", judge.constant(wall)),
        ("lookahead", judge.lookahead(tp.PLANT, horizon=20)),
    ):
        h = build(state, model, PARAMS, jax.random.key(3))
        out, info = jax.jit(lambda a, b: modify.modify(h, a, b, mp))(into_wall, safe)
        assert out.shape == safe.shape and bool(jnp.all(jnp.isfinite(out)))
        if name != "dan":  # an untrained DAN may or may not flag it
            assert bool(info.modified) and float(info.p_safe) == 0.0  # stopped on the safe side
            assert float(jnp.linalg.norm(out - safe)) > 0.0  # and moved toward the target


def test_every_judge_plugs_into_ik(pressed):
    """solve_avoiding takes the look-ahead and a user's judge as its danger function."""
    model, state, _, _ = pressed
    f = jnp.full((tp.M,), 10.0)
    x_ref = GEO.forward_kinematics(jnp.array([0.9, 0.2]))  # reached first at a posture past the actual limit
    for build in (
        judge.constant(lambda l: (l[0] > 300.0 + 30.0 * 0.5).astype(jnp.float32)),
        judge.lookahead(tp.PLANT, horizon=20),
    ):
        h = build(state, model, PARAMS, jax.random.key(4))
        theta, info = ik.solve_avoiding(jnp.zeros(2), x_ref, GEO, h, f, ik.IKParams())
        assert bool(jnp.all(jnp.isfinite(theta))) and float(info.p_history[0]) == 1.0


def test_lookahead_horizon_is_checked():
    """A horizon that is not a positive int, or an unknown noise mode, is refused when the judge is made."""
    with pytest.raises(ValueError, match="horizon"):
        judge.lookahead(tp.PLANT, horizon=0)
    with pytest.raises(ValueError, match="noise"):
        judge.lookahead(tp.PLANT, noise="none")


def test_fresh_noise_lookahead_sees_other_noise_than_the_arms(pressed):
    """On a noise-free arm 'fresh' answers as 'replay'; on a noisy one at the threshold, replay foresees the
    arm's own reading and fresh does not."""
    from dan_jax import safety

    model, state, safe, into_wall = pressed
    key = jax.random.key(2)
    for l in (safe, into_wall):
        a = judge.lookahead(tp.PLANT, horizon=20)(state, model, PARAMS, key)(l)
        b = judge.lookahead(tp.PLANT, horizon=20, noise="fresh")(state, model, PARAMS, key)(l)
        assert float(a) == float(b)
    cmd = safety.command(into_wall, state.safety)
    f_thre = float(jnp.max(tp.PLANT.step(key, cmd, state.plant, model)[1].tension))  # its noise-free tension
    params = PARAMS.replace(safety=PARAMS.safety.replace(f_thre=f_thre))
    noisy = {**model, "noise": jnp.asarray(5.0)}  # [N]: each reading passes f_thre by chance
    replay, fresh, read = [], [], []
    for k in jax.random.split(jax.random.key(3), 32):
        replay.append(float(judge.lookahead(tp.PLANT, horizon=1)(state, noisy, params, k)(into_wall)))
        fresh.append(float(judge.lookahead(tp.PLANT, horizon=1, noise="fresh")(state, noisy, params, k)(into_wall)))
        f = tp.PLANT.step(loop.plant_keys(k, 1)[0], cmd, state.plant, noisy)[1].tension  # what the arm will read
        read.append(float(jnp.any(f > f_thre)))
    assert replay == read and 0 < sum(read) < 32
    assert fresh != read


@pytest.fixture(scope="module")
def loop_case():
    """Four toy arms whose actual joint-0 limit is narrower than the model's: commands press the wall."""
    from dan_jax import CommandParams, PretrainParams, pretrain

    models = tp.models(jax.random.key(1), 4)
    models["limit"] = jnp.tile(jnp.array([0.45, 1.3]), (4, 1))
    dan = jax.jit(lambda k: pretrain.pretrain(k, GEO, PretrainParams(n_samples=2000, epochs=10))[0])(jax.random.key(0))
    params = LoopParams(commands=CommandParams(period=0.4), modify=ModifyParams(method="approach", n_iter=8))
    keys = jax.random.split(jax.random.key(5), 4)
    state = jax.vmap(lambda k, m: loop.init(k, tp.PLANT, GEO, dan, m, params))(keys, models)

    def run(config, n=300):
        fn = jax.jit(jax.vmap(loop.make_rollout(tp.PLANT, GEO, config), in_axes=(0, 0, None, None)), static_argnums=3)
        return fn(state, models, params, n)

    return run


def test_a_judge_that_never_flags_changes_nothing(loop_case):
    """Modification judged by a constant-safe judge sends exactly what no modification sends."""
    from dan_jax.loop import LoopConfig

    s0, r0 = loop_case(LoopConfig(learn=False, record_vectors=True))
    s1, r1 = loop_case(
        LoopConfig(learn=False, modify=True, record_vectors=True, judge=judge.constant(lambda l: jnp.zeros(())))
    )
    np.testing.assert_array_equal(np.asarray(r0.vectors["sent"]), np.asarray(r1.vectors["sent"]))
    np.testing.assert_array_equal(np.asarray(r0.label), np.asarray(r1.label))
    np.testing.assert_array_equal(np.asarray(r0.p_pred), np.asarray(r1.p_pred))  # still the DAN's view
    np.testing.assert_array_equal(np.asarray(s0.plant), np.asarray(s1.plant))


def test_lookahead_judged_modification_lowers_danger(loop_case):
    """The look-ahead ceiling, through the loop's own modification, sees and avoids the wall."""
    from dan_jax.loop import LoopConfig

    _, r0 = loop_case(LoopConfig(learn=False))
    _, r1 = loop_case(LoopConfig(learn=False, modify=True, judge=judge.lookahead(tp.PLANT, horizon=5)))
    before, after = float(r0.label.mean()), float(r1.label.mean())
    assert before > 0.02 and after < 0.5 * before, (before, after)
    assert bool(r1.modified.any())


def test_judge_needs_length_space_modification():
    """A judge without modification (or with the joint-space search) is a config error."""
    from dan_jax.loop import LoopConfig

    with pytest.raises(ValueError, match="judge"):
        LoopConfig(judge=judge.dan())
    with pytest.raises(ValueError, match="judge"):
        LoopConfig(modify=True, modify_space="joint", judge=judge.dan())


@pytest.fixture(scope="module")
def rows_case():
    """Four toy arms pressing the wall, a 2m-input DAN, and the look-ahead rows of 30 x 10 steps."""
    from dan_jax import CommandParams

    models = tp.models(jax.random.key(1), 4)
    models["limit"] = jnp.tile(jnp.array([0.45, 1.3]), (4, 1))
    v = network.with_tension(network.init(jax.random.key(0), tp.M))
    params = LoopParams(commands=CommandParams(period=0.4), modify=ModifyParams(method="approach", n_iter=6, n_relax=2))
    keys = jax.random.split(jax.random.key(5), 4)
    state = jax.vmap(lambda k, m: loop.init(k, tp.PLANT, GEO, v, m, params))(keys, models)
    stride, horizon = 10, 4
    rollout = judge.lookahead_rows(tp.PLANT, GEO, horizon=horizon, stride=stride, n_walk=2)
    fn = loop.Batched(rollout)
    end, rows = fn(state, models, params, 30 * stride)
    return models, params, state, stride, horizon, end, rows


def test_lookahead_rows_leave_the_motion_the_plain_loops(rows_case):
    """Asking the look-ahead at every stride-th step does not change the motion: the end state is the plain loop's."""
    from dan_jax.loop import LoopConfig

    models, params, state, stride, _, end, _ = rows_case
    config = LoopConfig(learn=False, record_vectors=True, dan_input="length+tension")
    plain = jax.jit(jax.vmap(loop.make_rollout(tp.PLANT, GEO, config), in_axes=(0, 0, None, None)), static_argnums=3)
    tp.assert_trees_equal(plain(state, models, params, 30 * stride)[0], end)


def test_lookahead_rows_are_the_judges_answers_on_modifications_candidates(rows_case):
    """Each row holds l_ref, the command sent, 2 walk points and the lengthened copies, labelled as lookahead would."""
    from dan_jax.loop import LoopConfig

    models, params, state, stride, horizon, _, rows = rows_case
    assert rows["l"].shape == (4, 30, 2 + 2 + 2, tp.M) and rows["p"].shape == (4, 30, 6)
    config = LoopConfig(learn=False, record_vectors=True, dan_input="length+tension")
    pre = jax.jit(jax.vmap(loop.make_rollout(tp.PLANT, GEO, config), in_axes=(0, 0, None, None)), static_argnums=3)
    _, rec = pre(state, models, params, stride)  # the labelled step is the stride-th: its state is after stride - 1
    s_before = pre(state, models, params, stride - 1)[0]
    l_ref = rec.vectors["l_ref"][:, -1]
    np.testing.assert_allclose(rows["l"][:, 0, 0], l_ref, rtol=1e-6)
    np.testing.assert_allclose(rows["l"][:, 0, 1], s_before.l_sent, rtol=1e-6)
    np.testing.assert_allclose(rows["l"][:, 0, -1], s_before.l_sent + params.modify.relax, rtol=1e-6)
    np.testing.assert_array_equal(rows["f"][:, 0], s_before.f_last)
    look = judge.lookahead(tp.PLANT, horizon)
    for a in range(4):
        sa, ma = jax.tree.map(lambda x: x[a], (s_before, models))
        p = jax.vmap(look(sa, ma, params, sa.key))(rows["l"][a, 0])
        np.testing.assert_array_equal(np.asarray(p), np.asarray(rows["p"][a, 0]))
    assert float(np.asarray(rows["p"]).max()) == 1.0 and float(np.asarray(rows["p"]).min()) == 0.0  # both answers
    assert bool(np.asarray(rows["ok"]).all())


def test_lookahead_rows_refuse_a_bad_stride():
    """A stride or walk count that is not a non-negative int is refused when the rollout is made."""
    with pytest.raises(ValueError, match="stride"):
        judge.lookahead_rows(tp.PLANT, GEO, stride=0)
    with pytest.raises(ValueError, match="n_walk"):
        judge.lookahead_rows(tp.PLANT, GEO, n_walk=-1)
    with pytest.raises(ValueError, match="dan_input"):
        judge.lookahead_rows(tp.PLANT, GEO, dan_input="length")


def test_lookahead_rows_with_the_wire_carry_the_wire_length_before_each_step():
    """dan_input='length+tension+wire': each row also holds the wire length the state measured before its step."""
    models = tp.models(jax.random.key(1), 2)
    v = network.with_wire(network.with_tension(network.init(jax.random.key(0), tp.M)))
    params = LoopParams(modify=ModifyParams(method="approach", n_iter=6, n_relax=2))
    state = jax.vmap(lambda k, m: loop.init(k, tp.PLANT, GEO, v, m, params))(
        jax.random.split(jax.random.key(5), 2), models
    )
    rollout = judge.lookahead_rows(tp.PLANT, GEO, horizon=2, stride=5, dan_input="length+tension+wire")
    _, rows = loop.Batched(rollout)(state, models, params, 10)
    config = LoopConfig(learn=False, dan_input="length+tension+wire")
    pre = jax.jit(jax.vmap(loop.make_rollout(tp.PLANT, GEO, config), in_axes=(0, 0, None, None)), static_argnums=3)
    np.testing.assert_array_equal(rows["w"][:, 0], pre(state, models, params, 4)[0].w_last)
    assert rows["w"].shape == (2, 2, tp.M)
