"""The estimation game: measurements of a known trajectory, landmarks as variables."""

from __future__ import annotations

import numpy as np
import pytest

from gtpslam_env.game import Measurements
from gtpslam_env.solver import best_response, nash_gap, solve_ibr, solve_potential


@pytest.fixture(scope="module")
def joint(estimation):
    e = estimation
    return solve_potential(e["game"], landmarks=e["landmarks_guess"], measurements=e["measurements"])


@pytest.mark.slow
def test_joint_lm_recovers_the_landmarks_and_trajectories(joint, estimation):
    seen = np.unique(estimation["measurements"].landmark_returns.landmark)
    assert joint.converged and len(seen) > 10
    err = np.hypot(*(joint.landmarks[seen] - estimation["landmarks"][seen]).T)
    assert err.max() < 0.2  # from a 2 m initial error, 0.1 m noise
    start = np.hypot(*(estimation["landmarks_guess"][seen] - estimation["landmarks"][seen]).T)
    assert err.mean() < 0.1 * start.mean()
    pos = joint.states[..., :2] - estimation["states"][..., :2]
    assert np.sqrt((pos**2).sum(-1).mean()) < 0.2


@pytest.mark.slow
def test_ibr_started_from_the_joint_minimiser_certifies_it(joint, estimation):
    e = estimation
    sol = solve_ibr(e["game"], initial=joint, measurements=e["measurements"])
    assert sol.converged and sol.rounds <= 2
    assert np.abs(sol.landmarks - joint.landmarks).max() < 1e-3
    gap = nash_gap(joint, e["game"], measurements=e["measurements"], starts=("solution",))
    assert gap.passed


@pytest.mark.slow
def test_only_the_observer_moves_the_landmarks(joint, estimation):
    e = estimation
    guess = joint.landmarks + 0.5
    other = best_response(2, e["game"], joint.states, joint.controls, guess, e["measurements"])
    np.testing.assert_array_equal(other.landmarks, guess)
    ego = best_response(0, e["game"], joint.states, joint.controls, guess, e["measurements"])
    seen = np.unique(e["measurements"].landmark_returns.landmark)
    assert np.abs(ego.landmarks[seen] - joint.landmarks[seen]).max() < 0.05
    unseen = np.setdiff1d(np.arange(len(guess)), seen)
    np.testing.assert_array_equal(ego.landmarks[unseen], guess[unseen])


@pytest.mark.slow
def test_landmark_returns_need_an_initial_landmark_guess(estimation):
    with pytest.raises(ValueError, match="landmarks"):
        solve_potential(estimation["game"], measurements=estimation["measurements"])
    rel_only = Measurements(relative_returns=estimation["measurements"].relative_returns)
    sol = solve_potential(estimation["game"], measurements=rel_only)
    assert sol.converged and sol.landmarks is None
