"""The controller's equations against hand-computed cases, and their properties."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tahsc.controller.noise import ARProcess, ar_coefficients, stationary_autocovariance
from tahsc.controller.reward import assistive_reward, terminal_reward
from tahsc.controller.teleop import manipulator_velocity
from tahsc.rig.interface import safe_force

finite = st.floats(-1e3, 1e3, allow_nan=False)
vec = st.tuples(finite, finite, finite).map(np.array)


def test_teleop_hand_case():
    # p_Md = 2 * (1, 2, 3) + (10, 0, -5) = (12, 4, 1); e = p_Md - (2, 4, 6) = (10, 0, -5); v = 3 e
    v = manipulator_velocity([1, 2, 3], [2, 4, 6], xi=2.0, offset=[10, 0, -5], k_m=3.0)
    np.testing.assert_allclose(v, [30, 0, -15])


def test_teleop_zero_error_zero_velocity():
    v = manipulator_velocity([5, -5, 1], [237.5, -7.5, 11.5], xi=1.5, offset=(230, 0, 10), k_m=10)
    np.testing.assert_allclose(v, 0, atol=1e-12)


def test_reward_aligned_fast_user():
    # beta = 0, |v| > x -> phi = 1: r = r1 = -0 + |f| - c
    r = assistive_reward([0.6, 0, 0], [200, 0, 0], x=100, f_max=1.0)
    assert r == pytest.approx(0.6 - 1.0)


def test_reward_perpendicular_half_speed():
    # beta = 90 deg: f_par = 0, f_perp = |f| = 0.5; phi = 50/100 = 0.5
    # r1 = -0.5 + 0 - 1 = -1.5; r0 = -0.5; r = 0.5 * -1.5 + 0.5 * -0.5 = -1.0
    r = assistive_reward([0, 0.5, 0], [50, 0, 0], x=100, f_max=1.0)
    assert r == pytest.approx(-1.0)


def test_reward_45_degrees():
    f = np.array([1.0, 1.0, 0.0]) / math.sqrt(2) * 0.8  # |f| = 0.8 at 45 deg to v
    r = assistive_reward(f, [10, 0, 0], x=40, f_max=1.0)
    phi = 10 / 40
    r1 = -0.8 * math.sin(math.pi / 4) + 0.8 * math.cos(math.pi / 4) - 1.0
    assert r == pytest.approx(phi * r1 + (1 - phi) * -0.8)


def test_reward_opposing_force_worse_than_aligned():
    a = assistive_reward([1, 0, 0], [80, 0, 0], x=100, f_max=1)
    b = assistive_reward([-1, 0, 0], [80, 0, 0], x=100, f_max=1)
    assert a > b


def test_reward_still_user_penalises_any_force():
    assert assistive_reward([0, 0, 0], [0, 0, 0], x=100, f_max=1) == 0.0
    assert assistive_reward([0.3, 0, 0], [0, 0, 0], x=100, f_max=1) == pytest.approx(-0.3)


def test_reward_zero_force_moving_user_is_minus_phi_c():
    assert assistive_reward([0, 0, 0], [30, 40, 0], x=100, f_max=1) == pytest.approx(-0.5)


def test_reward_rejects_non_finite():
    with pytest.raises(ValueError):
        assistive_reward([np.nan, 0, 0], [1, 0, 0], x=1, f_max=1)


def test_terminal_rewards():
    assert terminal_reward(True) == 10 and terminal_reward(False) == -10


@settings(max_examples=150, deadline=None)
@given(vec, vec, st.floats(1e-3, 1e3), st.floats(1e-3, 10))
def test_reward_never_positive(f, v, x, f_max):
    f = safe_force(f, f_max)  # the controller only ever outputs limited forces
    assert assistive_reward(f, v, x=x, f_max=f_max) <= 1e-9


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.one_of(finite, st.just(math.nan), st.just(math.inf), st.just(-math.inf), st.floats(-1e300, 1e300)),
        min_size=3,
        max_size=3,
    ),
    st.floats(1e-3, 5),
)
def test_force_limit_by_magnitude(values, f_max):
    f = safe_force(np.array(values), f_max)
    assert np.all(np.isfinite(f))
    assert np.linalg.norm(f) <= f_max * (1 + 1e-9)
    if not np.all(np.isfinite(values)):
        assert np.all(f == 0)


def test_force_limit_keeps_direction():
    f = safe_force(np.array([3.0, 4.0, 0.0]), 1.0)
    np.testing.assert_allclose(f, [0.6, 0.8, 0.0])
    np.testing.assert_allclose(safe_force(np.array([0.1, 0.2, 0.0]), 1.0), [0.1, 0.2, 0.0])


def test_ar_coefficients_hand_case():
    # (1 - 0.8 B)^3 = 1 - 2.4 B + 1.92 B^2 - 0.512 B^3 -> phi = (2.4, -1.92, 0.512)
    np.testing.assert_allclose(ar_coefficients(3, 0.8), [2.4, -1.92, 0.512])
    np.testing.assert_allclose(ar_coefficients(2, 0.9), [1.8, -0.81])


def test_ar_attributes():
    p = ARProcess(3, 0.8, 3, seed=0)
    assert p.phi.shape == (3,)
    assert p.sample().shape == (3,)
    # stationary variance with sigma_z is exactly 1 by Yule-Walker
    assert stationary_autocovariance(p.phi, p.sigma_z, 0)[0] == pytest.approx(1.0)


def test_ar1_matches_closed_form():
    # AR(1): gamma0 = sigma^2 / (1 - alpha^2) -> sigma_z = sqrt(1 - alpha^2); rho(k) = alpha^k
    p = ARProcess(1, 0.7, 1, seed=0)
    assert p.sigma_z == pytest.approx(math.sqrt(1 - 0.49))
    g = stationary_autocovariance(p.phi, p.sigma_z, 5)
    np.testing.assert_allclose(g, 0.7 ** np.arange(6), rtol=1e-9)


@pytest.mark.parametrize("order,alpha", [(3, 0.8), (2, 0.9)])
def test_ar_empirical_variance_and_autocorrelation(order, alpha):
    p = ARProcess(order, alpha, 4, seed=1)
    xs = []
    for _ in range(250):  # many episodes: each starts from the stationary distribution
        p.reset()
        xs.append(np.array([p.sample() for _ in range(60)]))
    xs = np.stack(xs)  # (episodes, t, dim)
    var = xs.reshape(-1, 4).var(axis=0)
    np.testing.assert_allclose(var, 1.0, atol=0.06)
    theory = stationary_autocovariance(p.phi, p.sigma_z, 10)
    for lag in (1, 3, 10):
        emp = np.mean(xs[:, lag:, :] * xs[:, :-lag, :])
        assert emp == pytest.approx(theory[lag], abs=0.06)


def test_ar_first_sample_is_stationary_not_zero():
    # were the history zeros, the first sample's variance would be sigma_z^2 (0.0015), not 1
    p = ARProcess(3, 0.8, 1, seed=2)
    first = []
    for _ in range(3000):
        p.reset()
        first.append(p.sample()[0])
    assert np.var(first) == pytest.approx(1.0, abs=0.1)


def test_ar_rejects_bad_parameters():
    with pytest.raises(ValueError, match="alpha"):
        ARProcess(3, 1.0, 3)
    with pytest.raises(ValueError, match="order"):
        ARProcess(0, 0.5, 3)


def test_ar_state_round_trip():
    p = ARProcess(3, 0.8, 3, seed=5)
    p.sample()
    st_ = p.get_state()
    a = [p.sample() for _ in range(5)]
    p.set_state(st_)
    b = [p.sample() for _ in range(5)]
    np.testing.assert_array_equal(a, b)
