"""The estimator plugin interface: :class:`Estimator`, :class:`Estimate`, :class:`Diagnostics`.

An estimator reads an :class:`~gtpslam_env.problem.Problem` (what ``EpisodeLog.problem()``
returns: the observer's measurements, the initial-state knowledge and the nominal
objectives, and no ground truth) and returns an :class:`Estimate` of every vehicle's
states and controls and of the landmark map.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np

from gtpslam_env.problem import Problem


class EstimatorError(ValueError):
    """An unknown estimator, a bad option, or a problem an estimator cannot handle."""


@dataclass(frozen=True)
class Diagnostics:
    """How an estimate was reached."""

    converged: bool
    wall_time: float  # [s]
    lm_iterations: int = 0
    ibr_rounds: int = 0
    potential: float = float("nan")  # value of the estimation game's potential at the estimate
    player_costs: tuple[float, ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Covariances:
    """Marginal covariances of an estimate, in the world frame.

    ``states`` ``(N, K+1, 3, 3)``: of each vehicle's ``(p_x, p_y, θ)`` at each step (world
    axes: GTSAM's body-frame Pose2 marginals already rotated, see
    :mod:`gtpslam_env.solver.covariance`); ``landmarks`` ``(M, 2, 2)``: of each of the
    problem's landmarks. Entries are honest about what the estimator knows: zeros for a
    state known exactly (the ego's ``x_0``), NaN where the estimator has no covariance
    (a quantity it fixed or derived rather than estimated, e.g. bundle adjustment's
    interpolated positions and track headings); :func:`gtpslam_env.metrics.nees` skips
    NaN entries.
    """

    states: np.ndarray
    landmarks: np.ndarray


@dataclass(frozen=True)
class Estimate:
    """An estimator's answer: states ``(N, K+1, 3)``, controls ``(N, K)``, landmarks ``(M, 2)``.

    ``landmarks`` are the problem's ``M = problem.n_landmarks`` landmarks (those the
    observer measured), in the problem's order (``problem.landmark_ids`` holds their ids
    in the log). ``covariances``: optional :class:`Covariances` (None: the estimator gave
    none; a plugin may leave it out).
    """

    states: np.ndarray
    controls: np.ndarray
    landmarks: np.ndarray
    diagnostics: Diagnostics
    covariances: Covariances | None = None

    def check(self, problem: Problem) -> Estimate:
        """Raise :class:`EstimatorError` unless the arrays fit ``problem``; returns ``self``."""
        n, k = problem.n_players, problem.horizon
        expected = {"states": (n, k + 1, 3), "controls": (n, k), "landmarks": (problem.n_landmarks, 2)}
        for name, shape in expected.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise EstimatorError(f"estimate.{name} has shape {value.shape}, expected {shape}")
        if self.covariances is not None:
            if not isinstance(self.covariances, Covariances):
                raise EstimatorError(
                    f"estimate.covariances is a {type(self.covariances).__name__}, expected a Covariances or None"
                )
            cov_shapes = {"states": (n, k + 1, 3, 3), "landmarks": (problem.n_landmarks, 2, 2)}
            for name, shape in cov_shapes.items():
                value = np.asarray(getattr(self.covariances, name))
                if value.shape != shape:
                    raise EstimatorError(f"estimate.covariances.{name} has shape {value.shape}, expected {shape}")
        return self


class Estimator(Protocol):
    """What the benchmark and the environments call.

    The contract: a callable ``estimate(problem) -> Estimate``. ``name`` (a string) and
    ``options`` (a mapping) are optional: :func:`estimators.make` sets ``name`` to the
    registered name and ``options`` to ``{}`` on an estimator that lacks them. A plugin
    can be as small as::

        class Straight:
            def estimate(self, problem):
                ...
                return Estimate(states, controls, landmarks, Diagnostics(True, 0.0))
    """

    name: str
    options: Mapping[str, Any]

    def estimate(self, problem: Problem) -> Estimate: ...


def contract_violation(obj: Any) -> str | None:
    """What ``obj`` lacks to be an :class:`Estimator` (None if nothing): a callable
    ``estimate``, and ``name``/``options`` of the right type where present."""
    kind = type(obj).__name__
    estimate = getattr(obj, "estimate", None)
    if estimate is None:
        return f"{kind} has no callable estimate(problem)"
    if not callable(estimate):
        got = type(estimate).__name__
        return f"{kind}.estimate is not callable (it is a {got}): expected a method estimate(problem)"
    return name_options_violation(obj)


def name_options_violation(obj: Any) -> str | None:
    """What is wrong with ``obj``'s optional ``name`` (a string) and ``options`` (a mapping), or None."""
    kind = type(obj).__name__
    if hasattr(obj, "name") and not isinstance(obj.name, str):
        return f"{kind}.name = {obj.name!r} is not a string"
    if hasattr(obj, "options") and not isinstance(obj.options, Mapping):
        return f"{kind}.options = {obj.options!r} is not a mapping of option names to values"
    return None


