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
        try:
            import estimators
        except ImportError as exc:
            raise ConfigError(
                f"config['estimator'] = {name!r} needs the 'estimators' package, which cannot be imported: {exc}"
            ) from exc
        registered = getattr(estimators, "names", None)
        if registered is None or not hasattr(estimators, "make"):
            raise ConfigError(
                f"config['estimator'] = {name!r}: the installed 'estimators' package has no names()/make(); "
                "expected the estimator registry"
            )
        known = list(registered())
        if name not in known:
            raise ConfigError(
                f"config['estimator'] = {name!r} is not a registered estimator: expected None or one of "
                + ", ".join(repr(n) for n in known)
            )
        self.name = name
        self.estimator = estimators.make(name, **dict(options or {}))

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
