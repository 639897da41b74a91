"""Loop closures on a closed road: the ego's returns to landmarks it mapped on an earlier lap.

On the ``ring`` the ego drives past the same landmarks on every lap, and the sensors return
them under their ids (:mod:`gtpslam_env.sensors`), so an estimator that keeps one variable
per landmark id (every estimator of this package does: one ``landmark_key`` per problem
index) closes the loop by itself. This module says where the laps are and takes the revisits
out of a problem, to measure what they buy:

- :func:`lap_steps`: the steps at which the ego completes each lap (from its true states and
  the road's :meth:`~gtpslam_env.road.RingRoad.progress`).
- :func:`revisited_landmarks`: the problem's landmarks returned both before and after a step.
- :func:`without_revisits`: the same problem with the returns, from that step on, of the
  landmarks already returned before it removed (the lap-2 returns of lap-1 landmarks).
- :func:`measure_seed`: the ego's position error at the end of lap 2 with and without them,
  the same episode and the same estimator; ``examples/diagnostics/loop_closures.py`` prints it
  over seeds with a paired summary.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from gtpslam_env.game import Measurements
from gtpslam_env.problem import Problem, cut_problem


def lap_steps(states: np.ndarray, road: Any) -> np.ndarray:
    """The first step at which the cumulative progress along ``road`` of states ``(K+1, 3)`` reaches
    each whole lap ``1, 2, …`` (as many as were completed): ``(laps,)`` int."""
    if not getattr(road, "closed", False):
        raise ValueError(f"lap steps need a closed road: got a {getattr(road, 'kind', type(road).__name__)} road")
    states = np.asarray(states, dtype=float)
    travelled = np.concatenate([[0.0], np.cumsum(road.progress(states[:-1], states[1:]))])
    laps = int(travelled[-1] // road.length)
    return np.array([int(np.argmax(travelled >= (lap + 1) * road.length)) for lap in range(laps)], dtype=np.int64)


def revisited_landmarks(problem: Problem, step: int) -> np.ndarray:
    """The problem's landmark indices returned before ``step`` and again at or after it."""
    lm = problem.measurements.landmark_returns
    before = np.unique(lm.landmark[lm.step < step])
    after = np.unique(lm.landmark[lm.step >= step])
    return np.intersect1d(before, after)


def without_revisits(problem: Problem, step: int) -> Problem:
    """``problem`` with every landmark return at or after ``step`` of a landmark already returned before
    it removed (the landmarks keep their indices: each still has its earlier returns)."""
    lm = problem.measurements.landmark_returns
    seen = np.zeros(problem.n_landmarks, dtype=bool)
    seen[lm.landmark[lm.step < step]] = True
    keep = ~((lm.step >= step) & seen[lm.landmark])
    obs = problem.measurements
    return replace(problem, measurements=Measurements(lm.select(keep), obs.relative_returns, obs.odometry))


@dataclass(frozen=True)
class LoopClosureResult:
    """One seed's figures: the ego's position error [m] at ``step`` (the end of lap 2) with and
    without the revisits, the lap-1 end step, and how many returns and landmarks were revisits."""

    seed: int
    estimator: str
    step: int
    lap_step: int
    error_with: float
    error_without: float
    revisit_returns: int
    revisited: int


def measure_seed(log: Any, estimator: Any, *, laps: int = 2) -> LoopClosureResult:
    """The ego's position error at the end of lap ``laps`` of a ring episode's ``log``, estimated by
    ``estimator`` (an :mod:`estimators` object) from the problem cut at that step, with the revisits
    and with the returns after lap 1 of lap-1 landmarks removed (:func:`without_revisits`)."""
    import estimators
    from gtpslam_env.scenario import make_road

    road = make_road(log.config)
    ego = int(log.config["observer"])
    ends = lap_steps(log.states[ego, : log.finish_steps[ego] + 1], road)
    if ends.size < max(laps, 2):
        raise ValueError(f"seed {log.seed}: the ego completed {ends.size} laps, fewer than {max(laps, 2)}")
    step, first = int(ends[laps - 1]), int(ends[0])
    problem = cut_problem(log.problem(), step)
    cut = without_revisits(problem, first)

    def error(p: Problem) -> float:
        est = estimators.run(estimator, p).estimate
        return float(np.hypot(*(est.states[ego, step, :2] - log.states[ego, step, :2])))

    removed = len(problem.measurements.landmark_returns) - len(cut.measurements.landmark_returns)
    return LoopClosureResult(
        seed=int(log.seed),
        estimator=str(getattr(estimator, "name", type(estimator).__name__)),
        step=step,
        lap_step=first,
        error_with=error(problem),
        error_without=error(cut),
        revisit_returns=int(removed),
        revisited=int(revisited_landmarks(problem, first).size),
    )
