"""Run the configured estimator on a finished episode (``config["estimator"]``).

The ``estimators`` package is found lazily: nothing is imported unless an estimator is
configured, and an unknown name fails when the environment is built, not at the end of
an episode. The estimator runs through :func:`estimators.run`, so an oracle
(``reads_truth``, e.g. ``"oracle-objectives"``) is handed the log's oracle problem and an
online estimator replays the log step by step.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from gtpslam_env.config import ConfigError
from gtpslam_env.log import EpisodeLog


class EstimatorHook:
    """``hook(log)``: :func:`estimators.run` of the named estimator on ``log``, scored by
    :func:`gtpslam_env.metrics.rmse` against the log's ground truth (with ``reads_truth``:
    whether the estimator read the truth)."""

    def __init__(self, name: str, options: Mapping[str, Any] | None = None) -> None:
        import estimators

        try:
            self.estimator = estimators.make(name, **dict(options or {}))
        except estimators.EstimatorError as exc:
            raise ConfigError(f"config['estimator'] = {name!r} with estimator_options {options!r}: {exc}") from exc
        self.name = name

    def __call__(self, log: EpisodeLog) -> Any:
        import estimators
        from gtpslam_env import metrics

        run = estimators.run(self.estimator, log)
        return {**metrics.rmse(run.estimate, log), "reads_truth": run.reads_truth}


def make_estimator_hook(config: Mapping[str, Any]) -> EstimatorHook | None:
    """The hook of ``config["estimator"]`` (``None`` when no estimator is configured)."""
    name = config["estimator"]
    if name is None:
        return None
    return EstimatorHook(name, config["estimator_options"])
