"""A small, real online estimator for the environment and benchmark tests (not a built-in).

``DeadReckoningOnline``: the observer's state by dead reckoning (the motion model driven
by its odometry, zero yaw rate without odometry), every other vehicle at its last-seen
position (placed from the observer's estimate by the inverse of the inter-vehicle
model) and otherwise predicted by the motion model, each landmark at the mean of the
positions its returns place. Registered process-locally as :data:`NAME`.
"""

from __future__ import annotations

import numpy as np

import estimators
from estimators.online import OnlineEstimate, OnlineStart, StepReturns
from gtpslam_env import dynamics, sensors

NAME = "test-dead-reckoning"


class DeadReckoningOnline:
    """See the module docstring. ``fail_steps``: steps whose update reports no convergence
    and keeps the last estimate, extended by the prediction (the contract's failure path)."""

    def __init__(self, fail_steps: tuple[int, ...] | list[int] = ()) -> None:
        self.options = {"fail_steps": list(fail_steps)}
        self._fail = set(int(k) for k in fail_steps)

    def start(self, start: OnlineStart) -> None:
        self.game, self.observer = start.game, start.observer
        self.states: list[np.ndarray] = []
        self.controls: list[np.ndarray] = []
        self.landmark_sums: dict[int, np.ndarray] = {}
        self.landmark_counts: dict[int, int] = {}
        self.last: OnlineEstimate | None = None

    def _predict(self, odometry) -> tuple[np.ndarray, np.ndarray]:
        u = np.zeros(self.game.n_players)
        if len(odometry):
            u[self.observer] = float(odometry.values[0])
        return dynamics.step(self.states[-1], u, self.game.speed, self.game.dt), u

    def update(self, returns: StepReturns) -> OnlineEstimate:
        k = returns.step
        if k == 0:
            x = np.array(self.game.initial_states, dtype=float)
        else:
            x, u = self._predict(returns.odometry)
            self.controls.append(u)
        converged = k not in self._fail
        ego = x[self.observer]
        if converged and len(returns.vehicles):  # a failed update keeps the prediction
            x[returns.vehicles.target, :2] = sensors.position_from_relative(ego, returns.vehicles.values)
        placed = sensors.landmark_from_range_bearing(ego, returns.landmarks.values)  # every landmark returned so far
        for lm, p in zip(returns.landmarks.landmark.tolist(), placed, strict=True):
            self.landmark_sums[lm] = self.landmark_sums.get(lm, np.zeros(2)) + p
            self.landmark_counts[lm] = self.landmark_counts.get(lm, 0) + 1
        self.states.append(x)
        ids = np.array(sorted(self.landmark_sums), dtype=np.int64)
        landmarks = np.array([self.landmark_sums[i] / self.landmark_counts[i] for i in ids.tolist()]).reshape(-1, 2)
        n = self.game.n_players
        self.last = OnlineEstimate(
            step=k,
            states=np.stack(self.states, axis=1),
            controls=np.array(self.controls, dtype=float).T.reshape(n, k),
            landmark_ids=ids,
            landmarks=landmarks,
            converged=converged,
            extra={"returns": len(returns.landmarks) + len(returns.vehicles)},
        )
        return self.last

    def current(self) -> OnlineEstimate:
        return self.last


if NAME not in estimators.names(kind="online"):
    estimators.register(NAME, DeadReckoningOnline, kind="online")
