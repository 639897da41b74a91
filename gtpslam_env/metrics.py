"""The environment's metric: how far an estimate is from the episode's ground truth.

No alignment is applied: the ego's initial state is known to every estimator, so the
map frame is anchored and errors are measured in the world frame, in state units.

Each vehicle is scored on the steps it drove: ``1 ≤ k ≤ f_i`` with ``f_i`` its finish
step (``log.finish_steps``; ``K`` if it drove to the end). After a collision or leaving
the road a vehicle's logged states coast on with zero yaw rate, which no estimator is
asked to follow, so those steps are not scored. ``x_0`` is never scored (the ego's is
known; the others' are a prior, not an estimate of the episode).

:func:`rpe` is the relative pose error over a step offset δ (Sturm et al.'s RPE, as the
``evo`` tool computes it): the error of each vehicle's estimated motion from step ``k``
to ``k + δ`` seen from its pose at ``k``, which a constant offset of the whole
trajectory does not change. A pair is scored when its later step is:
``δ ≤ k + δ ≤ f_i``, so ``x_0`` may start a pair. Its absolute position is not scored
(known or a prior), but the motion out of it is driven in the episode and estimated from
its measurements like any other; with δ = 1 each scored step ends exactly one pair.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from gtpslam_env.angles import wrap_angle
from gtpslam_env.log import EpisodeLog
from gtpslam_env.sensors import relative_position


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


def driven_mask(log: EpisodeLog) -> np.ndarray:
    """``(N, K+1)`` bool: the steps each vehicle drove, ``0 ≤ k ≤ finish_steps[i]`` (the scored ones and ``x_0``)."""
    steps = np.arange(log.steps + 1)
    return steps[None, :] <= np.asarray(log.finish_steps)[:, None]


def rpe(estimate: HasTrajectories, log: EpisodeLog, delta: int = 1, observer: int | None = None) -> dict[str, Any]:
    """Relative pose error of ``estimate`` (of ``log.problem(observer)``) over a step offset ``delta``.

    For vehicle ``i`` and each pair ``(k, k + delta)`` with ``k + delta ≤ log.finish_steps[i]``
    (``k = 0`` included: see the module doc), the relative motion ``T_k⁻¹ T_{k+δ}`` of the
    estimate is compared with the truth's, ``E = (T_k⁻¹ T_{k+δ})_true⁻¹ (T_k⁻¹ T_{k+δ})_est``
    as in ``evo``'s RPE (no alignment): the translation error is the norm of ``E``'s
    translation part, ``|R(θ̂_k)ᵀ(p̂_{k+δ} − p̂_k) − R(θ_k)ᵀ(p_{k+δ} − p_k)|``, the heading
    error ``|wrap((θ̂_{k+δ} − θ̂_k) − (θ_{k+δ} − θ_k))|``. Returns a dict with

    - ``position``: translation RMSE [m] over every scored (vehicle, pair);
    - ``ego_position``: the same for the observer (ego) only;
    - ``vehicle_position``: a list with each vehicle's translation RMSE [m] (NaN for a
      vehicle with no pair: one that finished before step ``delta``);
    - ``heading``: heading RMSE [rad] over every scored (vehicle, pair), ``ego_heading``
      the observer's and ``vehicle_heading`` each vehicle's;
    - ``pairs``: the number of scored (vehicle, pair), ``vehicle_pairs``: each vehicle's;
    - ``delta``: the step offset.

    ``delta`` is a whole number of steps ≥ 1 (the time offset is ``delta · log.dt``).
    """
    if isinstance(delta, bool) or not isinstance(delta, (int, np.integer)) or delta < 1:
        raise ValueError(f"delta = {delta!r} is invalid: expected a whole number of steps >= 1")
    delta = int(delta)
    truth = log.states
    states = estimate_states(estimate, log)
    observer = log._observer(observer)
    valid = scored_mask(log)[:, delta:]  # (N, K+1−δ): pair (k, k+δ) scored when k+δ is
    count = valid.sum(axis=1)

    def motion(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        first, second = x[:, : x.shape[1] - delta], x[:, delta:]
        return relative_position(first, second[..., :2]), second[..., 2] - first[..., 2]

    (est_t, est_h), (true_t, true_h) = motion(states), motion(truth)
    sq = ((est_t - true_t) ** 2).sum(axis=-1) * valid
    heading = wrap_angle(est_h - true_h) ** 2 * valid
    total = int(count.sum())
    nan = float("nan")
    with np.errstate(invalid="ignore", divide="ignore"):
        per_vehicle = np.sqrt(sq.sum(axis=1) / count)
        per_vehicle_heading = np.sqrt(heading.sum(axis=1) / count)
    return {
        "position": float(np.sqrt(sq.sum() / total)) if total else nan,
        "ego_position": float(per_vehicle[observer]),
        "vehicle_position": [float(v) for v in per_vehicle],
        "heading": float(np.sqrt(heading.sum() / total)) if total else nan,
        "ego_heading": float(per_vehicle_heading[observer]),
        "vehicle_heading": [float(v) for v in per_vehicle_heading],
        "pairs": total,
        "vehicle_pairs": [int(c) for c in count],
        "delta": delta,
    }


def estimate_states(estimate: HasTrajectories, log: EpisodeLog) -> np.ndarray:
    """``estimate.states`` as a float array, checked: the log's shape ``(N, K+1, 3)``, finite (ValueError if not)."""
    states = np.asarray(estimate.states, dtype=float)
    if states.shape != log.states.shape:
        raise ValueError(f"estimate.states has shape {states.shape}, expected {log.states.shape} (the log's states)")
    if not np.all(np.isfinite(states)):
        raise ValueError("estimate.states holds non-finite values")
    return states
