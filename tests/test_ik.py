"""Prioritized IK (dan_jax.ik) on an analytic 5-DOF spatial chain, CPU, float32.

Each jitted program is compiled once per module (module-scoped fixtures, fixed
batch sizes), so the module runs in well under a minute.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import ik
from dan_jax.plant import GeometricModel

# Tests compile several nested-loop programs; cheaper XLA codegen halves that time
# and changes nothing the tests check.
_jit = functools.partial(
    jax.jit, compiler_options={"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
)

N_JOINTS, N_MUSCLES, B = 5, 10, 16
LOWER = jnp.array([-1.5, -0.5, -1.5, 0.0, -1.5])
UPPER = jnp.array([1.5, 2.0, 1.5, 2.3, 1.5])
REACH = 0.3 + 0.25 + 0.05  # [m] upper arm + forearm + hand
PARAMS = ik.IKParams()
THETA0 = jnp.array([0.1, 0.3, 0.0, 0.5, 0.0])


def _rot(axis: int, q, v):
    """Rotate the vector v by q [rad] about coordinate axis 0 (x), 1 (y) or 2 (z)."""
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    c, s = jnp.cos(q), jnp.sin(q)
    out = [v[0], v[1], v[2]]
    out[i], out[j] = c * v[i] - s * v[j], s * v[i] + c * v[j]
    return jnp.stack(out)


def fk(q):
    """Shoulder yaw/pitch, upper arm 0.3 m, roll, elbow, forearm 0.25 m, roll, hand 0.05 m.

    Hanging arm, theta [rad] -> x [m]; written inside-out on vectors (a tiny program).
    """
    v = _rot(2, q[4], jnp.array([0.0, 0.0, -0.05])) + jnp.array([0.0, 0.0, -0.25])
    v = _rot(0, q[2], _rot(1, q[3], v)) + jnp.array([0.0, 0.0, -0.3])
    return _rot(2, q[0], _rot(1, q[1], v))


# Toy joint -> muscle mapping: l = 250 mm + moment arms [mm/rad] @ theta.
MOMENT = jnp.asarray(np.random.default_rng(1).uniform(-20.0, 20.0, (N_MUSCLES, N_JOINTS)), jnp.float32)
F_TARGET = jnp.full(N_MUSCLES, 10.0)


def muscle_length(theta, f_target):
    return 250.0 + MOMENT @ theta - 0.01 * f_target


GEO = GeometricModel(LOWER, UPPER, muscle_length, N_MUSCLES, N_JOINTS, fk)


def reachable_targets(seed: int, batch: int = B):
    q = np.random.default_rng(seed).uniform(np.asarray(LOWER) * 0.8, np.asarray(UPPER) * 0.8, (batch, N_JOINTS))
    return jax.vmap(fk)(jnp.asarray(q, jnp.float32))


# --------------------------------------------------------------------- compiled once


@pytest.fixture(scope="module")
def solve_batch():
    """solve() vmapped over (theta0, x_ref, avoid, avoid_mask); limits shared (traced)."""

    def one(q0, x, lo, hi, avoid, mask):
        return ik.solve(q0, x, fk, lo, hi, avoid, mask, PARAMS)

    return _jit(jax.vmap(one, in_axes=(0, 0, None, None, 0, 0)))


@pytest.fixture(scope="module")
def plain(solve_batch):
    """First solutions (no avoidance posture) for B reachable targets."""
    x = reachable_targets(0)
    avoid = jnp.zeros((B, PARAMS.max_tries, N_JOINTS))
    mask = jnp.zeros((B, PARAMS.max_tries), bool)
    theta, info = solve_batch(jnp.tile(THETA0, (B, 1)), x, LOWER, UPPER, avoid, mask)
    return x, theta, info


@pytest.fixture(scope="module")
def avoided(solve_batch, plain):
    """Re-solves with each first solution stored as the avoidance posture."""
    x, theta1, _ = plain
    avoid = jnp.zeros((B, PARAMS.max_tries, N_JOINTS)).at[:, 0].set(theta1)
    mask = jnp.zeros((B, PARAMS.max_tries), bool).at[:, 0].set(True)
    theta, info = solve_batch(jnp.tile(THETA0, (B, 1)), x, LOWER, UPPER, avoid, mask)
    return theta, info, avoid


def _ball_danger(l_center, radius=4.0):
    """p = sigmoid of (radius - |l - l_center|) [mm]: dangerous near one posture."""
    return lambda l: jax.nn.sigmoid((radius - jnp.linalg.norm(l - l_center)) * 2.0)


@pytest.fixture(scope="module")
def dan_loop(plain):
    """solve_avoiding vmapped over targets; each target's first solution is dangerous."""
    x, theta1, _ = plain
    centers = jax.vmap(muscle_length, in_axes=(0, None))(theta1, F_TARGET)

    def one(x, c):
        return ik.solve_avoiding(THETA0, x, GEO, _ball_danger(c), F_TARGET, PARAMS)

    theta, info = _jit(jax.vmap(one))(x, centers)
    return theta, info, centers


