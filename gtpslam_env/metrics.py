"""The environment's metric: how far an estimate is from the episode's ground truth.

No alignment is applied: the ego's initial state is known to every estimator, so the
map frame is anchored and errors are measured in the world frame, in state units.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from gtpslam_env.angles import wrap_angle
from gtpslam_env.log import EpisodeLog


class HasTrajectories(Protocol):
    states: np.ndarray  # (N, K+1, 3)
    landmarks: np.ndarray | None  # (L, 2)


def rmse(estimate: HasTrajectories, log: EpisodeLog, observer: int | None = None) -> dict[str, Any]:
    """Root-mean-square errors of ``estimate`` against ``log``'s ground truth.

    Returns a dict with

    - ``position``: vehicle position RMSE [m] over all vehicles and steps k ≥ 1;
    - ``ego_position``: the same for the observer (ego) only;
    - ``vehicle_position``: a list with each vehicle's position RMSE [m];
    - ``heading``: heading RMSE [rad] over all vehicles and steps k ≥ 1;
    - ``landmark``: landmark position RMSE [m] over the landmarks the observer measured
      at least once (NaN if none was), and ``landmarks_measured``, their count.
    """
    truth = log.states
    states = np.asarray(estimate.states, dtype=float)
    if states.shape != truth.shape:
        raise ValueError(f"estimate.states has shape {states.shape}, expected {truth.shape} (the log's states)")
    if not np.all(np.isfinite(states)):
        raise ValueError("estimate.states holds non-finite values")
    observer = int(log.config["observer"] if observer is None else observer)
    err = states[:, 1:, :2] - truth[:, 1:, :2]
    sq = (err**2).sum(axis=-1)  # (N, K)
    per_vehicle = np.sqrt(sq.mean(axis=1))
    heading = wrap_angle(states[:, 1:, 2] - truth[:, 1:, 2])

    measured = np.unique(log.landmark_returns.landmark[log.landmark_returns.observer == observer])
    landmark = float("nan")
    if measured.size and estimate.landmarks is not None:
        est_lm = np.asarray(estimate.landmarks, dtype=float)
        if est_lm.shape != log.landmarks.shape:
            raise ValueError(
                f"estimate.landmarks has shape {est_lm.shape}, expected {log.landmarks.shape} (the log's landmarks)"
            )
        d = est_lm[measured] - log.landmarks[measured]
        landmark = float(np.sqrt((d**2).sum(axis=-1).mean()))
    return {
        "position": float(np.sqrt(sq.mean())),
        "ego_position": float(per_vehicle[observer]),
        "vehicle_position": [float(v) for v in per_vehicle],
        "heading": float(np.sqrt((heading**2).mean())),
        "landmark": landmark,
        "landmarks_measured": int(measured.size),
    }
