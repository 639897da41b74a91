"""A third-party estimator: drive every vehicle straight from what is known of its start.

The plugin contract is a callable ``estimate(problem) -> Estimate``; ``name`` defaults to
the registered name and ``options`` to ``{}``. This one also has options (a frozen
dataclass, validated by ``OptionsEstimator``). Its landmarks are the problem's
``problem.n_landmarks`` landmarks (the ones the observer measured), in the problem's order.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from estimators import Diagnostics, Estimate, OptionsEstimator
from estimators.initial import landmark_guess
from gtpslam_env import dynamics
from gtpslam_env.log import Problem


@dataclass(frozen=True)
class DeadReckoningOptions:
    yaw_rate: float = 0.0  # constant yaw rate assumed for every vehicle [rad/s]


class DeadReckoning(OptionsEstimator):
    """Dead reckoning: constant yaw rate from the initial-state knowledge; landmarks from first returns."""

    name = "dead-reckoning"
    Options = DeadReckoningOptions

    def estimate(self, problem: Problem) -> Estimate:
        start = time.perf_counter()
        g = problem.game
        controls = np.full((g.n_players, g.horizon), self._options.yaw_rate)
        states = dynamics.rollout(g.initial_states, controls, g.speed, g.dt)
        landmarks = landmark_guess(problem, states[problem.observer])
        return Estimate(states, controls, landmarks, Diagnostics(converged=True, wall_time=time.perf_counter() - start))
