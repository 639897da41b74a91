"""Run the configured online estimator during the episode (``config["online_estimator"]``).

At reset the hook starts a fresh estimator (:func:`estimators.make`) with what the
observer knows before the first step and feeds it step 0's returns; after every step it
feeds that step's returns, through the driver :func:`estimators.run` replays a log with
(:class:`~estimators.online.OnlineDriver`). The returns fed are the episode log's own
(:func:`step_returns`): the observer's row ``k`` of the recorder's tables, which the log is
assembled from, so an episode's final online estimate is :func:`estimators.run` of its log.
The ``estimators`` package is imported only when an online estimator is configured; an
unknown name, a batch estimator or a bad option fails when the environment is built.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from gtpslam_env.config import ConfigError
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns, empty_odometry_returns
from gtpslam_env.simulation import Simulation


def step_returns(sim: Simulation, observer: int) -> Any:
    """The :class:`~estimators.online.StepReturns` of ``observer`` at ``sim``'s current step ``k``:
    exactly the rows of step ``k`` in ``sim.episode_log.problem()`` (landmarks keyed by the log's
    ids), read from the recorder's row ``k`` (O(1) per step: the log is not built)."""
    from estimators.online import StepReturns

    rec, k, i = sim.recorder, sim.k, observer
    ids = np.flatnonzero(rec.landmark_mask[k, i]).astype(np.int64)
    slots = np.flatnonzero(rec.relative_mask[k, i])
    m, r = ids.size, slots.size
    landmarks = LandmarkReturns(
        step=np.full(m, k, dtype=np.int64),
        observer=np.full(m, i, dtype=np.int64),
        landmark=ids,
        values=rec.landmark_values[k, i, ids],
        std=np.tile(rec.range_bearing_std, (m, 1)),
    )
    vehicles = RelativeReturns(
        step=np.full(r, k, dtype=np.int64),
        observer=np.full(r, i, dtype=np.int64),
        target=rec.others[i, slots].astype(np.int64),
        values=rec.relative_values[k, i, slots],
        std=np.tile(rec.relative_std, (r, 1)),
    )
    odometry = empty_odometry_returns()
    finish = int(sim.finish_steps[i])
    if k > 0 and (finish < 0 or k - 1 < finish):  # u_{k-1} was applied: the observer drove step k-1
        odometry = rec.odometry(k - 1, i)
    return StepReturns(step=k, landmarks=landmarks, vehicles=vehicles, odometry=odometry)


class OnlineHook:
    """Feeds one episode's observer returns to an online estimator, step by step.

    ``start(sim)`` at reset (after the simulator's ``start``), ``step(sim)`` after each
    simulator step; :meth:`info` is what ``info[...]["estimate"]`` holds, :meth:`run` the
    episode's :class:`~estimators.online.OnlineRun` so far.
    """

    def __init__(self, name: str, options: Mapping[str, Any] | None, observer: int) -> None:
        self.name, self.options, self.observer = name, dict(options or {}), int(observer)
        try:
            self._fresh = _make_online(name, self.options)  # fail now, not at reset
        except ValueError as exc:  # EstimatorError
            raise ConfigError(
                f"config['online_estimator'] = {name!r} with online_estimator_options {self.options!r}: {exc}"
            ) from exc
        self.driver = None
        self.last = None

    def start(self, sim: Simulation) -> None:
        """Start a fresh estimator on ``sim``'s new episode and feed it step 0's returns."""
        from estimators.online import OnlineDriver, OnlineStart

        estimator = self._fresh if self._fresh is not None else _make_online(self.name, self.options)
        self._fresh = None
        problem = sim.episode_log.problem()
        # the observer's knowledge as the log tells it, with the objectives of the whole horizon
        self.driver = OnlineDriver(estimator, OnlineStart.of_problem(problem, sim.scenario))
        self.n_landmarks = int(sim.scenario.landmarks.shape[0])
        self.step(sim)

    def step(self, sim: Simulation) -> None:
        """Feed the returns of ``sim``'s current step (step 0 at reset, then the step just taken)."""
        from estimators import EstimatorError

        k = sim.k
        self.last = self.driver.update(step_returns(sim, self.observer))
        if not np.all(np.isfinite(np.asarray(self.last.states)[:, k])):
            raise EstimatorError(
                f"online estimator {self.name!r} answered step {k} with non-finite states: "
                f"{np.asarray(self.last.states)[:, k].tolist()}"
            )

    def info(self) -> dict[str, Any]:
        """The current estimate, in fixed shapes (so vector envs can stack it): ``step`` ``k``,
        ``states`` ``(N, 3)`` (every vehicle's estimated ``x_k``), ``landmarks`` ``(L, 2)`` (slot
        ``l`` landmark ``l``'s estimated position, zeros for one not returned yet) and
        ``landmarks_mask`` ``(L,)`` int8 (1 where estimated), ``latency`` [s] of the update,
        ``converged`` and ``failed_updates`` (how many updates so far did not converge)."""
        last, k = self.last, self.last.step
        landmarks = np.zeros((self.n_landmarks, 2))
        mask = np.zeros(self.n_landmarks, dtype=np.int8)
        ids = np.asarray(last.landmark_ids, dtype=np.int64)
        landmarks[ids] = np.asarray(last.landmarks, dtype=float)
        mask[ids] = 1
        return {
            "step": k,
            "states": np.array(np.asarray(last.states)[:, k], dtype=float),
            "landmarks": landmarks,
            "landmarks_mask": mask,
            "latency": float(self.driver.latencies[-1]),
            "converged": bool(last.converged),
            "failed_updates": len(self.driver.failed),
        }

    @property
    def states(self) -> np.ndarray:
        """Every vehicle's current estimated state ``(N, 3)``."""
        return np.asarray(self.last.states)[:, self.last.step]

    def run(self, sim: Simulation) -> Any:
        """The :class:`~estimators.online.OnlineRun` of ``sim``'s episode so far."""
        return self.driver.result(sim.episode_log.problem())


def _make_online(name: str, options: Mapping[str, Any]) -> Any:
    """The online estimator ``name`` with ``options``; :class:`~estimators.EstimatorError` if
    there is none of that name, it does not take the options, or it is a batch estimator."""
    import estimators

    est = estimators.make(name, **options)
    if estimators.kind_of_object(est) != "online":
        raise estimators.EstimatorError(
            f"{name!r} is a batch estimator, run at the episode's end with config['estimator']; "
            f"online estimators: {', '.join(estimators.names(kind='online'))}"
        )
    return est


def current_estimate(hook: OnlineHook | None) -> dict[str, Any] | None:
    """``hook``'s current estimate (:meth:`OnlineHook.info`), ``None`` without a hook or an episode."""
    if hook is None or hook.last is None:
        return None
    return hook.info()


def online_run(hook: OnlineHook | None, sim: Simulation) -> Any:
    """``hook``'s :class:`~estimators.online.OnlineRun` of ``sim``'s episode so far; a
    :class:`ConfigError` without an online estimator, an ``EpisodeOverError`` before the first reset."""
    from gtpslam_env.errors import EpisodeOverError

    if hook is None:
        raise ConfigError("online_run() needs an online estimator: set config['online_estimator']")
    if hook.last is None:
        raise EpisodeOverError("no episode yet: call reset() first")
    return hook.run(sim)


def make_online_hook(config: Mapping[str, Any]) -> OnlineHook | None:
    """The hook of ``config["online_estimator"]`` (``None`` when none is configured)."""
    name = config["online_estimator"]
    if name is None:
        return None
    return OnlineHook(name, config["online_estimator_options"], config["observer"])
