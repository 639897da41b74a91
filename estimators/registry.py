"""The estimator registry: the built-ins and every plugin installed under the entry-point
group ``gtpslam_env.estimators``.

A plugin package registers a factory (a class or function taking the options as
keyword arguments and returning an :class:`~estimators.base.Estimator`)::

    [project.entry-points."gtpslam_env.estimators"]
    dead-reckoning = "my_package.module:DeadReckoning"

The object the factory returns needs only a callable ``estimate(problem)``; :func:`make`
gives it ``name`` (the registered name) and ``options`` (``{}``) if it has none.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from importlib.metadata import entry_points
from typing import Any

from estimators.base import Estimator, EstimatorError, contract_violation

ENTRY_POINT_GROUP = "gtpslam_env.estimators"

# Built-ins, imported only when asked for (GTSAM loads lazily).
BUILTINS: dict[str, str] = {
    "gtp-slam": "estimators.gtp_slam:GTPSLAM",
    "potential": "estimators.potential:PotentialSolve",
    "bundle-adjustment": "estimators.bundle_adjustment:BundleAdjustment",
    "prediction": "estimators.prediction:Prediction",
    "motion-priors": "estimators.motion_priors:MotionPriors",  # the ablation: gtp-slam without interactions
    "gtp-slam-inverse": "estimators.gtp_slam_inverse:GTPSLAMInverse",
    "oracle-objectives": "estimators.oracle_objectives:OracleObjectives",  # ORACLE: reads the truth (reads_truth)
}

# Online built-ins (estimators.online); plugins register under ONLINE_ENTRY_POINT_GROUP.
ONLINE_BUILTINS: dict[str, str] = {
    "gtp-slam-online": "estimators.gtp_slam_online:GTPSLAMOnline",
    "bundle-adjustment-online": "estimators.bundle_adjustment_online:BundleAdjustmentOnline",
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
    """Create the estimator ``name`` with ``options``.

    Returns the factory's object, with ``name`` set to ``name`` and ``options`` to ``{}``
    where it has none of its own. :class:`EstimatorError` if the factory does not take
    the options or its object has no callable ``estimate`` (the message says which).
    """
    est = _construct("estimator", name, factory(name), options, contract_violation)
    missing = {attr: default for attr, default in (("name", name), ("options", {})) if not hasattr(est, attr)}
    try:
        for attr, default in missing.items():
            setattr(est, attr, default)
    except (AttributeError, TypeError):  # __slots__, a frozen dataclass, ...: wrap it instead
        return _Named(est, **missing)
    return est


def _construct(
    kind: str, name: str, make_one: Callable[..., Any], options: dict[str, Any], violation: Callable[[Any], str | None]
) -> Any:
    """``make_one(**options)``; :class:`EstimatorError` if it does not take the options or its
    object breaks the contract ``violation`` checks (the message names the ``kind`` and ``name``)."""
    try:
        est = make_one(**options)
    except TypeError as exc:
        if not options or _accepts(make_one, options):
            raise
        raise EstimatorError(f"{kind} {name!r} does not take the options {', '.join(sorted(options))}: {exc}") from exc
    problem = violation(est)
    if problem is not None:
        raise EstimatorError(f"{kind} {name!r}: {problem}")
    return est


def _accepts(make_one: Callable[..., Any], options: dict[str, Any]) -> bool:
    try:
        inspect.signature(make_one).bind(**options)
    except (TypeError, ValueError):
        return False
    return True


class _Named:
    """A plugin object that cannot take attributes, with the default ``name``/``options`` added."""

    def __init__(self, inner: Any, **defaults: Any) -> None:
        self._inner = inner
        self.name = defaults.get("name", getattr(inner, "name", None))
        self.options = defaults.get("options", getattr(inner, "options", None))

    def estimate(self, problem):
        return self._inner.estimate(problem)

    def __getattr__(self, attr: str) -> Any:
        return getattr(self._inner, attr)

    def __repr__(self) -> str:
        return repr(self._inner)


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


# --- online estimators (estimators.online) -------------------------------------------


def _online_plugins() -> dict[str, Any]:
    from estimators.online import ONLINE_ENTRY_POINT_GROUP

    return {ep.name: ep for ep in entry_points(group=ONLINE_ENTRY_POINT_GROUP)}


_online_registered: dict[str, Callable[..., Any]] = {}


def register_online(name: str, factory: Callable[..., Any]) -> None:
    """Register the online estimator ``factory`` under ``name`` for this process (entry points
    need no call); like :func:`register`, a built-in cannot be replaced."""
    if not isinstance(name, str) or not name:
        raise EstimatorError(f"an online estimator name must be a non-empty string, got {name!r}")
    if name in ONLINE_BUILTINS:
        raise EstimatorError(f"{name!r} is a built-in online estimator and cannot be replaced")
    _online_registered[name] = factory


def online_names() -> list[str]:
    """Every available online estimator: the built-ins first, then plugins and process-local
    registrations (:func:`register_online`) in name order."""
    extra = (set(_online_plugins()) | set(_online_registered)) - set(ONLINE_BUILTINS)
    return list(ONLINE_BUILTINS) + sorted(extra)


def make_online(name: str, **options: Any) -> Any:
    """Create the online estimator ``name`` (:mod:`estimators.online`) with ``options``.

    :class:`EstimatorError` if there is none of that name, it does not take the options,
    or its object lacks ``start``/``update``/``current`` (the message says which).
    """
    from estimators.online import online_contract_violation

    if name in ONLINE_BUILTINS:
        module, attr = ONLINE_BUILTINS[name].split(":")
        make_one = getattr(importlib.import_module(module), attr)
    elif name in _online_registered:
        make_one = _online_registered[name]
    else:
        plugin = _online_plugins().get(name)
        if plugin is None:
            hint = " (a batch estimator: use estimators.make)" if name in names() else ""
            raise EstimatorError(f"unknown online estimator {name!r}{hint}; available: {', '.join(online_names())}")
        try:
            make_one = plugin.load()
        except Exception as exc:
            raise EstimatorError(f"online estimator plugin {name!r} ({plugin.value}) failed to load: {exc}") from exc
    est = _construct("online estimator", name, make_one, options, online_contract_violation)
    for attr, default in (("name", name), ("options", {})):
        if not hasattr(est, attr):
            try:
                setattr(est, attr, default)
            except (AttributeError, TypeError):
                pass
    return est
