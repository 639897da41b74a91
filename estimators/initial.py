"""The initial guess every built-in estimator starts from (so comparisons are fair)."""

from __future__ import annotations

import numpy as np

from gtpslam_env import sensors
from gtpslam_env.log import Problem
from gtpslam_env.solver import dead_reckoning


def landmark_guess(problem: Problem, observer_states: np.ndarray) -> np.ndarray:
    """Landmarks ``(L, 2)`` placed by inverting each landmark's first return from the
    observer's guessed pose; a landmark never measured is placed at the origin (no
    measurement touches it, so estimators keep it there)."""
    out = np.zeros((problem.n_landmarks, 2))
    lm = problem.measurements.landmark_returns
    if len(lm):
        order = np.lexsort((lm.step, lm.landmark))
        first = order[np.r_[True, np.diff(lm.landmark[order]) != 0]]
        out[lm.landmark[first]] = sensors.landmark_from_range_bearing(observer_states[lm.step[first]], lm.values[first])
    return out


def initial_guess(problem: Problem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The common initial guess: dead reckoning (each vehicle driven straight from its known
    or nominal initial state with zero yaw rate, :func:`gtpslam_env.solver.dead_reckoning`)
    and landmarks from their first returns."""
    states, controls = dead_reckoning(problem.game)
    return states, controls, landmark_guess(problem, states[problem.observer])
