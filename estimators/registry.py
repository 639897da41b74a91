"""The estimator registry: one entry per name, each of a kind (``"batch"`` or ``"online"``):
the built-ins and every plugin installed under the entry-point group ``gtpslam_env.estimators``.

A plugin package registers a factory (a class or function taking the options as
keyword arguments and returning an estimator)::

    [project.entry-points."gtpslam_env.estimators"]
    dead-reckoning = "my_package.module:DeadReckoning"

A batch estimator (:class:`~estimators.base.Estimator`) needs only a callable
``estimate(problem)``; an online one (:class:`~estimators.online.OnlineEstimator`)
``start``, ``update`` and ``current``. A plugin's kind is read from what its factory makes
(a factory may say it with a ``kind`` attribute). :func:`make` gives the object ``name``
(the registered name) and ``options`` (``{}``) if it has none. Run one with
:func:`estimators.run`.

The group ``gtpslam_env.online_estimators`` of earlier releases is still read (its entries
are online estimators), with a :class:`DeprecationWarning`: register under
``gtpslam_env.estimators`` instead.
"""

from __future__ import annotations

import importlib
import inspect
import json
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Literal

from estimators.base import EstimatorError, contract_violation, name_options_violation

Kind = Literal["batch", "online"]
KINDS: tuple[str, ...] = ("batch", "online")
ENTRY_POINT_GROUP = "gtpslam_env.estimators"
DEPRECATED_ONLINE_GROUP = "gtpslam_env.online_estimators"  # read for one more release, with a warning


@dataclass(frozen=True)
class Entry:
    """A built-in: its kind and where its factory is (``"module:attr"``, imported when asked for)."""

    kind: Kind
    target: str


# Built-ins, imported only when asked for (GTSAM loads lazily).
BUILTINS: dict[str, Entry] = {
    "gtp-slam": Entry("batch", "estimators.gtp_slam:GTPSLAM"),
    "potential": Entry("batch", "estimators.potential:PotentialSolve"),
    "bundle-adjustment": Entry("batch", "estimators.bundle_adjustment:BundleAdjustment"),
    "prediction": Entry("batch", "estimators.prediction:Prediction"),
    # the game-prior ablation: gtp-slam without its interaction terms
    "motion-priors": Entry("batch", "estimators.motion_priors:MotionPriors"),
    "gtp-slam-inverse": Entry("batch", "estimators.gtp_slam_inverse:GTPSLAMInverse"),
    # ORACLE: reads the truth (reads_truth); estimators.run hands it EpisodeLog.oracle_problem()
    "oracle-objectives": Entry("batch", "estimators.oracle_objectives:OracleObjectives"),
    "gtp-slam-online": Entry("online", "estimators.gtp_slam_online:GTPSLAMOnline"),
    "bundle-adjustment-online": Entry("online", "estimators.bundle_adjustment_online:BundleAdjustmentOnline"),
}

_registered: dict[str, tuple[Kind | None, Callable[..., Any]]] = {}


def register(name: str, factory: Callable[..., Any], *, kind: Kind | None = None) -> None:
    """Register ``factory`` under ``name`` for this process (entry points need no call).

    ``kind`` (``"batch"`` or ``"online"``): what it makes; None: read from the factory
    (see the module docstring). A built-in cannot be replaced."""
    if not isinstance(name, str) or not name:
        raise EstimatorError(f"an estimator name must be a non-empty string, got {name!r}")
    if name in BUILTINS:
        raise EstimatorError(f"{name!r} is a built-in estimator and cannot be replaced")
    if kind is not None and kind not in KINDS:
        raise EstimatorError(f"kind = {kind!r} is invalid: expected one of {', '.join(KINDS)}")
    _registered[name] = (kind, factory)


def _plugins() -> dict[str, tuple[Kind | None, Any]]:
    """Installed plugins by name: those of the old online group, then the current group's (which win)."""
    found: dict[str, tuple[Kind | None, Any]] = {}
    old = list(entry_points(group=DEPRECATED_ONLINE_GROUP))
    if old:
        warnings.warn(
            f"estimator plugins {', '.join(sorted(ep.name for ep in old))} register under the entry-point group "
            f"{DEPRECATED_ONLINE_GROUP!r}, which is deprecated: register them under {ENTRY_POINT_GROUP!r}",
            DeprecationWarning,
            stacklevel=3,
        )
    for ep in old:
        found[ep.name] = ("online", ep)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        found[ep.name] = (None, ep)
    return found


def _check_kind(kind: str | None) -> None:
    if kind is not None and kind not in KINDS:
        raise EstimatorError(f"kind = {kind!r} is invalid: expected None or one of {', '.join(KINDS)}")


def names(kind: Kind | None = None) -> list[str]:
    """Every available estimator (of ``kind``, if given): the built-ins first, then plugins
    and process-local registrations (:func:`register`) in name order.

    Filtering plugins by kind loads them (a plugin that fails to load is left out of a
    filtered list; :func:`make` reports its error)."""
    _check_kind(kind)
    extra = sorted((set(_plugins()) | set(_registered)) - set(BUILTINS))
    every = list(BUILTINS) + extra
    if kind is None:
        return every
    out = []
    for name in every:
        try:
            if kind_of(name) == kind:
                out.append(name)
        except EstimatorError:
            continue
    return out


