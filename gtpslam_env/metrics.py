"""The environment's metric: how far an estimate is from the episode's ground truth.

No alignment is applied: the ego's initial state is known to every estimator, so the
map frame is anchored and errors are measured in the world frame, in state units.

Each vehicle is scored on the steps it drove: ``1 ≤ k ≤ f_i`` with ``f_i`` its finish
step (``log.finish_steps``; ``K`` if it drove to the end). After a collision or leaving
the road a vehicle's logged states coast on with zero yaw rate, which no estimator is
asked to follow, so those steps are not scored. ``x_0`` is never scored (the ego's is
known; the others' are a prior, not an estimate of the episode).
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from gtpslam_env.angles import wrap_angle
from gtpslam_env.log import EpisodeLog


class HasTrajectories(Protocol):
    states: np.ndarray  # (N, K+1, 3)
    landmarks: np.ndarray | None  # (M, 2), the problem's landmarks


def scored_mask(log: EpisodeLog) -> np.ndarray:
    """``(N, K+1)`` bool: the steps :func:`rmse` scores, ``1 ≤ k ≤ finish_steps[i]``."""
    steps = np.arange(log.steps + 1)
    return (steps[None, :] >= 1) & (steps[None, :] <= np.asarray(log.finish_steps)[:, None])


def rmse(estimate: HasTrajectories, log: EpisodeLog, observer: int | None = None) -> dict[str, Any]:
    """Root-mean-square errors of ``estimate`` (of ``log.problem(observer)``) against ``log``'s ground truth.

    Vehicle ``i`` is scored on steps ``1 ≤ k ≤ log.finish_steps[i]`` (see the module doc).
    Returns a dict with

    - ``position``: vehicle position RMSE [m] over every scored (vehicle, step);
    - ``ego_position``: the same for the observer (ego) only;
    - ``vehicle_position``: a list with each vehicle's position RMSE [m] (NaN for a
      vehicle with no scored step);
    - ``heading``: heading RMSE [rad] over every scored (vehicle, step), and
      ``ego_heading``: the same for the observer only;
    - ``scored_steps``: the number of scored (vehicle, step) pairs, and
      ``vehicle_scored_steps``: a list with each vehicle's count;
    - ``landmark``: landmark position RMSE [m] over the problem's landmarks (those the
      observer measured at least once; ``estimate.landmarks`` ``(M, 2)`` in the order of
      ``problem.landmark_ids``), NaN if there are none, and ``landmarks_measured``: ``M``.
    """
    truth = log.states
    states = np.asarray(estimate.states, dtype=float)
    if states.shape != truth.shape:
        raise ValueError(f"estimate.states has shape {states.shape}, expected {truth.shape} (the log's states)")
    if not np.all(np.isfinite(states)):
        raise ValueError("estimate.states holds non-finite values")
    observer = int(log.config["observer"] if observer is None else observer)
    mask = scored_mask(log)
    count = mask.sum(axis=1)
    sq = ((states[..., :2] - truth[..., :2]) ** 2).sum(axis=-1) * mask  # (N, K+1), 0 where not scored
    heading = wrap_angle(states[..., 2] - truth[..., 2]) ** 2 * mask
    with np.errstate(invalid="ignore", divide="ignore"):
        per_vehicle = np.sqrt(sq.sum(axis=1) / count)
    total = int(count.sum())

    ids = log.measured_landmarks(observer)
    landmark = float("nan")
    if ids.size and estimate.landmarks is not None:
        est_lm = np.asarray(estimate.landmarks, dtype=float)
        if est_lm.shape != (ids.size, 2):
            raise ValueError(
                f"estimate.landmarks has shape {est_lm.shape}, expected {(ids.size, 2)}: the landmarks of "
                f"log.problem(observer={observer}), which holds the {ids.size} landmarks observer {observer} measured"
            )
        d = est_lm - log.landmarks[ids]
        landmark = float(np.sqrt((d**2).sum(axis=-1).mean()))
    nan = float("nan")
    return {
        "position": float(np.sqrt(sq.sum() / total)) if total else nan,
        "ego_position": float(per_vehicle[observer]),
        "vehicle_position": [float(v) for v in per_vehicle],
        "heading": float(np.sqrt(heading.sum() / total)) if total else nan,
        "ego_heading": float(np.sqrt(heading[observer].sum() / count[observer])) if count[observer] else nan,
        "scored_steps": total,
        "vehicle_scored_steps": [int(c) for c in count],
        "landmark": landmark,
        "landmarks_measured": int(ids.size),
    }
