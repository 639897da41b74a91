"""One experiment of the Monte Carlo study: play a Nash episode at noise level σ, run
every estimator on its log, and return one row per estimator.

An experiment's seed is derived from (base seed, σ, run) alone, so results do not
depend on the worker count, the backend or the order in which runs finish.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass, field
from typing import Any

import numpy as np

METRIC_COLUMNS = ("position", "ego_position", "heading", "landmark", "landmarks_measured")
DIAGNOSTIC_COLUMNS = ("wall_time", "lm_iterations", "ibr_rounds", "converged", "potential")
ROW_COLUMNS = (
    "noise_std",
    "run",
    "seed",
    "estimator",
    "status",
    *METRIC_COLUMNS,
    *DIAGNOSTIC_COLUMNS,
    "vehicles_ended_early",
    "error",
)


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
    key: str = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "key", experiment_key(self.noise_std, self.run))


def experiment_key(noise_std: float, run: int) -> str:
    return f"sigma{noise_std:.4f}_run{run:04d}"


def run_experiment(exp: Experiment) -> dict[str, Any]:
    """Play the episode and run the estimators; never raises for a failing estimator.

    Returns ``{"key", "rows", "episode_time"}`` with one row (a dict of
    :data:`ROW_COLUMNS`) per estimator; a failure is a row with status ``"failed"``
    and its error.
    """
    import agents
    import estimators
    from gtpslam_env.metrics import rmse

    base = {"noise_std": exp.noise_std, "run": exp.run, "seed": exp.seed}
    start = time.perf_counter()
    try:
        log = agents.play_episode(config=exp.config, seed=exp.seed)
    except Exception as exc:  # the episode itself failed: every estimator's row says why
        err = _error(exc)
        rows = [_failed(base, label, err) for label, _, _ in exp.estimators]
        return {"key": exp.key, "rows": rows, "episode_time": time.perf_counter() - start}
    episode_time = time.perf_counter() - start
    problem = log.problem()
    ended_early = int(log.ended_early.sum())  # crashed or left the road: flagged in every row
    rows = []
    for label, name, options in exp.estimators:
        try:
            estimate = estimators.make(name, **options).estimate(problem)
            metrics = rmse(estimate, log)
            d = estimate.diagnostics
            rows.append(
                {
                    **base,
                    "estimator": label,
                    "status": "ok" if d.converged else "not-converged",
                    **{c: metrics[c] for c in METRIC_COLUMNS},
                    "wall_time": d.wall_time,
                    "lm_iterations": d.lm_iterations,
                    "ibr_rounds": d.ibr_rounds,
                    "converged": bool(d.converged),
                    "potential": d.potential,
                    "vehicles_ended_early": ended_early,
                    "error": "",
                }
            )
        except Exception as exc:
            rows.append({**_failed(base, label, _error(exc)), "vehicles_ended_early": ended_early})
    return {"key": exp.key, "rows": rows, "episode_time": episode_time}


def crashed_result(exp: Experiment, error: str) -> dict[str, Any]:
    """The record of an experiment whose process died: every estimator's row failed."""
    base = {"noise_std": exp.noise_std, "run": exp.run, "seed": exp.seed}
    return {
        "key": exp.key,
        "rows": [_failed(base, label, error) for label, _, _ in exp.estimators],
        "episode_time": 0.0,
    }


def _error(exc: BaseException) -> str:
    last = traceback.extract_tb(exc.__traceback__)[-1:] if exc.__traceback__ else []
    where = f" (at {last[0].filename.rsplit('/', 1)[-1]}:{last[0].lineno})" if last else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _failed(base: dict[str, Any], label: str, error: str) -> dict[str, Any]:
    row = {c: float("nan") for c in ROW_COLUMNS}
    row.update(base, estimator=label, status="failed", error=error, converged=False)
    row.update(lm_iterations=0, ibr_rounds=0, landmarks_measured=0, vehicles_ended_early=0)
    return row