class OptionsEstimator:
    """Base class for estimators whose options are a frozen dataclass ``Options``.

    Subclasses set ``name`` and ``Options``; the constructor rejects unknown option
    names and values of the wrong type with an :class:`EstimatorError` naming them.
    """

    name: ClassVar[str]
    Options: ClassVar[type]

    def __init__(self, **options: Any) -> None:
        known = {f.name: f for f in dataclasses.fields(self.Options)}
        hints = typing.get_type_hints(self.Options)
        for key, value in options.items():
            if key not in known:
                raise EstimatorError(
                    f"estimator {self.name!r} has no option {key!r}; its options are: {', '.join(known) or 'none'}"
                )
            _check_type(self.name, key, value, hints[key])
        try:
            self._options = self.Options(**options)
        except (TypeError, ValueError) as exc:
            raise EstimatorError(f"estimator {self.name!r}: {exc}") from exc

    @property
    def options(self) -> dict[str, Any]:
        return dataclasses.asdict(self._options)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.options.items())
        return f"{type(self).__name__}({args})"


def _check_type(estimator: str, key: str, value: Any, hint: Any) -> None:
    origin = typing.get_origin(hint)
    allowed = typing.get_args(hint) if origin in (typing.Union, types.UnionType) else ()
    candidates = allowed or (hint,)
    for cand in candidates:
        if cand is type(None) and value is None:
            return
        base = typing.get_origin(cand) or cand
        if base is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            return
        if base is int and isinstance(value, int) and not isinstance(value, bool):
            return
        if base in (tuple, list) and isinstance(value, (tuple, list)):
            return
        if isinstance(base, type) and base not in (float, int, tuple, list) and isinstance(value, base):
            return
        if typing.get_origin(cand) is typing.Literal and value in typing.get_args(cand):
            return
    raise EstimatorError(f"estimator {estimator!r}: option {key}={value!r} is invalid: expected {_describe(hint)}")


def _describe(hint: Any) -> str:
    if typing.get_origin(hint) is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    return getattr(hint, "__name__", str(hint))


def check_problem(name: str, problem: Problem) -> None:
    """Raise :class:`EstimatorError` unless ``problem`` is a well-formed estimation problem."""
    if not isinstance(problem, Problem):
        raise EstimatorError(f"estimator {name!r} takes an EpisodeLog.problem(), got {type(problem).__name__}")
    obs = problem.measurements
    for label, returns, count in (
        ("landmark", obs.landmark_returns, problem.n_landmarks),
        ("inter-vehicle", obs.relative_returns, problem.n_players),
    ):
        if not len(returns):
            continue
        index = returns.landmark if label == "landmark" else returns.target
        if np.any(returns.observer != problem.observer):
            raise EstimatorError(f"the problem's {label} returns come from a vehicle other than its observer")
        if index.min() < 0 or index.max() >= count or returns.step.min() < 0 or returns.step.max() > problem.horizon:
            raise EstimatorError(f"the problem's {label} returns refer to a step or index outside the problem")
        if not (np.all(np.isfinite(returns.values)) and np.all(returns.std > 0)):
            raise EstimatorError(f"the problem's {label} returns hold non-finite values or non-positive σ")
    if len(obs.relative_returns) and np.any(obs.relative_returns.target == problem.observer):
        raise EstimatorError("the problem holds inter-vehicle returns of the observer by itself")
    od = obs.odometry
    if len(od):
        if np.any(od.observer != problem.observer):
            raise EstimatorError("the problem's odometry returns come from a vehicle other than its observer")
        if od.step.min() < 0 or od.step.max() >= problem.horizon:
            raise EstimatorError(f"the problem's odometry returns refer to a control outside 0..{problem.horizon - 1}")
        if not (np.all(np.isfinite(od.values)) and np.all(od.std > 0)):
            raise EstimatorError("the problem's odometry returns hold non-finite values or non-positive σ")
