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

Consistency (:func:`nees`, :func:`anees`): whether an estimate's covariances
(``estimate.covariances``, world frame) describe its actual errors. The normalised
estimation error squared ``eᵀ P⁻¹ e`` of a 2-D position is χ²(2) distributed, mean 2,
when the error ``e`` is Gaussian with covariance ``P``; averaged over independent runs
and divided by the dof, the ANEES is 1 for a consistent estimator, above the upper χ²
bound for an over-confident one and below the lower for an over-cautious one.

Episode metrics (:func:`lane_changes`, :func:`closest_approach`) describe the driving itself
(what ``gtpslam episode`` prints), not an estimate.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from gtpslam_env.angles import wrap_angle
from gtpslam_env.log import EpisodeLog
from gtpslam_env.sensors import relative_position


class HasTrajectories(Protocol):
    states: np.ndarray  # (N, K+1, 3)
    landmarks: np.ndarray | None  # (M, 2), the problem's landmarks


POSITION_DOF = 2  # a planar position (vehicle or landmark)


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


def nees(estimate: Any, log: EpisodeLog, observer: int | None = None) -> dict[str, Any]:
    """Normalised estimation error squared of ``estimate`` (of ``log.problem(observer)``),
    from its world-frame ``estimate.covariances``, against ``log``'s ground truth.

    A vehicle's position NEES at a step is ``eᵀ P⁻¹ e`` with ``e`` the estimated minus the
    true position and ``P`` the 2×2 position block of ``covariances.states``; a landmark's
    likewise with ``covariances.landmarks`` (both 2-dof: mean 2 if consistent). Vehicles
    are scored on the steps :func:`rmse` scores (:func:`scored_mask`); entries whose block
    holds NaN (the estimator has no covariance there) are skipped. Returns a dict with

    - ``position``: the mean position NEES over every scored (vehicle, step) with a
      covariance; ``ego_position``: the same for the observer; ``vehicle_position``: a
      list per vehicle (NaN for a vehicle with none); ``position_steps``: the ``(N, K+1)``
      per-step values (NaN where not scored or skipped); ``position_count``: the entries
      averaged;
    - ``landmark``: the mean landmark NEES over the problem's landmarks with a covariance,
      ``landmark_values`` ``(M,)``, ``landmark_count``;
    - ``dof``: 2; ``reason``: ``""``, or why a value is NaN: the estimate carries no
      covariances, a scored block is not positive definite (then that value is NaN: a
      broken covariance is not averaged over), or no entry has a covariance.
    """
    nan = float("nan")
    cov = getattr(estimate, "covariances", None)
    n, k1 = log.states.shape[:2]
    ids = log.measured_landmarks(int(log.config["observer"] if observer is None else observer))
    empty = {
        "position": nan,
        "ego_position": nan,
        "vehicle_position": [nan] * n,
        "position_steps": np.full((n, k1), nan),
        "position_count": 0,
        "landmark": nan,
        "landmark_values": np.full(ids.size, nan),
        "landmark_count": 0,
        "dof": POSITION_DOF,
    }
    if cov is None:
        return {**empty, "reason": "the estimate carries no covariances"}
    observer = int(log.config["observer"] if observer is None else observer)
    states = np.asarray(estimate.states, dtype=float)
    p_states = np.asarray(cov.states, dtype=float)
    if states.shape != log.states.shape or p_states.shape != (n, k1, 3, 3):
        raise ValueError(
            f"estimate.states {states.shape} / covariances.states {p_states.shape} do not fit the log's "
            f"states {log.states.shape} (expected covariances.states {(n, k1, 3, 3)})"
        )
    reasons: list[str] = []
    steps, bad = _nees_blocks(states[..., :2] - log.states[..., :2], p_states[..., :2, :2], scored_mask(log))
    finite = np.isfinite(steps)
    sums = np.where(finite, steps, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_vehicle = sums / finite.sum(axis=1)
    count = int(finite.sum())
    position = float(sums.sum() / count) if count else nan
    ego = float(per_vehicle[observer])
    vehicle = [float(v) for v in per_vehicle]
    if bad:
        reasons.append(f"{bad} scored vehicle position covariances are not positive definite")
        position, ego, vehicle = nan, nan, [nan] * n
    elif not count:
        reasons.append("no scored vehicle position has a covariance")
    landmark, lm_values, lm_count = nan, np.full(ids.size, nan), 0
    if ids.size and estimate.landmarks is not None:
        p_lms = np.asarray(cov.landmarks, dtype=float)
        est_lm = np.asarray(estimate.landmarks, dtype=float)
        if p_lms.shape != (ids.size, 2, 2) or est_lm.shape != (ids.size, 2):
            raise ValueError(
                f"estimate.landmarks {est_lm.shape} / covariances.landmarks {p_lms.shape} do not fit the "
                f"{ids.size} landmarks observer {observer} measured (expected {(ids.size, 2)} / {(ids.size, 2, 2)})"
            )
        lm_values, lm_bad = _nees_blocks(est_lm - log.landmarks[ids], p_lms, np.ones(ids.size, dtype=bool))
        lm_count = int(np.isfinite(lm_values).sum())
        if lm_bad:
            reasons.append(f"{lm_bad} landmark covariances are not positive definite")
        elif lm_count:
            landmark = float(lm_values[np.isfinite(lm_values)].mean())
        else:
            reasons.append("no landmark has a covariance")
    return {
        **empty,
        "position": position,
        "ego_position": ego,
        "vehicle_position": vehicle,
        "position_steps": steps,
        "position_count": count,
        "landmark": landmark,
        "landmark_values": lm_values,
        "landmark_count": lm_count,
        "reason": "; ".join(reasons),
    }


def _nees_blocks(errors: np.ndarray, covs: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, int]:
    """``eᵀ P⁻¹ e`` per entry of ``errors`` ``(..., 2)`` / ``covs`` ``(..., 2, 2)`` where ``mask`` and the
    block is finite (else NaN), and the number of masked finite blocks that are not positive definite."""
    out = np.full(mask.shape, np.nan)
    use = mask & np.all(np.isfinite(covs), axis=(-1, -2))
    if not use.any():
        return out, 0
    p = covs[use]
    p = 0.5 * (p + np.swapaxes(p, -1, -2))
    pd = np.linalg.eigvalsh(p)[:, 0] > 0.0
    e = errors[use]
    values = np.full(len(p), np.nan)
    if pd.any():
        values[pd] = np.einsum("mi,mi->m", e[pd], np.linalg.solve(p[pd], e[pd][..., None])[..., 0])
    out[use] = values
    return out, int((~pd).sum())


@dataclass(frozen=True)
class ANEES:
    """The average NEES over runs, divided by the dof (1 if consistent), with its two-sided χ² bounds.

    ``runs``: the finite per-run values averaged; ``low``/``high``: the bounds of
    :func:`anees_bounds` for that many runs (NaN without runs).
    """

    value: float
    low: float
    high: float
    runs: int
    dof: int
    confidence: float

    @property
    def inside(self) -> bool:
        """Whether the ANEES lies within its bounds (False without runs)."""
        return bool(self.low <= self.value <= self.high)


def anees_bounds(runs: int, dof: int = POSITION_DOF, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided ``confidence`` bounds of the ANEES of ``runs`` independent runs of a ``dof``-dof NEES:
    ``χ²_{(1∓c)/2}(runs·dof) / (runs·dof)``, from ``ANEES · runs·dof ~ χ²(runs·dof)``.

    Exact when each run contributes one NEES value (one step). A run's value averaged over
    steps (:func:`nees`) has the same mean and a variance no larger than one χ²(dof) draw's
    (the steps' errors are correlated: equal only when fully so), so for it these bounds
    are conservative (at least as wide as its true spread)."""
    if isinstance(runs, bool) or not isinstance(runs, (int, np.integer)) or runs < 1:
        raise ValueError(f"runs = {runs!r} is invalid: expected an integer >= 1")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence = {confidence!r} is invalid: expected a number in (0, 1)")
    from scipy.stats import chi2

    total = int(runs) * int(dof)
    tail = 0.5 * (1.0 - confidence)
    return float(chi2.ppf(tail, total) / total), float(chi2.ppf(1.0 - tail, total) / total)


def anees(values: Any, dof: int = POSITION_DOF, confidence: float = 0.95) -> ANEES:
    """The ANEES of per-run NEES ``values`` (e.g. ``nees(...)["position"]`` of each run, mean
    ``dof`` if consistent): their mean over the finite ones divided by ``dof``, with the
    two-sided ``confidence`` χ² bounds for that many runs (:func:`anees_bounds`)."""
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if not v.size:
        nan = float("nan")
        return ANEES(nan, nan, nan, 0, int(dof), float(confidence))
    low, high = anees_bounds(int(v.size), dof, confidence)
    return ANEES(float(v.mean() / dof), low, high, int(v.size), int(dof), float(confidence))


# --- episode metrics ----------------------------------------------------------------------


def lane_changes(y: np.ndarray, centers: np.ndarray, start_lane: int, settle: float = 1.0) -> int:
    """Lane changes along lateral positions ``y``: arrivals within ``settle`` [m] of another lane's centre."""
    lane, count = int(start_lane), 0
    for value in y.tolist():
        near = np.flatnonzero(np.abs(centers - value) < settle)
        if near.size and int(near[0]) != lane:
            lane, count = int(near[0]), count + 1
    return count


def closest_approach(
    states: np.ndarray, finish_steps: np.ndarray, vehicle: int | None = None
) -> tuple[float, int, int, int]:
    """Smallest distance between two vehicles' centres while both drove: ``(d, i, j, step)``
    (``(inf, -1, -1, -1)`` without a pair). ``vehicle``: only the pairs with that vehicle."""
    best = (float("inf"), -1, -1, -1)
    last = states.shape[1] - 1
    for i in range(states.shape[0]):
        for j in range(i + 1, states.shape[0]):
            if vehicle is not None and vehicle not in (i, j):
                continue
            end = min(
                last if finish_steps[i] < 0 else finish_steps[i], last if finish_steps[j] < 0 else finish_steps[j]
            )
            d = np.hypot(*(states[i, : end + 1, :2] - states[j, : end + 1, :2]).T)
            k = int(np.argmin(d))
            if d[k] < best[0]:
                best = (float(d[k]), i, j, k)
    return best
