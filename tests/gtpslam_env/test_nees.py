"""metrics.nees / anees: hand-computed values, what is skipped, the χ² bounds, and the matched
setting in which bundle adjustment's covariances must be consistent."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import agents
import estimators
from estimators.base import Covariances
from gtpslam_env.benchmark import MATCHED
from gtpslam_env.metrics import anees, anees_bounds, nees
from tests.helpers import check_measured, tiny_log


def fake_estimate(log, position_error, state_cov, landmark_error, landmark_cov):
    """An estimate at the truth plus the given errors, with the given world-frame covariances."""
    states = log.states.copy()
    states[..., :2] += position_error
    ids = log.measured_landmarks(0)
    landmarks = log.landmarks[ids] + landmark_error
    n, k1 = log.states.shape[:2]
    cov_states = np.broadcast_to(state_cov, (n, k1, 3, 3)).copy()
    cov_states[:, 0] = 0.0  # a known start, as the estimators report it (never scored)
    cov_lms = np.broadcast_to(landmark_cov, (ids.size, 2, 2)).copy()
    return SimpleNamespace(states=states, landmarks=landmarks, covariances=Covariances(cov_states, cov_lms))


def diag3(a, b, c=1.0):
    return np.diag([a, b, c])


def test_hand_computed_nees():
    log = tiny_log(finish_steps=(3, 2))  # vehicle 1 is scored on steps 1, 2 only
    est = fake_estimate(log, [0.1, 0.2], diag3(0.01, 0.04), [0.3, 0.0], np.diag([0.09, 1.0]))
    est.covariances.states[1] = diag3(0.04, 0.04)  # vehicle 1: 0.25 + 1 = 1.25 per step
    lm = est.covariances.landmarks
    lm[1] = [[2.0, 1.0], [1.0, 2.0]]  # e = (1, 1): eᵀP⁻¹e = 2/3
    est.landmarks[1] = log.landmarks[log.measured_landmarks(0)[1]] + [1.0, 1.0]
    m = nees(est, log)
    assert m["reason"] == ""
    assert m["position_count"] == 5
    assert m["position"] == pytest.approx((3 * 2.0 + 2 * 1.25) / 5)
    assert m["ego_position"] == pytest.approx(2.0)
    assert m["vehicle_position"] == pytest.approx([2.0, 1.25])
    steps = m["position_steps"]
    assert np.isnan(steps[:, 0]).all() and np.isnan(steps[1, 3])  # x_0 and after the finish: not scored
    assert m["landmark"] == pytest.approx((1.0 + 2.0 / 3.0) / 2)
    assert m["landmark_count"] == 2 and m["dof"] == 2


def test_nan_blocks_are_skipped():
    log = tiny_log()
    est = fake_estimate(log, [0.1, 0.2], diag3(0.01, 0.04), [0.3, 0.0], np.diag([0.09, 1.0]))
    est.covariances.states[1, :, :, :] = np.nan  # no covariance for vehicle 1
    est.covariances.states[0, 2, 2, :] = np.nan  # a NaN heading does not hide the position block
    est.covariances.states[0, 2, :, 2] = np.nan
    est.covariances.landmarks[0] = np.nan
    m = nees(est, log)
    assert m["reason"] == ""
    assert m["position_count"] == 3 and m["position"] == pytest.approx(2.0)
    assert np.isnan(m["vehicle_position"][1])
    assert m["landmark_count"] == 1 and m["landmark"] == pytest.approx(1.0)


def test_a_covariance_that_is_not_positive_definite_gives_nan_with_a_reason():
    log = tiny_log()
    est = fake_estimate(log, [0.1, 0.2], diag3(0.01, 0.04), [0.3, 0.0], np.diag([0.09, 1.0]))
    est.covariances.states[0, 2, :2, :2] = [[1.0, 2.0], [2.0, 1.0]]
    m = nees(est, log)
    assert np.isnan(m["position"]) and np.isnan(m["ego_position"])
    assert "1 scored vehicle position covariances are not positive definite" in m["reason"]
    assert m["landmark"] == pytest.approx(1.0)  # the landmarks are still scored


def test_an_estimate_without_covariances():
    log = tiny_log()
    m = nees(SimpleNamespace(states=log.states, landmarks=None), log)
    assert np.isnan(m["position"]) and np.isnan(m["landmark"])
    assert m["reason"] == "the estimate carries no covariances"


@pytest.mark.slow
def test_anees_bounds_are_the_chi2_quantiles():
    # χ²(100) quantiles 0.025 / 0.975: 74.2219 / 129.5612 (tables)
    low, high = anees_bounds(50, 2)
    assert low == pytest.approx(0.742219, abs=1e-6) and high == pytest.approx(1.295612, abs=1e-6)
    a = anees([2.0, 1.0, np.nan, 3.0], dof=2)
    assert a.value == pytest.approx(1.0) and a.runs == 3 and a.inside
    assert (a.low, a.high) == anees_bounds(3, 2)
    empty = anees([np.nan])
    assert empty.runs == 0 and np.isnan(empty.value) and not empty.inside
    with pytest.raises(ValueError, match="runs = 0 is invalid"):
        anees_bounds(0)


@pytest.mark.slow
def test_anees_bounds_cover_95_percent_of_consistent_runs():
    """Per-run NEES drawn from χ²(2), 50 runs, 4000 repetitions: the ANEES lies inside its
    bounds in 95 % of them (binomial σ 0.35 %: the margin is about 3σ)."""
    rng = np.random.default_rng(0)
    draws = rng.chisquare(2, size=(4000, 50))
    low, high = anees_bounds(50, 2)
    value = draws.mean(axis=1) / 2
    inside = np.mean((value >= low) & (value <= high))
    assert 0.94 <= inside <= 0.96


@pytest.mark.parametrize("sigma", [0.2, 0.5])
@pytest.mark.regression
@pytest.mark.slow
def test_bundle_adjustment_is_consistent_in_the_matched_setting(sigma):
    """The matched world (gtpslam_env.benchmark.MATCHED: the ego alone, the estimator told the
    simulator's process noise, flat priors, odometry), 50 runs of 40 steps: the ANEES of the
    vehicle positions and of the landmarks lie inside the 95 % χ² bounds for 50 runs
    [0.742, 1.296], and within 10 % of those measured (``nees.matched.sigma<σ>.anees``, position
    and landmarks; seeds 0–49).

    What moves it out (measured once, not checked here): a σ off by a factor 2 scales it by 4 or 1/4;
    the default lane/heading/effort priors give 0.740 (at the lower bound) and 0.69 (over-cautious; with process
    noise 3e-4); the process noise at [3e-4, 3e-4, 3e-5] (told exactly) gives 1.6 and 5.8 over
    the full horizon (cos θ's curvature against a millimetre along-track σ)."""
    values, landmark_values = [], []
    estimator = estimators.make("bundle-adjustment", covariances=True)
    for seed in range(50):
        log = agents.play_episode(config={**MATCHED, "horizon": 40, "noise_std": sigma}, seed=seed)
        est = estimator.estimate(log.problem())
        assert est.diagnostics.extra["covariance_issue"] == ""
        m = nees(est, log)
        values.append(m["position"])
        landmark_values.append(m["landmark"])
    position, landmark = anees(values), anees(landmark_values)
    assert position.runs == 50 and landmark.runs == 50
    assert position.inside, position
    assert landmark.inside, landmark
    check_measured(f"nees.matched.sigma{sigma}.anees", [position.value, landmark.value], margin=1.1, kind="within")