def _halfspace_danger():
    """p = sigmoid((c . l - b) / s): a half-space in l that is ``w . theta > -0.2 rad``."""
    w = jnp.array([0.0, 0.0, 1.0, 0.0, 1.0]) / jnp.sqrt(2.0)  # shoulder roll + forearm roll
    c = MOMENT @ jnp.linalg.solve(MOMENT.T @ MOMENT, w)  # c . (M theta) = w . theta
    l_zero = muscle_length(jnp.zeros(N_JOINTS), F_TARGET)
    return lambda l: jax.nn.sigmoid((jnp.dot(c, l - l_zero) + 0.2) / 0.1)


# ------------------------------------------------------------------------------ tests


def _range_task(A, lower, upper, mask):
    return ik.LinearTask(
        jnp.asarray(A, jnp.float32),
        jnp.asarray(lower, jnp.float32),
        jnp.asarray(upper, jnp.float32),
        jnp.asarray(mask, bool),
        "range",
    )


@pytest.fixture(scope="module")
def hierarchy2():
    """solve_hierarchy for two 'range' levels (3 and 4 rows, 6 variables), box +-1."""
    return _jit(lambda t1, t2: ik.solve_hierarchy([t1, t2], jnp.full(6, -1.0), jnp.full(6, 1.0)))


def test_lower_level_never_degrades_higher_linear(hierarchy2):
    """solve_hierarchy: a conflicting level 2 leaves level 1's (least-squares) residual unchanged."""
    rng = np.random.default_rng(3)
    A1, b1 = rng.normal(size=(3, 6)), rng.normal(size=3) * 5.0  # not reachable inside the box
    A2 = rng.normal(size=(4, 6))
    t1 = _range_task(A1, b1, b1, np.ones(3))  # equalities
    on = _range_task(A2, np.full(4, 3.0), np.full(4, np.inf), np.ones(4))  # A2 dx >= 3
    off = on.replace(mask=jnp.zeros(4, bool))
    dx1, _ = hierarchy2(t1, off)
    dx12, info = hierarchy2(t1, on)
    r1 = np.linalg.norm(A1 @ np.asarray(dx1) - b1)
    r12 = np.linalg.norm(A1 @ np.asarray(dx12) - b1)
    assert r12 <= r1 + 1e-4
    assert float(jnp.max(jnp.abs(info.residuals[1]))) > 0.1  # level 2 really conflicted
    assert not np.allclose(dx1, dx12, atol=1e-3)  # and it did move within level 1's optima


