"""The online estimator interface: estimates that grow step by step while the episode runs.

A batch estimator (:class:`~estimators.base.Estimator`) reads a finished episode's
:class:`~gtpslam_env.problem.Problem`. An *online* estimator is started with what a problem
knows before the first step (:class:`OnlineStart`: the observer, its initial-state
knowledge and the nominal objectives, inside ``game``), is given each step's returns as
they arrive (:class:`StepReturns`, steps ``0, 1, …, K`` in order) and answers each
update with its current estimate (:class:`OnlineEstimate`) of every vehicle's trajectory
so far and of the map seen so far.

The contract is three methods::

    class MyOnline:
        def start(self, start: OnlineStart) -> None: ...
        def update(self, returns: StepReturns) -> OnlineEstimate: ...
        def current(self) -> OnlineEstimate: ...

``name`` and ``options`` are optional, as for batch estimators. Online plugins register
under the one entry-point group ``gtpslam_env.estimators`` (:mod:`estimators.registry`),
are created with :func:`estimators.make` and run on a log with :func:`estimators.run`.

Landmarks are keyed by the log's landmark ids (the sensor's data association): a
landmark first returned at step ``k`` enters the estimate at ``k``. The final estimate's
landmarks are those seen, in ascending id: exactly ``problem.landmark_ids`` of the
episode's batch problem, so :meth:`OnlineEstimate.to_estimate` gives a batch
:class:`~estimators.base.Estimate` scored like any other.

Inputs are checked before they reach the estimator (:func:`check_step_returns`): a
return for an unknown vehicle or a negative landmark id, a step out of order, a NaN
value or a non-positive σ raise :class:`OnlineInputError` naming the step. An update
that fails to converge is the estimator's to handle: it keeps its last estimate and says
so in ``OnlineEstimate.converged`` / ``extra``, and the episode goes on.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from estimators.base import Diagnostics, Estimate, EstimatorError, name_options_violation
from gtpslam_env.game import Game
from gtpslam_env.measurements import LandmarkReturns, OdometryReturns, RelativeReturns
from gtpslam_env.problem import Problem


class OnlineInputError(EstimatorError):
    """Returns an online estimator cannot take: unknown vehicle or landmark, step out of order, NaN."""


@dataclass(frozen=True)
class OnlineStart:
    """What an online estimator knows before the first step.

    ``game``: the nominal game (objectives for the whole horizon ``K``, the initial-state
    knowledge: ``initial_std[i] == 0`` marks a start known exactly, the observer's own);
    ``observer``: the vehicle whose returns arrive; ``vehicles_always_in_view``: whether the
    observer's sensor returns every vehicle that still drives at every step (no
    ``vehicle_sensing_range`` or ``vehicle_field_of_view`` in the config: the ego knows its own
    sensor), so a vehicle that goes unreturned has finished; False: vehicles leave and re-enter view.
    """

    game: Game
    observer: int
    vehicles_always_in_view: bool = True

    @property
    def n_players(self) -> int:
        return self.game.n_players

    @property
    def horizon(self) -> int:
        return self.game.horizon

    @classmethod
    def of_problem(cls, problem: Problem, scenario: Any = None) -> OnlineStart:
        """The start of the online run whose returns, all together, are ``problem``'s.

        With the episode's ``scenario`` (:func:`gtpslam_env.scenario.make_scenario`) the
        objectives are those of its whole configured horizon, as an estimator running during
        the episode knows them (the others' nominal lane targets, the observer's own true
        ones, and the road's limits and frames of that horizon), and ``vehicles_always_in_view`` from its
        config; without, the objectives of the
        problem's steps and every vehicle in view."""
        if scenario is None:
            return cls(game=problem.game, observer=problem.observer)
        nominal = scenario.nominal_game
        targets = np.array(nominal.lane_targets, dtype=float)
        targets[problem.observer] = scenario.true_game.lane_targets[problem.observer]
        # every per-step field of the whole horizon together (the road's limits and frames are the lane targets' shape)
        per_step = {name: getattr(nominal, name) for name in ("road_low", "road_high", "road_frames", "control_ref")}
        config = scenario.config
        in_view = config.get("vehicle_sensing_range") is None and config.get("vehicle_field_of_view") is None
        return cls(
            game=replace(problem.game, lane_targets=targets, **per_step),
            observer=problem.observer,
            vehicles_always_in_view=bool(in_view),
        )


@dataclass(frozen=True)
class StepReturns:
    """The observer's returns at step ``k``.

    ``landmarks``: landmark returns taken at ``x_k`` (``landmark`` column: the log's
    landmark ids); ``vehicles``: inter-vehicle returns taken at ``x_k``; ``odometry``: the
    measured control ``u_{k−1}`` (empty at ``k = 0`` and without ``ego_odometry_std``).
    Every row's ``step`` is ``k`` (``k − 1`` for odometry).
    """

    step: int
    landmarks: LandmarkReturns
    vehicles: RelativeReturns
    odometry: OdometryReturns

    @classmethod
    def of_problem(cls, problem: Problem, k: int) -> StepReturns:
        """Step ``k``'s returns of ``problem`` (landmarks re-keyed to the log's ids)."""
        obs = problem.measurements
        lm = obs.landmark_returns.select(obs.landmark_returns.step == k)
        ids = np.asarray(problem.landmark_ids, dtype=np.int64)
        lm = LandmarkReturns(lm.step, lm.observer, ids[lm.landmark], lm.values, lm.std)
        rel = obs.relative_returns.select(obs.relative_returns.step == k)
        odo = obs.odometry.select(obs.odometry.step == k - 1)
        return cls(step=int(k), landmarks=lm, vehicles=rel, odometry=odo)


@dataclass(frozen=True)
class OnlineEstimate:
    """An online estimator's answer after the update of step ``k``.

    ``states`` ``(N, k+1, 3)``: every vehicle's trajectory ``x_0 … x_k`` as now estimated;
    ``controls`` ``(N, k)``; ``landmark_ids`` ``(M_k,)`` ascending, the landmarks returned
    so far, and ``landmarks`` ``(M_k, 2)`` their positions; ``converged``: whether this
    update converged (if not, the estimate is the last one that did, extended by the
    prediction); ``extra``: estimator-specific diagnostics (e.g. relinearised factors).
    """

    step: int
    states: np.ndarray
    controls: np.ndarray
    landmark_ids: np.ndarray
    landmarks: np.ndarray
    converged: bool = True
    extra: Mapping[str, Any] = field(default_factory=dict)

    def check(self, start: OnlineStart) -> OnlineEstimate:
        """Raise :class:`EstimatorError` unless the arrays fit step ``step`` of ``start``; returns ``self``."""
        n, k, m = start.n_players, self.step, len(np.asarray(self.landmark_ids))
        expected = {"states": (n, k + 1, 3), "controls": (n, k), "landmarks": (m, 2)}
        for name, shape in expected.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise EstimatorError(f"online estimate at step {k}: {name} has shape {value.shape}, expected {shape}")
        if m > 1 and np.any(np.diff(np.asarray(self.landmark_ids)) <= 0):
            raise EstimatorError(f"online estimate at step {k}: landmark_ids are not strictly ascending")
        return self

    def to_estimate(self, problem: Problem, diagnostics: Diagnostics) -> Estimate:
        """The batch :class:`Estimate` of ``problem`` this final online estimate amounts to."""
        if self.step != problem.horizon:
            raise EstimatorError(f"online estimate is at step {self.step}; the problem ends at step {problem.horizon}")
        ids = np.asarray(self.landmark_ids, dtype=np.int64)
        if not np.array_equal(ids, problem.landmark_ids):
            raise EstimatorError(
                f"online estimate holds landmarks {ids.tolist()}; the problem's are {problem.landmark_ids.tolist()}"
            )
        return Estimate(
            np.asarray(self.states, dtype=float),
            np.asarray(self.controls, dtype=float),
            np.asarray(self.landmarks, dtype=float),
            diagnostics,
        ).check(problem)


class OnlineEstimator(Protocol):
    """What :func:`estimators.run` and the environments call (see the module docstring)."""

    name: str
    options: Mapping[str, Any]

    def start(self, start: OnlineStart) -> None: ...

    def update(self, returns: StepReturns) -> OnlineEstimate: ...

    def current(self) -> OnlineEstimate: ...


def online_contract_violation(obj: Any) -> str | None:
    """What ``obj`` lacks to be an :class:`OnlineEstimator` (None if nothing)."""
    kind = type(obj).__name__
    for method in ("start", "update", "current"):
        if not callable(getattr(obj, method, None)):
            return f"{kind} has no callable {method}(...): an online estimator needs start, update and current"
    return name_options_violation(obj)


def check_step_returns(returns: StepReturns, expected_step: int, start: OnlineStart) -> None:
    """Raise :class:`OnlineInputError` (naming the step) unless ``returns`` are step
    ``expected_step``'s returns of ``start.observer`` about known vehicles, finite, with σ > 0."""
    if not isinstance(returns, StepReturns):
        raise OnlineInputError(f"update() takes StepReturns, got {type(returns).__name__}")
    k = returns.step
    if k != expected_step:
        raise OnlineInputError(f"returns of step {k} arrived out of order: expected step {expected_step}")
    if k > start.horizon:
        raise OnlineInputError(f"returns of step {k} arrived after the last step {start.horizon}")
    n, ego = start.n_players, start.observer
    parts = (
        ("landmark", returns.landmarks, k, "landmark"),
        ("inter-vehicle", returns.vehicles, k, "target"),
        ("odometry", returns.odometry, k - 1, None),
    )
    for label, rows, step, index in parts:
        if not len(rows):
            continue
        if np.any(rows.step != step):
            bad = sorted(set(np.asarray(rows.step).tolist()) - {step})
            raise OnlineInputError(f"step {k}: {label} returns carry step(s) {bad}, expected {step}")
        if np.any(rows.observer != ego):
            raise OnlineInputError(f"step {k}: {label} returns come from vehicle(s) other than the observer {ego}")
        if not np.all(np.isfinite(rows.values)):
            raise OnlineInputError(f"step {k}: {label} returns hold non-finite values: {rows.values.tolist()}")
        if not np.all(np.asarray(rows.std) > 0):
            raise OnlineInputError(f"step {k}: {label} returns hold a non-positive σ: {rows.std.tolist()}")
        if index == "target":
            bad = [int(t) for t in rows.target if not (0 <= t < n) or t == ego]
            if bad:
                raise OnlineInputError(
                    f"step {k}: inter-vehicle returns of unknown vehicle(s) {bad}: expected 0..{n - 1} but the observer"
                )
        elif index == "landmark" and np.any(rows.landmark < 0):
            raise OnlineInputError(f"step {k}: landmark returns of negative landmark id(s) {rows.landmark.tolist()}")


@dataclass(frozen=True)
class OnlineRun:
    """An online run (:attr:`estimators.runner.Run.online`).

    ``estimate``: the final estimate as a batch :class:`Estimate` of ``log.problem()``
    (``diagnostics.wall_time`` the sum of the update latencies, ``converged`` whether
    the last update converged, ``extra["failed_updates"]`` the steps whose update did not);
    ``filtered`` ``(N, K+1, 3)``: row ``k`` is the estimate of ``x_k`` available right after
    step ``k``'s update; ``latencies`` ``(K+1,)`` [s]: each update's wall time;
    ``updates``: every step's :class:`OnlineEstimate` ``extra``; ``cpu_latencies`` ``(K+1,)``
    [s]: each update's CPU (thread) time; ``start_wall``/``start_cpu`` [s]: the wall and CPU
    time of the estimator's ``start``.
    """

    estimate: Estimate
    filtered: np.ndarray
    latencies: np.ndarray
    updates: tuple[Mapping[str, Any], ...]
    cpu_latencies: np.ndarray | None = None
    start_wall: float = float("nan")
    start_cpu: float = float("nan")


class OnlineDriver:
    """Feeds one online estimator step by step: checks the returns, times the update,
    keeps the filtered trajectory. :func:`estimators.run` and the environments both use it."""

    def __init__(self, estimator: OnlineEstimator, start: OnlineStart) -> None:
        self.estimator, self.start = estimator, start
        n, k1 = start.n_players, start.horizon + 1
        self.filtered = np.full((n, k1, 3), np.nan)
        self.latencies: list[float] = []
        self.updates: list[Mapping[str, Any]] = []
        self.failed: list[int] = []
        self.last: OnlineEstimate | None = None
        self.cpu: list[float] = []
        t0, c0 = time.perf_counter(), time.thread_time()
        estimator.start(start)
        self.start_wall, self.start_cpu = time.perf_counter() - t0, time.thread_time() - c0

    @property
    def next_step(self) -> int:
        return len(self.latencies)

    def update(self, returns: StepReturns) -> OnlineEstimate:
        """Check ``returns`` (the next step's) and hand them to the estimator; its answer."""
        check_step_returns(returns, self.next_step, self.start)
        t0, c0 = time.perf_counter(), time.thread_time()
        answer = self.estimator.update(returns)
        latency, cpu = time.perf_counter() - t0, time.thread_time() - c0
        answer.check(self.start)
        if answer.step != returns.step:
            raise EstimatorError(
                f"online estimator answered step {returns.step} with an estimate of step {answer.step}"
            )
        k = returns.step
        self.filtered[:, k] = np.asarray(answer.states)[:, k]
        self.latencies.append(latency)
        self.cpu.append(cpu)
        self.updates.append(dict(answer.extra))
        if not answer.converged:
            self.failed.append(k)
        self.last = answer
        return answer

    def result(self, problem: Problem) -> OnlineRun:
        """The run so far as an :class:`OnlineRun` of ``problem`` (every step must have been fed)."""
        if self.last is None:
            raise EstimatorError("no step was fed to the online estimator")
        lat = np.asarray(self.latencies)
        diagnostics = Diagnostics(
            converged=bool(self.last.converged),
            wall_time=float(lat.sum()),
            extra={
                "failed_updates": list(self.failed),
                "latency_median": float(np.median(lat)),
                "latency_p95": float(np.percentile(lat, 95)),
                **{f"final_{key}": value for key, value in self.last.extra.items()},
            },
        )
        k1 = problem.horizon + 1
        return OnlineRun(
            estimate=self.last.to_estimate(problem, diagnostics),
            filtered=self.filtered[:, :k1].copy(),
            latencies=lat,
            updates=tuple(self.updates),
            cpu_latencies=np.asarray(self.cpu),
            start_wall=self.start_wall,
            start_cpu=self.start_cpu,
        )
