"""One experiment of the Monte Carlo study: play a Nash episode at noise level σ, run
every estimator on its log (:func:`estimators.run`), and return one row per estimator.

An online estimator runs like a batch one: :func:`estimators.run` replays the log step by
step; its row holds the final estimate's RMSE in the usual metric columns, plus
:data:`ONLINE_COLUMNS` (NaN for a batch estimator). An oracle (``reads_truth``) is handed
the log's oracle problem by :func:`estimators.run`.

An experiment's seed is derived from (base seed, σ, run) alone, so results do not
depend on the worker count, the backend or the order in which runs finish.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gtpslam_env.benchmark.presets import DRIVERS

METRIC_COLUMNS = ("position", "ego_position", "heading", "landmark", "landmarks_measured")
# metrics.rpe over rpe_delta steps: translation [m] and heading [rad] RMSE of the relative motion
RPE_COLUMNS = ("rpe_position", "rpe_heading", "rpe_delta")
DIAGNOSTIC_COLUMNS = ("wall_time", "lm_iterations", "ibr_rounds", "converged", "potential")
# consistency (metrics.nees) of an estimate with covariances, else NaN; nees_note: why a NEES is NaN
# though the estimate has covariances (not positive definite, ...), or ""
NEES_COLUMNS = ("nees_position", "nees_landmark", "covariance_time", "nees_note")
# objective recovery (estimators that report diagnostics.extra["objectives"], and the oracle, told
# the truth): lane-offset RMSE [m] over the non-ego drivers, and the weight error as the cosine
# distance between the true and estimated weight vectors (Peters et al., RSS 2021); "_prior" is the
# nominal objectives' (what GTP-SLAM is told), the same in every row of an episode
RECOVERY_COLUMNS = ("lane_offset_rmse", "weight_cosine", "lane_offset_prior_rmse", "weight_cosine_prior")
# online estimators only (NaN for batch ones): the RMSE of the filtered trajectory (row k the estimate of
# x_k right after step k's update, gtpslam_env.metrics.rmse), the per-step update latency [s] (median and
# 95th percentile over the episode's K+1 updates) and the number of updates that did not converge
ONLINE_COLUMNS = (
    "filtered_position",
    "filtered_ego_position",
    "filtered_heading",
    "latency_median",
    "latency_p95",
    "failed_updates",
)
ROW_COLUMNS = (
    "noise_std",
    "run",
    "seed",
    "estimator",
    "status",
    *METRIC_COLUMNS,
    *RPE_COLUMNS,
    *DIAGNOSTIC_COLUMNS,
    *RECOVERY_COLUMNS,
    *ONLINE_COLUMNS,
    "scored_steps",
    "vehicles_ended_early",
    *NEES_COLUMNS,
    "error",
)
START_PREFIX = "start_dx_"  # start_dx_<j>: signed along-road start error of non-ego vehicle j [m]


def experiment_seed(base_seed: int, noise_std: float, run: int) -> int:
    """The episode seed of run ``run`` at level ``noise_std``: a function of these three alone."""
    sigma_key = int(round(float(noise_std) * 1_000_000))
    return int(np.random.SeedSequence([int(base_seed), sigma_key, int(run)]).generate_state(1)[0])


@dataclass(frozen=True)
class Experiment:
    """What one worker runs: an episode and the estimators to apply to it."""

    noise_std: float
    run: int
    seed: int
    config: dict[str, Any]  # overrides of the environment config (noise_std included)
    estimators: tuple[tuple[str, str, dict[str, Any]], ...]  # (label, registered name, options)
    drivers: str = DRIVERS[0]  # how the episode's vehicles are driven (agents.play_episode)
    rpe_delta: int = 1  # the step offset of the relative pose error (metrics.rpe)
    key: str = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "key", experiment_key(self.noise_std, self.run))


def experiment_key(noise_std: float, run: int) -> str:
    return f"sigma{noise_std:.4f}_run{run:04d}"


def start_columns(n_vehicles: int, observer: int) -> tuple[str, ...]:
    """The start-error columns of an episode: ``start_dx_<j>`` for every vehicle ``j`` but the observer."""
    return tuple(f"{START_PREFIX}{j}" for j in range(n_vehicles) if j != observer)


def true_objectives(log) -> tuple[np.ndarray, np.ndarray]:
    """The drivers' true objectives relative to the told ones: lane offsets ``(N,)`` [m] (mean
    target difference) and log-scales ``(N, 3)`` of σ_lane, σ_heading, σ_control (true / told)."""
    t, g = log.true_game, log.nominal_game
    offsets = np.mean(np.asarray(t.lane_targets) - np.asarray(g.lane_targets), axis=1)
    from gtpslam_env.game import WEIGHT_FIELDS

    logs = np.log(np.stack([np.asarray(getattr(t, a)) / np.asarray(getattr(g, a)) for a in WEIGHT_FIELDS], axis=1))
    return offsets, logs


def weight_cosine_distance(true_log_scales: np.ndarray, log_scales: np.ndarray) -> np.ndarray:
    """Per driver, ``1 − cos`` of the angle between the true and estimated weight vectors, each
    the precisions ``(1/σ_lane², 1/σ_heading², 1/σ_control²)`` relative to the told ones
    (``exp(−2 s)``: raw precisions would be dominated by σ_control's). Scale-free, as the
    weights' common scale is not identifiable (Peters et al., RSS 2021)."""
    a, b = np.exp(-2.0 * np.asarray(true_log_scales)), np.exp(-2.0 * np.asarray(log_scales))
    cosine = np.sum(a * b, axis=-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
    return np.clip(1.0 - cosine, 0.0, 2.0) + 0.0  # rounding can give 1 − cos < 0, and clip keeps -0.0


def recovery(log, estimate, reads_truth: bool) -> dict[str, float]:
    """The :data:`RECOVERY_COLUMNS` of ``estimate`` over the non-ego drivers of ``log``."""
    offsets, logs = true_objectives(log)
    others = [j for j in range(log.n_vehicles) if j != int(log.config["observer"])]
    b, s = offsets[others], logs[others]
    out = {
        "lane_offset_prior_rmse": float(np.sqrt(np.mean(b**2))),
        "weight_cosine_prior": float(np.mean(weight_cosine_distance(s, np.zeros_like(s)))),
        "lane_offset_rmse": float("nan"),
        "weight_cosine": float("nan"),
    }
    reported = estimate.diagnostics.extra.get("objectives") if estimate.diagnostics.extra else None
    if reads_truth:  # told the true objectives
        out.update(lane_offset_rmse=0.0, weight_cosine=0.0)
    elif reported is not None:
        b_hat = np.array([reported[j]["lane_offset"] for j in others], dtype=float)
        s_hat = np.array([reported[j]["log_weights"] for j in others], dtype=float)
        out["lane_offset_rmse"] = float(np.sqrt(np.mean((b_hat - b) ** 2)))
        out["weight_cosine"] = float(np.mean(weight_cosine_distance(s, s_hat)))
    return out


def run_experiment(exp: Experiment) -> dict[str, Any]:
    """Play the episode and run the estimators; never raises for a failing estimator.

    Returns ``{"key", "rows", "episode_time", "total_time", "cpu_time", "start_time"}`` with one row (a dict of
    :data:`ROW_COLUMNS` and the :func:`start_columns`) per estimator; a failure is a
    row with status ``"failed"`` and its error. ``start_dx_<j>`` is the estimate's
    initial x of vehicle ``j`` minus the true one (along the road, [m], signed);
    ``scored_steps`` the steps ``metrics.rmse`` scored, where it reports them (else NaN);
    ``rpe_position`` [m] and ``rpe_heading`` [rad] ``metrics.rpe`` over ``rpe_delta`` steps;
    the :data:`NEES_COLUMNS` from :func:`nees_cells`.
    An online estimator's row also fills :data:`ONLINE_COLUMNS` (:func:`online_cells`).

    Timing (the record's, not the rows'; :mod:`~gtpslam_env.benchmark.timing` sums them):
    ``episode_time`` [s] the episode's wall time, ``total_time`` [s] the whole call's,
    ``cpu_time`` [s] its CPU time (``time.process_time``) and ``start_time`` [s] the wall time of
    :func:`warm_up`, which the first call in a process runs (0 in later calls); the estimators'
    own wall times are in their rows.
    """
    started, cpu = time.perf_counter(), time.process_time()
    try:
        start_time = warm_up()
    except Exception:  # a broken environment: the episode below fails and its rows say why
        start_time = time.perf_counter() - started
    record = _run(exp)
    return {
        **record,
        "total_time": time.perf_counter() - started,
        "cpu_time": time.process_time() - cpu,
        "start_time": start_time,
    }


_WARM = False  # whether this process has run warm_up


def warm_up() -> float:
    """Load what every experiment needs, once per process: the agents, the estimators, the
    metrics, and the environment (highway-env; an episode's first reset loads the compiled
    kernels from numba's cache). Returns its wall time [s] the first time, 0.0 after.

    It runs nothing that an experiment reads back (a reset of a default environment whose
    episode is discarded), so results do not depend on it; it only moves a worker's start-up
    cost out of its first episode's ``episode_time``."""
    global _WARM
    if _WARM:
        return 0.0
    _WARM = True  # once, even if it fails
    start = time.perf_counter()
    import agents  # noqa: F401
    import estimators  # noqa: F401
    import gtpslam_env
    import gtpslam_env.metrics  # noqa: F401

    env = gtpslam_env.parallel_env()
    try:
        env.reset(seed=0)
    finally:
        env.close()
    return time.perf_counter() - start


def _run(exp: Experiment) -> dict[str, Any]:
    import agents
    import estimators
    from gtpslam_env.metrics import rmse, rpe

    base = {"noise_std": exp.noise_std, "run": exp.run, "seed": exp.seed}
    start = time.perf_counter()
    try:
        log = agents.play_episode(config=exp.config, seed=exp.seed, drivers=exp.drivers)
    except Exception as exc:  # the episode itself failed: every estimator's row says why
        err = _error(exc)
        rows = [_failed(base, label, err) for label, _, _ in exp.estimators]
        return {"key": exp.key, "rows": rows, "episode_time": time.perf_counter() - start}
    episode_time = time.perf_counter() - start
    ended_early = int(log.ended_early.sum())  # crashed or left the road: flagged in every row
    observer = int(log.config["observer"])
    others = [j for j in range(log.n_vehicles) if j != observer]
    columns = start_columns(log.n_vehicles, observer)
    rows = []
    for label, name, options in exp.estimators:
        try:
            run = estimators.run(estimators.make(name, **options), log)
            estimate = run.estimate
            cells = online_cells(run.online, log) if run.online is not None else dict.fromkeys(ONLINE_COLUMNS, np.nan)
            metrics = rmse(estimate, log)
            relative = rpe(estimate, log, delta=exp.rpe_delta)
            start_dx = np.asarray(estimate.states, dtype=float)[others, 0, 0] - log.states[others, 0, 0]
            d = estimate.diagnostics
            rows.append(
                {
                    **base,
                    "estimator": label,
                    "status": "ok" if d.converged else "not-converged",
                    **{c: metrics[c] for c in METRIC_COLUMNS},
                    "rpe_position": relative["position"],
                    "rpe_heading": relative["heading"],
                    "rpe_delta": exp.rpe_delta,
                    "wall_time": d.wall_time,
                    "lm_iterations": d.lm_iterations,
                    "ibr_rounds": d.ibr_rounds,
                    "converged": bool(d.converged),
                    "potential": d.potential,
                    **recovery(log, estimate, run.reads_truth),
                    **cells,
                    "scored_steps": _scored_steps(metrics),
                    "vehicles_ended_early": ended_early,
                    **nees_cells(estimate, log),
                    "error": "",
                    **{c: float(v) for c, v in zip(columns, start_dx, strict=True)},
                }
            )
        except Exception as exc:
            failed = _failed(base, label, _error(exc))
            rows.append({**failed, "vehicles_ended_early": ended_early, **dict.fromkeys(columns, float("nan"))})
    return {"key": exp.key, "rows": rows, "episode_time": episode_time}


def nees_cells(estimate: Any, log: Any) -> dict[str, Any]:
    """The :data:`NEES_COLUMNS` of a row: ``metrics.nees``'s mean position and landmark NEES of
    an estimate that carries covariances (NaN without), the ``covariance_time`` [s] its
    diagnostics report (NaN if none), and ``nees_note``: why a NEES is NaN although there are
    covariances (the estimator's ``covariance_issue`` and ``nees``'s reason), or ``""``.
    Never raises: a NEES that cannot be computed is NaN with the error in the note."""
    from gtpslam_env.metrics import nees

    extra = getattr(getattr(estimate, "diagnostics", None), "extra", None) or {}
    cells = {
        "nees_position": float("nan"),
        "nees_landmark": float("nan"),
        "covariance_time": float(extra.get("covariance_time", float("nan"))),
        "nees_note": "",
    }
    if getattr(estimate, "covariances", None) is None:
        return cells
    try:
        m = nees(estimate, log)
    except Exception as exc:
        return {**cells, "nees_note": f"NEES not computed: {_error(exc)}"}
    notes = [n for n in (str(extra.get("covariance_issue", "")), m["reason"]) if n]
    return {**cells, "nees_position": m["position"], "nees_landmark": m["landmark"], "nees_note": "; ".join(notes)}


@dataclass(frozen=True)
class _Trajectories:
    states: np.ndarray
    landmarks: None = None


def online_cells(run: Any, log: Any) -> dict[str, float]:
    """The :data:`ONLINE_COLUMNS` of an :class:`~estimators.online.OnlineRun` of ``log``:
    :func:`gtpslam_env.metrics.rmse` of the filtered trajectory, the latencies' median and
    95th percentile [s], the count of updates that did not converge."""
    from gtpslam_env.metrics import rmse

    filtered = rmse(_Trajectories(np.asarray(run.filtered, dtype=float)), log)
    latencies = np.asarray(run.latencies, dtype=float)
    return {
        "filtered_position": filtered["position"],
        "filtered_ego_position": filtered["ego_position"],
        "filtered_heading": filtered["heading"],
        "latency_median": float(np.median(latencies)),
        "latency_p95": float(np.percentile(latencies, 95)),
        "failed_updates": float(len(run.estimate.diagnostics.extra.get("failed_updates", ()))),
    }


def crashed_result(exp: Experiment, error: str) -> dict[str, Any]:
    """The record of an experiment whose process died: every estimator's row failed."""
    base = {"noise_std": exp.noise_std, "run": exp.run, "seed": exp.seed}
    return {
        "key": exp.key,
        "rows": [_failed(base, label, error) for label, _, _ in exp.estimators],
        "episode_time": 0.0,
    }


def _scored_steps(metrics: dict[str, Any]) -> float:
    """The steps ``metrics.rmse`` scored (summed over vehicles if it reports them per vehicle), else NaN."""
    value = metrics.get("scored_steps")
    if value is None:
        return float("nan")
    return float(np.sum(value))


def _error(exc: BaseException) -> str:
    last = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
    where = f" (at {last[0].filename.rsplit('/', 1)[-1]}:{last[0].lineno})" if last else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _failed(base: dict[str, Any], label: str, error: str) -> dict[str, Any]:
    row = {c: float("nan") for c in ROW_COLUMNS}
    row.update(base, estimator=label, status="failed", error=error, converged=False)
    row.update(lm_iterations=0, ibr_rounds=0, landmarks_measured=0, vehicles_ended_early=0, nees_note="")
    return row