def test_inequality_at_level_one_caps_equality_at_level_two(hierarchy2):
    """Mixed levels: an inequality at level 1 caps a level-2 equality that asks for more."""
    A1 = np.zeros((3, 6))
    A1[0, 0] = 1.0  # x0 <= 0.3
    t1 = _range_task(A1, np.full(3, -np.inf), np.array([0.3, 1.0, 1.0]), [True, False, False])
    A2 = np.zeros((4, 6))
    A2[0, 0] = A2[1, 1] = 1.0  # x0 = 0.8, x1 = 0.8
    b2 = np.array([0.8, 0.8, 0.0, 0.0])
    t2 = _range_task(A2, b2, b2, [True, True, False, False])
    dx, info = hierarchy2(t1, t2)
    assert float(dx[0]) <= 0.3 + 1e-5
    np.testing.assert_allclose(dx[1], 0.8, atol=1e-3)
    np.testing.assert_allclose(info.residuals[1][0], 0.3 - 0.8, atol=1e-3)  # level 2's reported violation


def test_strict_priority_keeps_reachable_target(plain, avoided):
    """Level 2 (avoidance) never moves the end effector off a reachable target beyond tolerance."""
    _, _, info1 = plain
    _, info2, _ = avoided
    reached = np.asarray(info1.ee_error) <= PARAMS.tolerance
    assert reached.mean() >= 0.9
    assert np.all(np.asarray(info2.ee_error)[reached] <= PARAMS.tolerance)


def test_avoidance_inequality_holds_when_feasible(avoided):
    """Re-solved postures keep |theta - theta_avoid| >= d (up to avoid_tol) when converged."""
    theta, info, avoid = avoided
    ok = np.asarray(info.status) == ik.Status.CONVERGED
    assert ok.mean() >= 0.9
    dist = np.linalg.norm(np.asarray(theta) - np.asarray(avoid[:, 0]), axis=-1)
    assert np.all(dist[ok] >= PARAMS.d - PARAMS.avoid_tol)


def test_infeasible_target_returns_best_level1(solve_batch):
    """Out-of-reach targets: least-squares posture, LEVEL1_INFEASIBLE status, no NaN."""
    direction = jnp.asarray(np.random.default_rng(4).normal(size=(B, 3)), jnp.float32)
    direction = direction.at[:, 2].set(-jnp.abs(direction[:, 2]))  # below the shoulder: inside the limits
    direction = direction / jnp.linalg.norm(direction, axis=-1, keepdims=True)
    x = 1.5 * direction  # 1.5 m away, reach is 0.6 m
    avoid = jnp.tile(THETA0, (B, PARAMS.max_tries, 1))
    mask = jnp.zeros((B, PARAMS.max_tries), bool).at[:, 0].set(True)  # also a (degenerate) avoid posture
    theta, info = solve_batch(jnp.tile(THETA0, (B, 1)), x, LOWER, UPPER, avoid, mask)
    assert np.all(np.isfinite(np.asarray(theta)))
    assert np.all(np.asarray(info.status) == ik.Status.LEVEL1_INFEASIBLE)
    # The best a 0.6 m arm can do is point at the target: error 1.5 - 0.6 m.
    best = np.asarray(info.ee_error)
    assert np.median(best) <= 1.5 - REACH + 1e-3
    assert np.all(best < np.linalg.norm(np.asarray(x) - np.asarray(fk(THETA0)), axis=-1))


def test_vmap_over_targets_equals_one_by_one(solve_batch, plain):
    """The vmapped solve gives the same postures as solving each target alone."""
    x, theta_b, info_b = plain
    avoid = jnp.zeros((PARAMS.max_tries, N_JOINTS))
    mask = jnp.zeros(PARAMS.max_tries, bool)
    one = _jit(lambda x: ik.solve(THETA0, x, fk, LOWER, UPPER, avoid, mask, PARAMS))
    for i in range(3):
        theta_i, info_i = one(x[i])
        # Same answer: same status and end-effector error; the posture agrees up to
        # float32 path noise along the null space, which no task pins down.
        assert int(info_i.status) == int(info_b.status[i])
        np.testing.assert_allclose(info_i.ee_error, info_b.ee_error[i], atol=1e-5)
        np.testing.assert_allclose(theta_i, theta_b[i], atol=1e-2)


