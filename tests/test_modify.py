"""Muscle-length modification (paper Sec. III-E): steer around a half-space of danger."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import ModifyParams, modify, network, stack

A = jnp.array([1.0, 1.0, 0.0]) / jnp.sqrt(2.0)  # danger grows along A
B = 20.0  # [mm] boundary A.l = B
W = 2.0  # [mm] width of the transition


def h(l):
    """Toy DAN: danger is the half-space A.l > B."""
    return jax.nn.sigmoid((A @ l - B) / W)


@pytest.fixture(scope="module")
def solve():
    return jax.jit(chex.assert_max_traces(lambda r, c, p: modify.modify(h, r, c, p), n=1))


L_CUR = jnp.array([-20.0, -20.0, 5.0])  # safe, A.l = -28
L_REF = jnp.array([30.0, 30.0, 5.0])  # dangerous, A.l = 42


def test_moves_toward_target_and_stops_before_danger(solve):
    """l_safe leaves l_current toward l_ref and stops short of the boundary."""
    l_safe, info = solve(L_REF, L_CUR, ModifyParams())
    assert bool(info.modified)
    assert float(jnp.linalg.norm(L_REF - l_safe)) < float(jnp.linalg.norm(L_REF - L_CUR)) - 5.0
    assert float(A @ l_safe) < B and float(info.p_safe) < 0.1


def test_safe_command_unchanged(solve):
    """A command predicted safe is returned exactly."""
    l_ref = jnp.array([3.0, 2.0, 1.0])
    l_safe, info = solve(l_ref, L_CUR, ModifyParams())
    assert not bool(info.modified)
    np.testing.assert_array_equal(l_safe, l_ref)


def test_reaches_nearby_safe_target_when_forced():
    """With threshold 0 the search runs anyway and converges onto a far-from-danger l_ref."""
    l_ref = jnp.array([-20.0, -25.0, 1.0])
    l_safe, info = modify.modify(h, l_ref, l_ref + jnp.array([4.0, 0.0, 0.0]), ModifyParams(p_threshold=0.0))
    assert bool(info.modified)
    assert float(jnp.linalg.norm(l_safe - l_ref)) < 0.6  # one step of at most 1 mm overshoots by < 1 mm


def test_loss_never_increases(solve):
    """The returned command has a loss no larger than the start's."""
    l_safe, info = solve(L_REF, L_CUR + jnp.array([12.0, 12.0, 0.0]), ModifyParams())
    start_loss = modify.loss(h, L_CUR + jnp.array([12.0, 12.0, 0.0]), L_REF, ModifyParams())
    assert float(info.loss) <= float(start_loss) + 1e-7


@pytest.mark.parametrize("bad", ["ref", "cur", "both"])
def test_never_nan(solve, bad):
    """Non-finite inputs never produce a non-finite command."""
    ref = L_REF.at[0].set(jnp.nan) if bad in ("ref", "both") else L_REF
    cur = L_CUR.at[1].set(jnp.inf) if bad in ("cur", "both") else L_CUR
    l_safe, info = solve(ref, cur, ModifyParams())
    if bad == "both":  # nothing finite to send: flagged, so the caller can hold the last command
        assert not bool(info.finite)
    else:
        assert bool(jnp.all(jnp.isfinite(l_safe))) and bool(info.finite)


def test_nan_danger_function_is_contained():
    """A network that outputs NaN leaves the command finite."""
    l_safe, _ = modify.modify(lambda l: jnp.nan * jnp.sum(l), L_REF, L_CUR, ModifyParams())
    assert bool(jnp.all(jnp.isfinite(l_safe)))


def test_sweep_equals_separate_runs():
    """vmap over stacked ModifyParams equals separate runs."""
    configs = [ModifyParams(), ModifyParams(c_loss=0.05, gamma_max=0.05)]
    fn = lambda p: modify.modify(h, L_REF, L_CUR, p)[0]  # noqa: E731
    swept = jax.jit(jax.vmap(fn))(stack(configs))
    for i, c in enumerate(configs):
        # float32 fusion differs between the batched and single programs: agree to 10 um.
        np.testing.assert_allclose(swept[i], jax.jit(fn)(c), atol=1e-2)


