"""The estimator registry: the built-ins and every plugin installed under the entry-point
group ``gtpslam_env.estimators``.

A plugin package registers a factory (a class or function taking the options as
keyword arguments and returning an :class:`~estimators.base.Estimator`)::

    [project.entry-points."gtpslam_env.estimators"]
    dead-reckoning = "my_package.module:DeadReckoning"
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

from estimators.base import Estimator, EstimatorError

ENTRY_POINT_GROUP = "gtpslam_env.estimators"

# Built-ins, imported only when asked for (GTSAM loads lazily).
BUILTINS: dict[str, str] = {
    "gtp-slam": "estimators.gtp_slam:GTPSLAM",
    "potential": "estimators.potential:PotentialSolve",
    "bundle-adjustment": "estimators.bundle_adjustment:BundleAdjustment",
    "prediction": "estimators.prediction:Prediction",
}

_registered: dict[str, Callable[..., Estimator]] = {}


def register(name: str, factory: Callable[..., Estimator]) -> None:
    """Register ``factory`` under ``name`` for this process (entry points need no call)."""
    if not isinstance(name, str) or not name:
        raise EstimatorError(f"an estimator name must be a non-empty string, got {name!r}")
    if name in BUILTINS:
        raise EstimatorError(f"{name!r} is a built-in estimator and cannot be replaced")
    _registered[name] = factory


def _plugins() -> dict[str, Any]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def names() -> list[str]:
    """Every available estimator: the built-ins first, then plugins in name order."""
    extra = sorted((set(_plugins()) | set(_registered)) - set(BUILTINS))
    return list(BUILTINS) + extra


def factory(name: str) -> Callable[..., Estimator]:
    """The factory registered as ``name``; :class:`EstimatorError` if there is none."""
    if name in BUILTINS:
        module, attr = BUILTINS[name].split(":")
        return getattr(importlib.import_module(module), attr)
    if name in _registered:
        return _registered[name]
    plugin = _plugins().get(name)
    if plugin is None:
        raise EstimatorError(f"unknown estimator {name!r}; available: {', '.join(names())}")
    try:
        return plugin.load()
    except Exception as exc:  # a broken plugin must not look like a missing one
        raise EstimatorError(f"estimator plugin {name!r} ({plugin.value}) failed to load: {exc}") from exc


def make(name: str, **options: Any) -> Estimator:
    """Create the estimator ``name`` with ``options``."""
    est = factory(name)(**options)
    if not isinstance(est, Estimator):
        raise EstimatorError(f"estimator {name!r} returned {type(est).__name__}, which has no estimate(problem) method")
    return est


def parse_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """Parse ``"name:key=value,key=value"`` (values as JSON where they parse, else strings)."""
    import json

    name, _, rest = spec.partition(":")
    options: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise EstimatorError(f"bad estimator option {item!r} in {spec!r}: expected key=value")
        try:
            options[key] = json.loads(value)
        except ValueError:
            options[key] = value
    return name, options