def test_joint_limits_never_violated(solve_batch):
    """With tight limits, starts outside them and avoidance pushing outward, theta stays inside."""
    lo = jnp.array([-0.3, 0.0, -0.2, 0.2, -0.1])
    hi = jnp.array([0.3, 0.5, 0.2, 0.9, 0.1])
    rng = np.random.default_rng(5)
    q0 = jnp.asarray(rng.uniform(-3.0, 3.0, (B, N_JOINTS)), jnp.float32)
    x = reachable_targets(6)
    avoid = jnp.asarray(rng.uniform(np.asarray(lo), np.asarray(hi), (B, PARAMS.max_tries, N_JOINTS)), jnp.float32)
    mask = jnp.ones((B, PARAMS.max_tries), bool)
    theta, _ = solve_batch(q0, x, lo, hi, avoid, mask)
    theta = np.asarray(theta)
    assert np.all(np.isfinite(theta))
    assert np.all(theta >= np.asarray(lo)) and np.all(theta <= np.asarray(hi))


def test_dan_loop_turns_dangerous_into_safe(dan_loop):
    """solve_avoiding: a dangerous first solution is re-solved into a safe one, re-solves reported."""
    theta, info, _ = dan_loop
    p_first = np.asarray(info.p_history[:, 0])
    assert np.all(p_first > PARAMS.p_threshold)  # every first solution was dangerous
    safe = np.asarray(info.status) == ik.AvoidStatus.SAFE
    assert safe.mean() >= 0.9
    assert np.all(np.asarray(info.n_resolves)[safe] >= 1)
    assert np.all(np.asarray(info.p_pred)[safe] <= PARAMS.p_threshold)
    assert np.all(np.asarray(info.ee_error)[safe] <= PARAMS.tolerance)
    # The returned posture is the recorded one and its p is what the danger says.
    np.testing.assert_allclose(theta, info.thetas[np.arange(B), info.chosen])


@pytest.fixture(scope="module")
def known_loop(plain):
    """solve_avoiding with max_tries=1, a DAN that never warns, and each first solution
    given as a known-dangerous posture on even targets only; a NaN row on every target."""
    x, theta1, _ = plain
    params = PARAMS.replace(max_tries=1)
    known = jnp.stack([theta1, jnp.full_like(theta1, jnp.nan)], axis=1)  # (B, 2, n)
    mask = jnp.stack([jnp.arange(B) % 2 == 0, jnp.ones(B, bool)], axis=1)
    never = lambda l: jnp.zeros(())  # noqa: E731

    def one(x, k, m):
        return ik.solve_avoiding(THETA0, x, GEO, never, F_TARGET, params, known_avoid=k, known_mask=m)

    theta, info = _jit(jax.vmap(one))(x, known, mask)
    return theta, info, np.asarray(mask[:, 0])


def test_known_dangerous_postures_are_avoided(plain, known_loop):
    """known_avoid keeps the posture d away from executed-dangerous ones, target kept, NaN rows ignored."""
    _, theta1, _ = plain
    theta, info, stored = known_loop
    theta, theta1 = np.asarray(theta), np.asarray(theta1)
    assert np.all(np.isfinite(theta))
    dist = np.linalg.norm(theta - theta1, axis=-1)
    assert np.all(dist[stored] >= PARAMS.d - PARAMS.avoid_tol)
    # Unstored rows push nothing: the plain solve up to the QP's redundancy drift (<< d).
    assert np.all(dist[~stored] < 0.25 * PARAMS.d)
    assert np.all(np.asarray(info.ee_error) <= PARAMS.tolerance)
    assert np.all(np.asarray(info.n_solves) == 1)


