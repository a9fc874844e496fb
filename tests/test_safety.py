"""Safety mechanism (paper Sec. III-B)."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dan_jax import SafetyParams, safety, stack

DT = 0.008  # [s]
K = 40.0  # [N/mm] spring stand-in stiffness
L_FIXED = 300.0  # [mm] path length with the muscle's end fixed


def spring(ps, cmd):
    """A wire with a fixed end: tension is the spring's stretch times K, zero when slack."""
    f = K * jnp.maximum(L_FIXED - cmd, 0.0)
    return ps, f


def demo(params, hold_s=2.0, release_s=3.0):
    """The paper's demo: contract by 40 mm over 0.5 s, hold, then release."""
    n_ramp, n_hold, n_rel = int(0.5 / DT), int(hold_s / DT), int(release_s / DT)
    start = L_FIXED + 30.0  # 30 mm of slack, so the last 10 mm stretch the spring
    ramp = start - 40.0 * jnp.arange(1, n_ramp + 1) / n_ramp
    l = jnp.concatenate([ramp, jnp.full(n_hold, start - 40.0), jnp.full(n_rel, start)])[:, None]
    _, (cmd, f, info) = safety.run_closed(spring, l, safety.init(1), (), params)
    return n_ramp, n_hold, f[:, 0], info.dl[:, 0], cmd[:, 0]


@pytest.fixture(scope="module")
def paper_demo():
    return demo(SafetyParams(f_thre=100.0))


def test_demo_overshoots_then_settles(paper_demo):
    """Tension peaks well above f_thre, then is held within a few N of it."""
    n_ramp, n_hold, f, dl, _ = paper_demo
    assert float(f.max()) > 1.5 * 100.0
    settled = f[n_ramp + n_hold - 20 : n_ramp + n_hold]
    assert float(jnp.max(jnp.abs(settled - 100.0))) < 5.0


def test_demo_without_safety_stays_high():
    """Control: with no relaxation the held contraction keeps the full spring force."""
    f_no_safety = K * 10.0
    n_ramp, n_hold, f, _, _ = demo(SafetyParams(f_thre=100.0))
    assert float(f[n_ramp + n_hold - 1]) < 0.5 * f_no_safety


def test_dl_returns_to_zero_after_release(paper_demo):
    """Once the load is removed the relaxation decays back to exactly 0."""
    n_ramp, n_hold, f, dl, _ = paper_demo
    assert float(dl[n_ramp + n_hold - 1]) > 1.0
    assert float(dl[-1]) == 0.0


def test_dl_never_negative(paper_demo):
    """The mechanism only ever lengthens a command."""
    assert float(paper_demo[3].min()) >= 0.0


def test_nonfinite_tension_relaxes():
    """NaN and inf readings count as over threshold: dl grows, command stays finite."""
    s = safety.init(3)
    p = SafetyParams()
    for _ in range(5):
        s, info = safety.step(s, jnp.array([jnp.nan, jnp.inf, -jnp.inf]), p)
    assert bool(jnp.all(info.dl > 0)) and bool(jnp.all(info.over))
    assert bool(jnp.all(jnp.isfinite(safety.command(jnp.full(3, 250.0), s))))


def test_step_matches_equation():
    """One step equals the paper's formula written out with NumPy."""
    p = SafetyParams()
    rng = np.random.default_rng(0)
    dl0 = rng.uniform(0, 5, 50).astype(np.float32)
    f = rng.uniform(0, 600, 50).astype(np.float32)
    d = np.abs(f - 200.0)
    expect = np.where(
        f > 200.0,
        dl0 + np.maximum(-0.001 * d, np.minimum(2.0 * d - dl0, 0.003 * d)),
        dl0 + np.maximum(-0.001 * d, np.minimum(0.0 - dl0, 0.003 * d)),
    )
    _, info = safety.step(safety.SafetyState(jnp.asarray(dl0)), jnp.asarray(f), p)
    np.testing.assert_allclose(info.dl, expect, rtol=1e-5, atol=1e-6)


def test_sweep_equals_separate_runs():
    """vmap over two stacked SafetyParams gives the two separate runs."""
    configs = [SafetyParams(f_thre=100.0), SafetyParams(f_thre=150.0, c_plus=0.005)]
    f = jnp.linspace(0, 400, 200)[:, None] * jnp.ones((1, 4))
    swept = jax.vmap(lambda p: safety.run(safety.init(4), f, p)[1].dl)(stack(configs))
    for i, c in enumerate(configs):
        np.testing.assert_allclose(swept[i], safety.run(safety.init(4), f, c)[1].dl, rtol=1e-6)


def test_vmap_over_arms_equals_loop():
    """Batched arms give the per-arm results."""
    f = jax.random.uniform(jax.random.key(0), (3, 50, 2), maxval=400.0)
    batched = jax.vmap(lambda x: safety.run(safety.init(2), x, SafetyParams())[1].dl)(f)
    for i in range(3):
        np.testing.assert_array_equal(batched[i], safety.run(safety.init(2), f[i], SafetyParams())[1].dl)


class TestVariants(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_jit_and_eager_agree(self):
        """The step gives the same result with and without jit."""
        step = self.variant(safety.step)
        s, info = step(safety.SafetyState(jnp.array([1.0, 0.0])), jnp.array([300.0, 50.0]), SafetyParams())
        np.testing.assert_allclose(info.dl, [1.3, 0.0], rtol=1e-6)


def test_step_traces_once():
    """The hot step compiles once for repeated calls with new values."""
    fn = jax.jit(chex.assert_max_traces(safety.step, n=1))
    s = safety.init(2)
    for f in (100.0, 300.0, 250.0):
        s, _ = fn(s, jnp.full(2, f), SafetyParams())
    chex.clear_trace_counter()


def test_bad_params_raise():
    """Out-of-range constants are refused with the field's name."""
    with pytest.raises(ValueError, match="f_thre"):
        SafetyParams(f_thre=0.0)
    with pytest.raises(ValueError, match="c_plus"):
        SafetyParams(c_plus=float("nan"))
    with pytest.raises(ValueError, match="f_fault"):
        SafetyParams(f_thre=500.0)


def test_bad_shapes_raise():
    """A tension sequence of the wrong width is refused before compiling."""
    with pytest.raises(ValueError, match="tensions"):
        safety.run(safety.init(3), jnp.zeros((10, 4)), SafetyParams())
