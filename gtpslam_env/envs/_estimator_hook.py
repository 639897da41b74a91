"""Run the configured estimator on a finished episode (``config["estimator"]``).

The ``estimators`` package is found lazily: nothing is imported unless an estimator is
configured, and an unknown name fails when the environment is built, not at the end of
an episode.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from gtpslam_env.config import ConfigError
from gtpslam_env.log import EpisodeLog


class EstimatorHook:
    """``hook(log)``: the estimate of ``log.problem()`` by the named estimator, scored by
    :func:`gtpslam_env.metrics.rmse` against the log's ground truth."""

    def __init__(self, name: str, options: Mapping[str, Any] | None = None) -> None:
        import estimators

        try:
            self.estimator = estimators.make(name, **dict(options or {}))
        except estimators.EstimatorError as exc:
            raise ConfigError(f"config['estimator'] = {name!r} with estimator_options {options!r}: {exc}") from exc
        self.name = name

    def __call__(self, log: EpisodeLog) -> Any:
        from gtpslam_env import metrics

        estimate = self.estimator.estimate(log.problem())
        return metrics.rmse(estimate, log)


def make_estimator_hook(config: Mapping[str, Any]) -> EstimatorHook | None:
    """The hook of ``config["estimator"]`` (``None`` when no estimator is configured)."""
    name = config["estimator"]
    if name is None:
        return None
    return EstimatorHook(name, config["estimator_options"])