def test_known_avoid_bad_shape_raises():
    """known_avoid of the wrong width, or known_mask alone, fails eagerly."""
    x = reachable_targets(0, 1)[0]
    never = lambda l: jnp.zeros(())  # noqa: E731
    with pytest.raises(ValueError, match="known_avoid"):
        ik.solve_avoiding(THETA0, x, GEO, never, F_TARGET, PARAMS, known_avoid=jnp.zeros((2, 3)))
    with pytest.raises(ValueError, match="known_mask"):
        ik.solve_avoiding(THETA0, x, GEO, never, F_TARGET, PARAMS, known_mask=jnp.ones(2, bool))
    with pytest.raises(ValueError, match="known_mask"):
        ik.solve_avoiding(
            THETA0, x, GEO, never, F_TARGET, PARAMS, known_avoid=jnp.zeros((2, N_JOINTS)), known_mask=jnp.ones(3, bool)
        )


def test_gradient_variant_reduces_p(plain):
    """level2='gradient' descends the danger through theta -> l -> p without leaving the target."""
    x, theta1, _ = plain
    danger_l = _halfspace_danger()
    danger = lambda q: danger_l(muscle_length(q, F_TARGET))  # noqa: E731
    p1 = np.asarray(jax.vmap(danger)(theta1))
    params = PARAMS.replace(level2="gradient")
    no_avoid = (jnp.zeros((0, N_JOINTS)), jnp.zeros(0, bool))
    solve_g = _jit(jax.vmap(lambda x: ik.solve(THETA0, x, fk, LOWER, UPPER, *no_avoid, params, danger)))
    theta_g, info_g = solve_g(x)
    p_g = np.asarray(jax.vmap(danger)(theta_g))
    dangerous = p1 > PARAMS.p_threshold
    assert dangerous.sum() >= 3
    assert np.all(p_g[dangerous] < p1[dangerous])
    assert np.all(p_g[dangerous] <= PARAMS.p_threshold)
    assert np.all(np.asarray(info_g.ee_error) <= PARAMS.tolerance)


def test_bad_shapes_raise_value_error():
    """Wrong shapes fail eagerly with a ValueError naming the argument."""
    avoid, mask = jnp.zeros((2, N_JOINTS)), jnp.zeros(2, bool)
    with pytest.raises(ValueError, match="x_ref"):
        ik.solve(THETA0, jnp.zeros(2), fk, LOWER, UPPER, avoid, mask)
    with pytest.raises(ValueError, match="avoid_mask"):
        ik.solve(THETA0, jnp.zeros(3), fk, LOWER, UPPER, avoid, jnp.zeros(3, bool))
    with pytest.raises(ValueError, match="level2"):
        ik.IKParams(level2="nope")


# ------------------------------------------------------- level1="box" [ours]


def _fk2(q):
    """Planar 2-link arm (0.3 m, 0.25 m): theta [rad] -> hand (x, y) [m]; no null space."""
    a = jnp.cumsum(q)
    return jnp.array([0.3 * jnp.cos(a[0]) + 0.25 * jnp.cos(a[1]), 0.3 * jnp.sin(a[0]) + 0.25 * jnp.sin(a[1])])


LO2, HI2 = jnp.array([-2.5, 0.1]), jnp.array([2.5, 2.5])
BOX = ik.IKParams(level1="box", target_slack=0.03, d=0.05)


@pytest.fixture(scope="module")
def box_case():
    """An avoidance posture at the exact solution of a 2-link arm, solved exact and with a 3-cm box."""
    q0, x = jnp.array([0.3, 0.8]), _fk2(jnp.array([0.5, 1.2]))
    none = (jnp.zeros((1, 2)), jnp.zeros(1, bool))
    theta1, _ = _jit(lambda: ik.solve(q0, x, _fk2, LO2, HI2, *none))()
    avoid = (theta1[None, :], jnp.ones(1, bool))
    exact = _jit(lambda: ik.solve(q0, x, _fk2, LO2, HI2, *avoid, ik.IKParams(d=0.05)))()
    box = _jit(lambda: ik.solve(q0, x, _fk2, LO2, HI2, *avoid, BOX))()
    return x, theta1, exact, box


