"""Episode logs: everything an episode produced (:class:`EpisodeLog`), and the part of it
an estimator may see (:meth:`EpisodeLog.problem`, a :class:`~gtpslam_env.problem.Problem`).

:meth:`EpisodeLog.save` and :meth:`EpisodeLog.load` read and write the ``.npz`` file
(:mod:`gtpslam_env.log_io`: the schema, its checks and the migration of older versions).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env import log_io
from gtpslam_env.game import OBJECTIVE_FIELDS, Game, Measurements
from gtpslam_env.log_io import LogFormatError
from gtpslam_env.measurements import LandmarkReturns, OdometryReturns, RelativeReturns, empty_odometry_returns
from gtpslam_env.problem import Problem, cut_game
from gtpslam_env.scenario import make_road, nominal_initial_states

__all__ = ["EpisodeLog", "LogFormatError", "Problem"]


@dataclass(frozen=True)
class EpisodeLog:
    """The record of one episode (ground truth and measurements).

    ``states`` ``(N, K+1, 3)`` are the true states ``x_0 … x_K``; ``controls`` ``(N, K)``
    the applied yaw rates, or with the speed channel (``true_game.longitudinal = "acceleration"``) the game's
    controls ``(N, K, 2)``: each step's yaw rate and the speed over it (:attr:`speeds`).
    ``true_game`` holds the drivers' true objectives and initial
    states, ``nominal_game`` the objectives and initial-state knowledge an estimator is
    told. The returns hold every vehicle's measurements (``observer`` column).
    ``finish_steps`` ``(N,)``: the step at which each vehicle stopped driving (collision or
    leaving the road; ``K`` if it drove to the end). After it a vehicle neither senses nor
    is sensed, and its logged states coast on with zero yaw rate.
    ``odometry``: with ``ego_odometry_std`` set, each vehicle's applied yaw rates
    ``u_0 … u_{f−1}`` (the steps it drove, ``f`` its finish step) plus Gaussian noise of
    that σ; empty otherwise.
    ``drivers``: how the vehicles were driven (``"open-loop"``, ``"feedback"``: the driver
    model :meth:`problem` tells an estimator), ``None`` if the recorder did not say (a log
    of scripted or RL agents, or a file written before it was recorded).
    ``feedback_law``: with feedback drivers, the parameters of their law (the re-linearisation
    trigger and window, :data:`gtpslam_env.problem.FEEDBACK_LAW_KEYS`) as they drove; ``None``
    if not recorded (their defaults then; the clip is the config's ``max_yaw_rate``).
    """

    config: dict[str, Any]
    seed: int | None
    dt: float
    states: np.ndarray
    controls: np.ndarray
    landmarks: np.ndarray
    landmark_kinds: np.ndarray
    landmark_returns: LandmarkReturns
    relative_returns: RelativeReturns
    true_game: Game
    nominal_game: Game
    finish_steps: np.ndarray  # (N,) int
    odometry: OdometryReturns = field(default_factory=empty_odometry_returns)
    drivers: str | None = None  # how the vehicles were driven (agents.play_episode's drivers); None: not recorded
    feedback_law: dict | None = None  # the feedback drivers' law parameters; None: not recorded (defaults)

    @property
    def n_vehicles(self) -> int:
        return int(self.states.shape[0])

    @property
    def ended_early(self) -> np.ndarray:
        """``(N,)`` bool: which vehicles stopped before the last step (crashed or left the road)."""
        return self.finish_steps < self.steps

    @property
    def speeds(self) -> np.ndarray:
        """Each vehicle's speed over each step ``(N, K)`` [m/s]: the speed channel's logged speeds, else the
        constant speeds of the true game."""
        if self.controls.ndim == 3:
            return self.controls[..., 1].copy()
        return np.broadcast_to(self.true_game.speed[:, None], self.controls.shape).copy()

    @property
    def steps(self) -> int:
        """The number of steps K played."""
        return int(self.controls.shape[1])

    def measured_landmarks(self, observer: int | None = None) -> np.ndarray:
        """Sorted ids of the landmarks ``observer`` (default: the config's) measured at least once:
        the landmarks of its :meth:`problem`, in order."""
        observer = self._observer(observer)
        lm = self.landmark_returns
        return np.unique(lm.landmark[lm.observer == observer]).astype(np.int64)

    def _observer(self, observer: int | None) -> int:
        observer = int(self.config["observer"] if observer is None else observer)
        if not 0 <= observer < self.n_vehicles:
            raise ValueError(f"observer {observer} is not a vehicle of this log: expected 0..{self.n_vehicles - 1}")
        return observer

    def problem(self, observer: int | None = None) -> Problem:
        """The estimation problem of ``observer`` (default: the config's): its returns, the
        nominal game cut to the steps played, and the initial-state knowledge.

        The observer's own start and objective are known exactly (its true ones: with
        ``driver_lane_offset_std`` / ``driver_weight_std`` set, the others' objectives are
        told nominal, its own is not hidden from itself); every other vehicle's
        start is a prior around its nominal start (config ``start_offsets``, ``start_lanes``)
        with σ ``initial_state_std``, unless ``known_initial_states`` is ``"all"`` (every start
        known). The drivers' model is told: how they drive (:attr:`drivers`) and the
        simulator's process noise σ (config ``process_noise_std``) and the dynamics σ they
        plan with (config ``sigma_dynamics``), and the nominal starts (feedback drivers plan
        from them).
        Only the landmarks the observer measured appear, re-indexed ``0 … M−1``
        (:attr:`Problem.landmark_ids` maps them back to the log's ids).
        """
        observer = self._observer(observer)
        lm = self.landmark_returns.select(self.landmark_returns.observer == observer)
        rel = self.relative_returns.select(self.relative_returns.observer == observer)
        odo = self.odometry.select(self.odometry.observer == observer)
        ids = np.unique(lm.landmark).astype(np.int64)
        lm = replace(lm, landmark=np.searchsorted(ids, lm.landmark).astype(np.int64))
        last = np.full(self.n_vehicles, -1, dtype=np.int64)
        np.maximum.at(last, rel.target, rel.step)
        last[observer] = self.finish_steps[observer]
        return Problem(
            game=self._told_game(observer),
            measurements=Measurements(lm, rel, odo),
            n_landmarks=int(ids.size),
            landmark_kinds=np.asarray(self.landmark_kinds)[ids].copy(),
            observer=observer,
            landmark_ids=ids,
            last_sensed_steps=last,
            road=make_road(self.config),
            drivers=self.drivers,
            process_noise_std=np.array(self.config["process_noise_std"], dtype=float),
            planning_dynamics_std=np.array(self.config["sigma_dynamics"], dtype=float),
            nominal_starts=nominal_initial_states(self.config),
            feedback_law=self._told_feedback_law(),
        )

    def _told_feedback_law(self) -> dict | None:
        """The feedback drivers' law parameters a problem tells (read when its drivers are feedback): the
        recorded ones over the config's clip."""
        return {"max_yaw_rate": float(self.config["max_yaw_rate"]), **(self.feedback_law or {})}

    def oracle_problem(self, observer: int | None = None) -> Problem:
        """An ORACLE's problem: :meth:`problem` with every driver's told objective replaced by its
        TRUE one (lane targets and σ_lane, σ_heading, σ_control from :attr:`true_game`;
        ``objectives="true"``). The initial-state knowledge, the told dynamics σ and the
        measurements are :meth:`problem`'s. It reads the ground truth: the benchmark hands it
        only to estimators flagged ``reads_truth`` (``oracle-objectives``).
        """
        problem = self.problem(observer)
        game = replace(problem.game, **{name: np.array(getattr(self.true_game, name)) for name in OBJECTIVE_FIELDS})
        return replace(problem, game=game, objectives="true")

    def _told_game(self, observer: int) -> Game:
        """The nominal game with ``observer``'s knowledge: its own true start and objective."""
        g = self.nominal_game
        own = {name: np.array(getattr(g, name), dtype=float) for name in OBJECTIVE_FIELDS}
        for name in OBJECTIVE_FIELDS:  # the observer knows its own plan's objective, as it knows its start
            own[name][observer] = np.asarray(getattr(self.true_game, name))[observer]
        g = replace(g, **own)
        if observer == int(self.config["observer"]) or self.config["known_initial_states"] == "all":
            return g  # the scenario already told exactly this start knowledge (the observer's or every true start)
        initial = nominal_initial_states(self.config)
        std = np.broadcast_to(np.asarray(self.config["initial_state_std"], dtype=float), initial.shape).copy()
        initial[observer] = self.states[observer, 0]
        std[observer] = 0.0
        return replace(g, initial_states=initial, initial_std=std)

    @classmethod
    def from_episode(
        cls,
        *,
        config: dict[str, Any],
        seed: int | None,
        states: np.ndarray,
        controls: np.ndarray,
        landmarks: np.ndarray,
        landmark_kinds: np.ndarray,
        landmark_returns: LandmarkReturns,
        relative_returns: RelativeReturns,
        true_game: Game,
        nominal_game: Game,
        finish_steps: np.ndarray | None = None,
        odometry: OdometryReturns | None = None,
        drivers: str | None = None,
        feedback_law: dict | None = None,
    ) -> EpisodeLog:
        """A log of the first ``K = controls.shape[1]`` steps (games cut to match);
        ``finish_steps`` defaults to every vehicle driving to the end, ``odometry`` to none
        (the recorder draws it, :func:`gtpslam_env.recorder.draw_odometry`)."""
        steps = int(np.shape(controls)[1])
        n = int(np.shape(states)[0])
        finish = np.full(n, steps, dtype=np.int64) if finish_steps is None else np.asarray(finish_steps, np.int64)
        return cls(
            config=dict(config),
            seed=seed,
            dt=float(config["dt"]),
            states=np.array(states, dtype=float),
            controls=np.array(controls, dtype=float),
            landmarks=np.array(landmarks, dtype=float),
            landmark_kinds=np.asarray(landmark_kinds, dtype=str),
            landmark_returns=landmark_returns,
            relative_returns=relative_returns,
            true_game=cut_game(true_game, steps),
            nominal_game=cut_game(nominal_game, steps),
            finish_steps=finish.copy(),
            odometry=empty_odometry_returns() if odometry is None else odometry,
            drivers=drivers,
            feedback_law=feedback_law,
        )

    # --- persistence ------------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> Path:
        """Write the log to ``path`` (``.npz``) atomically; returns the path written (:func:`.log_io.write`)."""
        return log_io.write(self, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> EpisodeLog:
        """Read a log written by :meth:`save`; raises :class:`LogFormatError` if it is not one.
        Version-1 files are migrated (:func:`gtpslam_env.log_io.read` says how)."""
        return cls(**log_io.read(path))
