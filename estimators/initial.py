"""The initial guess every built-in estimator starts from (so comparisons are fair)."""

from __future__ import annotations

import numpy as np

from gtpslam_env import dynamics, sensors
from gtpslam_env.log import Problem


def dead_reckoning(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """States ``(N, K+1, 3)`` and controls ``(N, K)``: each vehicle driven straight from
    its known or nominal initial state with zero yaw rate."""
    g = problem.game
    controls = np.zeros((g.n_players, g.horizon))
    return dynamics.rollout(g.initial_states, controls, g.speed, g.dt), controls


def landmark_guess(problem: Problem, observer_states: np.ndarray) -> np.ndarray:
    """Landmarks ``(L, 2)`` placed by inverting each landmark's first return from the
    observer's guessed pose; a landmark never measured is placed at the origin (no
    measurement touches it, so estimators keep it there)."""
    out = np.zeros((problem.n_landmarks, 2))
    lm = problem.observations.landmark_returns
    if len(lm):
        order = np.lexsort((lm.step, lm.landmark))
        first = order[np.r_[True, np.diff(lm.landmark[order]) != 0]]
        out[lm.landmark[first]] = sensors.landmark_from_range_bearing(observer_states[lm.step[first]], lm.values[first])
    return out


def initial_guess(problem: Problem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The common initial guess: dead reckoning and landmarks from their first returns."""
    states, controls = dead_reckoning(problem)
    return states, controls, landmark_guess(problem, states[problem.observer])