def test_exact_level1_leaves_no_room_without_null_space(box_case):
    """With 2 joints and a 2-D target, the exact hierarchy cannot move off the avoided posture."""
    _, _, (_, info), _ = box_case
    assert int(info.status) == ik.Status.LEVEL2_INFEASIBLE and float(info.ee_error) < 1e-3


def test_box_level1_frees_level2_within_the_slack(box_case):
    """level1='box' keeps d from the avoided posture and the hand within target_slack of x_ref."""
    x, theta1, _, (theta, info) = box_case
    assert int(info.status) == ik.Status.CONVERGED
    assert float(jnp.linalg.norm(theta - theta1)) >= BOX.d - BOX.avoid_tol
    assert float(info.ee_error) <= BOX.target_slack + BOX.tolerance
    assert float(jnp.linalg.norm(_fk2(theta) - x)) == pytest.approx(float(info.ee_error), abs=1e-5)
    assert bool(jnp.all((theta >= LO2) & (theta <= HI2)))


def test_box_without_avoidance_reaches_inside_the_box():
    """Without lower levels, the box is reached (0.7 rad away) and the status says so."""
    x = _fk2(jnp.array([0.9, 0.4]))
    theta, info = _jit(
        lambda: ik.solve(jnp.array([0.3, 1.5]), x, _fk2, LO2, HI2, jnp.zeros((0, 2)), jnp.zeros(0, bool), BOX)
    )()
    assert int(info.status) == ik.Status.CONVERGED and float(info.ee_error) <= BOX.target_slack + BOX.tolerance


def test_target_slack_needs_box_and_must_be_nonnegative():
    """A slack with exact reaching, or a negative / non-finite slack, is refused."""
    with pytest.raises(ValueError, match="level1='box'"):
        ik.IKParams(target_slack=0.01)
    for bad in (-0.01, float("nan")):
        with pytest.raises(ValueError, match="target_slack"):
            ik.IKParams(level1="box", target_slack=bad)
    with pytest.raises(ValueError, match="level1"):
        ik.IKParams(level1="ball")


# ------------------------------------------------------- retry_starts [ours]

LO2B, HI2B = jnp.array([-2.5, -2.5]), jnp.array([2.5, 2.5])  # both elbow branches allowed
M2 = jnp.array([[10.0, 0.0], [0.0, 10.0], [-10.0, 0.0], [0.0, -10.0]])  # [mm/rad]
GEO2 = GeometricModel(LO2B, HI2B, lambda q, f: 250.0 + M2 @ q - 0.01 * f, 4, 2, _fk2)
ELBOW_UP = lambda l: jax.nn.sigmoid(5.0 * (l[1] - 250.0))  # noqa: E731  p ~ 1 for elbow > 0 (l[1] = 250 + 10 q1)


@pytest.fixture(scope="module")
def retry_case():
    """solve_avoiding on a 2-link arm whose elbow-up solutions are dangerous, vmapped over
    retry_starts: theta0 again (the paper) / an elbow-down start."""
    q0, x = jnp.array([0.3, 0.8]), _fk2(jnp.array([0.5, 1.2]))
    params = ik.IKParams(max_tries=3, d=0.05)
    starts = jnp.stack([jnp.tile(q0, (2, 1)), jnp.tile(jnp.array([1.2, -0.8]), (2, 1))])  # (2 cases, K - 1, n)
    f = jnp.full(4, 10.0)
    run = _jit(jax.vmap(lambda r: ik.solve_avoiding(q0, x, GEO2, ELBOW_UP, f, params, retry_starts=r)))
    return x, params, run(starts)


def test_retry_start_reaches_the_safe_branch(retry_case):
    """An exact 2-D target with no null space: re-solving from theta0 stays dangerous, a retry start finds the safe branch."""
    x, params, (theta, info) = retry_case
    status, n_res = np.asarray(info.status), np.asarray(info.n_resolves)
    assert status[0] == ik.AvoidStatus.UNSAFE and n_res[0] == params.max_tries - 1
    assert status[1] == ik.AvoidStatus.SAFE and n_res[1] == 1
    assert float(theta[1, 1]) < 0.0  # elbow down
    assert float(jnp.linalg.norm(_fk2(theta[1]) - x)) <= params.tolerance