def test_works_with_a_real_dan():
    """The search runs through a Flax DAN closure and stays finite."""
    v = network.init(jax.random.key(0), 3)
    l_safe, info = modify.modify(lambda l: network.predict(v, l), L_REF, L_CUR, ModifyParams(p_threshold=0.0))
    assert l_safe.shape == (3,) and bool(jnp.all(jnp.isfinite(l_safe)))
    assert float(info.loss) <= float(modify.loss(lambda l: network.predict(v, l), L_CUR, L_REF, ModifyParams())) + 1e-7


def test_bad_inputs_raise():
    """Mismatched shapes and bad params are refused eagerly."""
    with pytest.raises(ValueError, match="l_ref"):
        modify.modify(h, jnp.zeros(3), jnp.zeros(4))
    with pytest.raises(ValueError, match="gamma_max"):
        ModifyParams(gamma_max=0.0)
    with pytest.raises(ValueError, match="n_batch"):
        ModifyParams(n_batch=0)


def _fixed_iterations(h_, l_ref, l_start, p):
    """Reference: all n_iter iterations, no early exit (the paper's loop, written as a scan)."""
    gammas = p.gamma_max * jnp.arange(1, p.n_batch + 1) / p.n_batch
    vg = jax.value_and_grad(lambda x: modify.loss(h_, x, l_ref, p))

    def body(l, _):
        L0, g = vg(l)
        moves = -gammas[:, None] * g[None, :] * p.length_unit**2
        norms = jnp.linalg.norm(moves, axis=-1, keepdims=True)
        cands = l[None, :] + moves * jnp.minimum(1.0, p.max_step / jnp.maximum(norms, 1e-12))
        Ls = jax.vmap(lambda c: modify.loss(h_, c, l_ref, p))(cands)
        return jnp.where(Ls.min() < L0, cands[jnp.argmin(Ls)], l), None

    return jax.lax.scan(body, l_start, None, length=p.n_iter)[0]


def test_early_exit_equals_all_iterations():
    """Stopping at the first non-improving iteration returns what all n_iter iterations return."""
    for start in (L_CUR, L_CUR + jnp.array([30.0, 25.0, 0.0]), jnp.array([10.0, 12.0, -3.0])):
        p = ModifyParams()
        got = modify.line_search(h, L_REF, start, p)
        np.testing.assert_allclose(got, _fixed_iterations(h, L_REF, start, p), atol=1e-5)


def test_batched_search_skips_unflagged_arms():
    """Under vmap, an unflagged arm returns l_ref exactly while a flagged neighbour is modified."""
    refs = jnp.stack([jnp.array([3.0, 2.0, 1.0]), L_REF])
    curs = jnp.stack([L_CUR, L_CUR])
    out, info = jax.vmap(lambda r, c: modify.modify(h, r, c, ModifyParams()))(refs, curs)
    np.testing.assert_array_equal(out[0], refs[0])
    assert not bool(info.modified[0]) and bool(info.modified[1])
    assert float(A @ out[1]) < B


# Joint-space modification [ours]: a linear toy "geometric model" l = G theta + l0.
G = jnp.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]) * 30.0  # [mm/rad]
L0 = jnp.array([0.0, 0.0, 5.0])  # [mm]
LIM = jnp.array([-2.0, -2.0]), jnp.array([2.0, 2.0])  # [rad]


def g_toy(theta, f):
    return G @ theta + L0 + 0.0 * jnp.sum(f)


def test_joint_modification_stays_on_manifold():
    """modify_joint sends g(theta, f) for some theta within limits, with lower predicted danger."""
    theta_ref = jnp.array([1.0, 0.6])  # A.l = 30 * 1.6 / sqrt(2) = 34 > B: dangerous
    l_ref = g_toy(theta_ref, jnp.zeros(3))
    out, info = modify.modify_joint(h, g_toy, l_ref, theta_ref, jnp.zeros(3), *LIM, ModifyParams())
    assert bool(info.modified) and float(info.p_safe) < float(info.p_ref)
    theta_out, *_ = jnp.linalg.lstsq(G, out - L0)
    np.testing.assert_allclose(g_toy(theta_out, jnp.zeros(3)), out, atol=1e-3)
    assert bool(jnp.all((theta_out >= LIM[0] - 1e-5) & (theta_out <= LIM[1] + 1e-5)))