def _lookup(name: str) -> tuple[Kind | None, Callable[..., Any]]:
    if not isinstance(name, str):
        raise EstimatorError(f"an estimator name must be a string, got {name!r}")
    if name in BUILTINS:
        entry = BUILTINS[name]
        module, attr = entry.target.split(":")
        return entry.kind, getattr(importlib.import_module(module), attr)
    if name in _registered:
        return _registered[name]
    kind, plugin = _plugins().get(name, (None, None))
    if plugin is None:
        raise EstimatorError(f"unknown estimator {name!r}; available: {', '.join(names())}")
    try:
        return kind, plugin.load()
    except Exception as exc:  # a broken plugin must not look like a missing one
        raise EstimatorError(f"estimator plugin {name!r} ({plugin.value}) failed to load: {exc}") from exc


def factory(name: str) -> Callable[..., Any]:
    """The factory registered as ``name``; :class:`EstimatorError` if there is none."""
    return _lookup(name)[1]


def kind_of(name: str) -> Kind:
    """Whether ``name`` is a ``"batch"`` or an ``"online"`` estimator.

    A built-in's kind is in :data:`BUILTINS`; a plugin's is its factory's ``kind`` attribute
    if it has one, else read from the factory (a class with ``estimate`` makes a batch
    estimator, one with ``update`` an online one), else from the object it makes without options."""
    kind, make_one = _lookup(name)
    if kind is None:
        kind = _declared_kind(make_one)
    if kind is None:
        kind = kind_of_object(_construct("estimator", name, make_one, {}, _any_contract))
    return kind


def _declared_kind(make_one: Callable[..., Any]) -> Kind | None:
    declared = getattr(make_one, "kind", None)
    if declared in KINDS:
        return declared
    if callable(getattr(make_one, "estimate", None)):
        return "batch"
    if callable(getattr(make_one, "update", None)):
        return "online"
    return None


def _any_contract(obj: Any) -> str | None:
    """What ``obj`` lacks to be an estimator of either kind (None if it is one): the online
    contract's if it has a ``start``, else the batch one's."""
    from estimators.online import online_contract_violation

    batch = contract_violation(obj)
    if batch is None:
        return None
    online = online_contract_violation(obj)
    if online is None:
        return None
    return online if callable(getattr(obj, "start", None)) else batch


def kind_of_object(obj: Any) -> Kind:
    """``"batch"`` for an object with a callable ``estimate``, ``"online"`` for one with
    ``start``/``update``/``current``; :class:`EstimatorError` saying what it lacks otherwise."""
    from estimators.online import online_contract_violation

    if callable(getattr(obj, "estimate", None)):
        return "batch"
    if online_contract_violation(obj) is None:
        return "online"
    raise EstimatorError(
        f"{type(obj).__name__} is no estimator: {_any_contract(obj)} (a batch estimator has estimate(problem), "
        "an online one start, update and current)"
    )


def make(spec: str, **options: Any) -> Any:
    """Create the estimator ``spec`` (a registered name, or ``"name:key=value,..."`` as the
    command line takes it) with ``options`` (over the spec's own).

    Returns the factory's object, with ``name`` set to the name and ``options`` to ``{}``
    where it has none of its own. :class:`EstimatorError` if there is no estimator of that
    name, the factory does not take the options, or its object breaks the contract of its
    kind (the message says which)."""
    from estimators.online import online_contract_violation

    if not isinstance(spec, str):
        raise EstimatorError(f"an estimator spec must be a string 'name' or 'name:key=value,...', got {spec!r}")
    name, parsed = parse_spec(spec)
    options = {**parsed, **options}
    kind, make_one = _lookup(name)
    if kind is None:
        kind = _declared_kind(make_one)
    if kind is None:
        est = _construct("estimator", name, make_one, options, _any_contract)
        kind = kind_of_object(est)
    else:
        label = "online estimator" if kind == "online" else "estimator"
        violation = online_contract_violation if kind == "online" else contract_violation
        est = _construct(label, name, make_one, options, violation)
    missing = {attr: default for attr, default in (("name", name), ("options", {})) if not hasattr(est, attr)}
    try:
        for attr, default in missing.items():
            setattr(est, attr, default)
    except (AttributeError, TypeError):  # __slots__, a frozen dataclass, ...: wrap it instead
        return _Named(est, **missing) if kind == "batch" else est
    return est


def _construct(
    label: str, name: str, make_one: Callable[..., Any], options: dict[str, Any], violation: Callable[[Any], str | None]
) -> Any:
    """``make_one(**options)``; :class:`EstimatorError` if it does not take the options or its
    object breaks the contract ``violation`` checks (the message names the ``label`` and ``name``)."""
    try:
        est = make_one(**options)
    except TypeError as exc:
        if not options or _accepts(make_one, options):
            raise
        raise EstimatorError(f"{label} {name!r} does not take the options {', '.join(sorted(options))}: {exc}") from exc
    problem = violation(est)
    if problem is not None:
        raise EstimatorError(f"{label} {name!r}: {problem}")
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


__all__ = [
    "BUILTINS",
    "DEPRECATED_ONLINE_GROUP",
    "ENTRY_POINT_GROUP",
    "KINDS",
    "Entry",
    "factory",
    "kind_of",
    "kind_of_object",
    "make",
    "name_options_violation",
    "names",
    "parse_spec",
    "register",
]