def test_retry_starts_bad_shape_raises():
    """retry_starts must be (max_tries - 1, n)."""
    x = _fk2(jnp.array([0.5, 1.2]))
    with pytest.raises(ValueError, match="retry_starts"):
        ik.solve_avoiding(
            jnp.zeros(2), x, GEO2, ELBOW_UP, jnp.full(4, 10.0), ik.IKParams(max_tries=3), retry_starts=jnp.zeros((3, 2))
        )


# ------------------------------------------------------- solve_multistart [ours]


@pytest.fixture(scope="module")
def multistart_case():
    """solve_multistart on the 2-link arm: starts on both elbow branches, the elbow-up one first."""
    x = _fk2(jnp.array([0.5, 1.2]))
    starts = jnp.array([[0.3, 0.8], [1.2, -0.8], [jnp.nan, 0.0]])  # up, down, poisoned
    f = jnp.full(4, 10.0)
    run = _jit(lambda s, x: ik.solve_multistart(s, x, GEO2, ELBOW_UP, f, ik.IKParams()))
    return x, run(starts, x), run(starts[:1], x)


def test_multistart_picks_the_reaching_posture_of_lowest_danger(multistart_case):
    """Of K parallel solves the safe branch is chosen; a poisoned start is replaced by the first."""
    x, (theta, info), _ = multistart_case
    assert int(info.status) == ik.AvoidStatus.SAFE and int(info.chosen) == 1
    assert float(theta[1]) < 0.0  # elbow down
    assert float(jnp.linalg.norm(_fk2(theta) - x)) <= ik.IKParams().tolerance
    assert int(info.n_reached) == 3 and bool(jnp.all(jnp.isfinite(info.thetas)))
    np.testing.assert_allclose(info.thetas[2], info.thetas[0])  # the NaN row ran from the first start
    assert float(info.p_all[0]) > 0.5 > float(info.p_all[1])


def test_multistart_order_ranks_rows_by_predicted_danger(multistart_case):
    """info.order starts with the chosen row and lists every row once, least dangerous first."""
    _, (_, info), _ = multistart_case
    order = np.asarray(info.order)
    assert order[0] == int(info.chosen) and sorted(order.tolist()) == [0, 1, 2]
    p = np.asarray(info.p_all)[order]
    assert np.all(np.diff(p) >= 0)
    assert order.tolist() == [1, 0, 2]  # rows 0 and 2 tie (the same posture): the lower row first


def test_try_order_puts_reaching_rows_first_and_nan_as_danger():
    """ik.try_order: reaching rows by danger (NaN counts as 1), then the rest by end-effector error."""
    p = np.array([[0.5, np.nan, 0.9, 0.0, 0.2]], np.float32)
    ee = np.array([[0.0, 0.0, 0.0, 0.3, 0.1]], np.float32)
    reached = np.array([[True, True, True, False, False]])
    assert np.asarray(ik.try_order(p, ee, reached)).tolist() == [[0, 2, 1, 4, 3]]


def test_multistart_with_one_start_is_plain_ik(multistart_case):
    """With one start it returns that start's solution, flagged UNSAFE when the judge says so."""
    _, (_, many), (theta, info) = multistart_case
    assert int(info.status) == ik.AvoidStatus.UNSAFE and int(info.chosen) == 0
    np.testing.assert_allclose(theta, many.thetas[0])


def test_multistart_bad_starts_raise():
    """starts must be (K >= 1, n)."""
    x = _fk2(jnp.array([0.5, 1.2]))
    for bad in (jnp.zeros(2), jnp.zeros((0, 2)), jnp.zeros((2, 3))):
        with pytest.raises(ValueError, match="starts"):
            ik.solve_multistart(bad, x, GEO2, ELBOW_UP, jnp.full(4, 10.0))