def test_joint_modification_leaves_safe_command():
    """A posture predicted safe is sent exactly as l_ref."""
    theta_ref = jnp.array([-0.5, 0.1])
    l_ref = g_toy(theta_ref, jnp.zeros(3))
    out, info = modify.modify_joint(h, g_toy, l_ref, theta_ref, jnp.zeros(3), *LIM, ModifyParams())
    assert not bool(info.modified)
    np.testing.assert_array_equal(out, l_ref)


def test_joint_modification_nan_posture_sends_reference():
    """A non-finite posture never becomes a non-finite command."""
    l_ref = g_toy(jnp.array([1.0, 0.6]), jnp.zeros(3))
    out, info = modify.modify_joint(h, g_toy, l_ref, jnp.array([jnp.nan, 0.6]), jnp.zeros(3), *LIM, ModifyParams())
    assert bool(jnp.all(jnp.isfinite(out))) and not bool(info.modified)


def test_approach_stops_before_predicted_danger():
    """method='approach' stops at the last of its n_iter grid points toward l_ref that is predicted safe."""
    l_safe, info = modify.modify(h, L_REF, L_CUR, ModifyParams(method="approach"))
    assert bool(info.modified) and float(info.p_safe) <= 0.1
    # A.l runs from -28 to 42 along the segment; p <= 0.1 needs A.l <= B - W ln 9 = 15.6,
    # so of the points k/30 the last safe one is k = 18.
    np.testing.assert_allclose(l_safe, L_CUR + 18 / 30 * (L_REF - L_CUR), atol=1e-4)


@pytest.mark.parametrize("slew", [jnp.inf, 2.0])
def test_fused_approach_equals_the_sequential_one(slew):
    """fused=True (l_ref and the walk in one batched call) returns the same command and info
    (to float32 rounding: the walk's points are computed outside a cond instead of inside)."""
    p = ModifyParams(method="approach", slew=slew)
    cases = [(L_REF, L_CUR), (jnp.array([3.0, 2.0, 1.0]), L_CUR), (L_REF, L_REF), (L_REF, jnp.full(3, jnp.nan))]
    for r, c in cases:
        a, b = modify.modify(h, r, c, p), modify.modify(h, r, c, p, fused=True)
        chex.assert_trees_all_close(a, b, atol=1e-5, rtol=1e-6)
        assert bool(a[1].modified) == bool(b[1].modified)


def test_hold_resends_current_command():
    """method='hold' sends l_current again while l_ref is flagged, and l_ref when it is not."""
    p = ModifyParams(method="hold")
    l_safe, _ = modify.modify(h, L_REF, L_CUR, p)
    np.testing.assert_array_equal(l_safe, L_CUR)
    safe_ref = jnp.array([3.0, 2.0, 1.0])
    np.testing.assert_array_equal(modify.modify(h, safe_ref, L_CUR, p)[0], safe_ref)


def test_slew_bounds_the_move_every_step():
    """slew caps ||l_sent - l_current|| also when the command is not flagged (no snap-back)."""
    p = ModifyParams(slew=2.0)
    safe_ref = jnp.array([3.0, 2.0, 1.0])  # unflagged but 30 mm away from L_CUR
    out, info = modify.modify(h, safe_ref, L_CUR, p)
    assert not bool(info.modified)
    np.testing.assert_allclose(float(jnp.linalg.norm(out - L_CUR)), 2.0, rtol=1e-5)
    near = L_CUR + jnp.array([0.5, 0.0, 0.0])  # within the limit: exact
    np.testing.assert_array_equal(modify.modify(h, near, L_CUR, p)[0], near)


def test_leash_keeps_the_command_near_l_ref():
    """leash caps ||l_sent - l_ref|| however far the search went; within it the command is the search's."""
    free, _ = modify.modify(h, L_REF, L_CUR, ModifyParams(method="hold"))
    far = float(jnp.linalg.norm(free - L_REF))
    out, info = modify.modify(h, L_REF, L_CUR, ModifyParams(method="hold", leash=far / 3))
    assert bool(info.modified)
    np.testing.assert_allclose(float(jnp.linalg.norm(out - L_REF)), far / 3, rtol=1e-5)
    np.testing.assert_array_equal(modify.modify(h, L_REF, L_CUR, ModifyParams(method="hold", leash=2 * far))[0], free)


