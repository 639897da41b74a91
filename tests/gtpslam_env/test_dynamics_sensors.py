"""The model formulas: dynamics against closed-form cases, sensor values, Jacobians against
numerical derivatives."""

import numpy as np
import pytest

from gtpslam_env import dynamics, sensors
from gtpslam_env.angles import wrap_angle
from tests.helpers import numerical_jacobian


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_step_is_euler_dubins():
    x = np.array([1.0, 2.0, 0.3])
    out = dynamics.step(x, 0.1, speed=30.0, dt=0.2)
    np.testing.assert_allclose(out, [1 + 6 * np.cos(0.3), 2 + 6 * np.sin(0.3), 0.3 + 0.02])


def test_step_vectorises_over_vehicles(rng):
    x = rng.normal(size=(4, 3))
    u = rng.normal(size=4)
    batch = dynamics.step(x, u, 30.0, 0.2)
    for i in range(4):
        np.testing.assert_allclose(batch[i], dynamics.step(x[i], u[i], 30.0, 0.2))


def test_step_jacobians_match_numerical(rng):
    for _ in range(5):
        x, u = rng.normal(size=3), rng.normal()
        a, b = dynamics.step_jacobians(x, u, 30.0, 0.2)
        np.testing.assert_allclose(a, numerical_jacobian(lambda s: dynamics.step(s, u, 30.0, 0.2), x), atol=1e-6)
        num_b = numerical_jacobian(lambda v: dynamics.step(x, v[0], 30.0, 0.2), np.array([u]))
        np.testing.assert_allclose(b, num_b, atol=1e-6)


def test_rollout_of_zero_yaw_rate_is_a_straight_line():
    x0 = np.array([5.0, 4.0, 0.2])
    traj = dynamics.rollout(x0, np.zeros(12), 30.0, 0.2)
    assert traj.shape == (13, 3)
    k = np.arange(13)
    np.testing.assert_allclose(traj[:, 0], 5.0 + 6.0 * k * np.cos(0.2), rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj[:, 1], 4.0 + 6.0 * k * np.sin(0.2), rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj[:, 2], 0.2, rtol=0, atol=1e-15)


def test_rollout_of_constant_yaw_rate_is_a_circle_arc():
    """Constant ω: the Euler Dubins steps are chords of length v·dt turning by ω·dt, so the
    positions are the vertices of a regular polygon inscribed in a circle of radius
    R = v·dt / (2 sin(ω·dt/2)) (→ v/ω as dt → 0), and in closed form
    p_k = p_0 + v·dt·e^{iθ_0}(1 − e^{ikω·dt})/(1 − e^{iω·dt}) (a geometric sum)."""
    v, dt, omega, theta0 = 30.0, 0.2, 0.4, 0.3
    k = np.arange(41)  # 8 s: a turn of 3.2 rad, past the half circle, so θ wraps on the way
    traj = dynamics.rollout(np.array([2.0, -1.0, theta0]), np.full(40, omega), v, dt)
    w = omega * dt
    p = (2.0 - 1.0j) + v * dt * np.exp(1j * theta0) * (1 - np.exp(1j * k * w)) / (1 - np.exp(1j * w))
    np.testing.assert_allclose(traj[:, 0] + 1j * traj[:, 1], p, rtol=0, atol=1e-9)
    np.testing.assert_allclose(traj[:, 2], wrap_angle(theta0 + k * w), rtol=0, atol=1e-12)
    radius = v * dt / (2 * np.sin(w / 2))
    center = (2.0 - 1.0j) + radius * np.exp(1j * (theta0 - w / 2 + np.pi / 2))  # left of the first chord
    np.testing.assert_allclose(np.abs(traj[:, 0] + 1j * traj[:, 1] - center), radius, rtol=1e-12)
    assert radius == pytest.approx(v / omega, rel=(w**2) / 24 * 1.01)  # 75.02 m against v/ω = 75 m
    assert abs(traj[-1, 2]) < np.pi and theta0 + 40 * w > np.pi  # wrapped


def test_range_bearing_values():
    z = sensors.range_bearing(np.array([0.0, 0.0, np.pi / 2]), np.array([3.0, 4.0]))
    np.testing.assert_allclose(z, [5.0, wrap_angle(np.arctan2(4, 3) - np.pi / 2)])


def test_range_bearing_broadcasts_vehicles_by_landmarks(rng):
    states = rng.normal(size=(4, 3))
    lms = rng.normal(size=(20, 2)) * 50
    z = sensors.range_bearing(states[:, None, :], lms)
    assert z.shape == (4, 20, 2)
    np.testing.assert_allclose(z[2, 7], sensors.range_bearing(states[2], lms[7]))


def test_range_bearing_jacobians_match_numerical(rng):
    for _ in range(5):
        x = rng.normal(size=3)
        lm = rng.normal(size=2) * 20
        hx, hl = sensors.range_bearing_jacobians(x, lm)
        np.testing.assert_allclose(hx, numerical_jacobian(lambda s: sensors.range_bearing(s, lm), x), atol=1e-6)
        np.testing.assert_allclose(hl, numerical_jacobian(lambda m: sensors.range_bearing(x, m), lm), atol=1e-6)


def test_relative_position_is_target_in_observer_frame():
    z = sensors.relative_position(np.array([1.0, 1.0, np.pi / 2]), np.array([1.0, 3.0, 0.0]))
    np.testing.assert_allclose(z, [2.0, 0.0], atol=1e-12)


def test_relative_position_jacobians_match_numerical(rng):
    for _ in range(5):
        xo, xt = rng.normal(size=3), rng.normal(size=3) * 10
        ho, ht = sensors.relative_position_jacobians(xo, xt)
        np.testing.assert_allclose(ho, numerical_jacobian(lambda s: sensors.relative_position(s, xt), xo), atol=1e-6)
        np.testing.assert_allclose(ht, numerical_jacobian(lambda s: sensors.relative_position(xo, s), xt), atol=1e-6)


def test_in_view_masks_range_and_field_of_view():
    ranges = np.array([10.0, 150.0, 50.0])
    bearings = np.array([0.1, 0.0, 2.0])
    np.testing.assert_array_equal(sensors.in_view(ranges, bearings, 100.0, None), [True, False, True])
    np.testing.assert_array_equal(sensors.in_view(ranges, bearings, 100.0, np.pi), [True, False, False])
    np.testing.assert_array_equal(sensors.in_view(ranges, bearings, None, None), [True, True, True])


def test_landmark_from_range_bearing_inverts_h(rng):
    states = rng.normal(size=(6, 3))
    lms = rng.normal(size=(6, 2)) * 30
    z = sensors.range_bearing(states, lms)
    np.testing.assert_allclose(sensors.landmark_from_range_bearing(states, z), lms, atol=1e-9)


def test_position_from_relative_inverts_h_bar(rng):
    observers = rng.normal(size=(6, 3)) * [20, 5, 1]
    targets = rng.normal(size=(6, 3)) * [20, 5, 1]
    z = sensors.relative_position(observers, targets)
    np.testing.assert_allclose(sensors.position_from_relative(observers, z), targets[:, :2], atol=1e-9)