def test_bad_method_refused():
    """An unknown method or a non-positive slew or leash is refused at construction."""
    with pytest.raises(ValueError, match="method"):
        ModifyParams(method="teleport")
    with pytest.raises(ValueError, match="slew"):
        ModifyParams(slew=0.0)
    with pytest.raises(ValueError, match="leash"):
        ModifyParams(leash=-1.0)


def test_normalized_candidates_span_the_trust_region():
    """descend(normalized=True) tries k/n_batch of max_step, where every gamma_k move clips to it."""
    objective = lambda x: (x[0] + 0.45) ** 2  # noqa: E731  (minimum 0.45 below the start)
    p = ModifyParams(gamma_max=100.0, max_step=2.0)
    x0 = jnp.zeros(1)
    clipped = modify.descend(objective, x0, 1.0, p.max_step, p)
    spanned = modify.descend(objective, x0, 1.0, p.max_step, p, normalized=True)
    assert float(clipped[0]) == 0.0  # all ten moves are the same 2-unit step, each worse: stays
    np.testing.assert_allclose(float(spanned[0]), -0.4, atol=1e-6)  # the best of -0.2, -0.4, ..., -2


def _tension_judge(limit):
    """Flags a command whose shortest muscle is below ``limit`` [mm] (short = taut)."""
    return lambda l: (jnp.min(l) < limit).astype(jnp.float32)


def test_relax_lengthens_a_flagged_current_command():
    """n_relax > 0: a flagged start with no safe walk sends the least-lengthened safe copy of it."""
    judge_ = _tension_judge(10.7)
    start, ref = jnp.full(3, 10.0), jnp.full(3, 9.0)  # both flagged, so is the whole walk
    p = ModifyParams(method="approach", relax=2.0, n_relax=4)
    out, info = modify.modify(judge_, ref, start, p)
    np.testing.assert_allclose(out, start + 1.0)  # 0.5 mm is still flagged, 1.0 mm is the first safe
    assert bool(info.modified) and float(info.p_safe) == 0.0
    plain, _ = modify.modify(judge_, ref, start, p.replace(n_relax=0))
    np.testing.assert_array_equal(plain, start)  # without it: the least-danger walk point, the start


def test_relax_leaves_the_walk_alone_when_the_start_is_safe():
    """With a safe start the relaxed candidates change nothing (the walk's safe prefix is sent)."""
    p = ModifyParams(method="approach")
    for r, c in [(L_REF, L_CUR), (jnp.array([3.0, 2.0, 1.0]), L_CUR)]:
        a = modify.modify(h, r, c, p)[0]
        b = modify.modify(h, r, c, p.replace(n_relax=5, relax=3.0))[0]
        np.testing.assert_allclose(a, b, atol=1e-6)


@pytest.mark.parametrize("fused", [False, True])
def test_relax_none_safe_sends_least_predicted_danger(fused):
    """If no candidate is safe, the one of least predicted danger is sent, a relaxed one included."""
    judge_ = lambda l: jax.nn.sigmoid(20.0 - jnp.min(l))  # noqa: E731 (danger falls as muscles lengthen)
    start = jnp.full(3, 10.0)
    p = ModifyParams(method="approach", relax=3.0, n_relax=3, p_threshold=1e-9)
    out, _ = modify.modify(judge_, jnp.full(3, 9.0), start, p, fused=fused)
    np.testing.assert_allclose(out, start + 3.0, rtol=1e-6)


def test_relax_needs_approach_and_a_count():
    """n_relax is refused outside method='approach', and negative counts or lengths eagerly."""
    with pytest.raises(ValueError, match="n_relax"):
        ModifyParams(method="hold", n_relax=2)
    with pytest.raises(ValueError, match="n_relax"):
        ModifyParams(method="approach", n_relax=-1)
    with pytest.raises(ValueError, match="relax"):
        ModifyParams(method="approach", n_relax=2, relax=-1.0)
