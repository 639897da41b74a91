"""The log builder: an episode's states, controls and returns, kept as they happen, as an
:class:`~gtpslam_env.log.EpisodeLog`; and the odometry returns' noise (:func:`odometry_noise`)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from gtpslam_env.log import EpisodeLog
from gtpslam_env.measurements import LandmarkReturns, OdometryReturns, RelativeReturns, empty_odometry_returns
from gtpslam_env.scenario import Scenario, random_streams


def odometry_noise(config: Mapping[str, Any], seed: int | None, steps: int, n: int) -> np.ndarray | None:
    """``(steps, n)``: the noise of the odometry return of vehicle ``i``'s ``u_k`` at ``[k, i]``,
    N(0, σ²) with σ = ``config["ego_odometry_std"]`` (None when that is unset), drawn from the
    seed's ``"odometry"`` stream (:data:`gtpslam_env.scenario.STREAMS`) in step order: the first
    ``k`` rows are the same for every ``steps >= k``."""
    sigma = config.get("ego_odometry_std")
    if sigma is None:
        return None
    return random_streams(seed)["odometry"].standard_normal((steps, n)) * float(sigma)


def odometry_returns(
    controls: np.ndarray, finish: np.ndarray, noise: np.ndarray | None, sigma: float | None
) -> OdometryReturns:
    """Each vehicle's applied yaw rates ``controls`` ``(N, K)`` on the steps it drove (before its
    ``finish`` step) plus the ``noise`` rows ``0 … K−1`` (:func:`odometry_noise`); none without noise."""
    if noise is None:
        return empty_odometry_returns()
    if controls.ndim == 3:  # the speed channel's (ω_k, v_k): odometry measures the yaw rate
        controls = controls[..., 0]
    n, k = controls.shape
    vehicle, step = np.nonzero(np.arange(k)[None, :] < np.asarray(finish)[:, None])
    return OdometryReturns(
        step=step.astype(np.int64),
        observer=vehicle.astype(np.int64),
        values=controls[vehicle, step] + noise[step, vehicle],
        std=np.full(step.shape, float(sigma)),
    )


def draw_odometry(config: Mapping[str, Any], seed: int | None, controls: np.ndarray, finish: np.ndarray):
    """The odometry returns of an episode's ``controls`` ``(N, K)`` and ``finish`` steps ``(N,)``
    under ``config`` and ``seed`` (empty without ``ego_odometry_std``): what the recorder logs."""
    controls = np.asarray(controls, dtype=float)
    noise = odometry_noise(config, seed, controls.shape[1], controls.shape[0])
    return odometry_returns(controls, finish, noise, config.get("ego_odometry_std"))


class EpisodeRecorder:
    """Preallocated per-step histories of one episode (``K`` steps, ``N`` vehicles, ``L`` landmarks).

    The simulator writes each step's rows (:meth:`record_states`, :meth:`record_controls`,
    :meth:`record_returns`); :meth:`log` assembles the :class:`~gtpslam_env.log.EpisodeLog`
    of the steps so far.

    Args:
        scenario: the episode's scenario (sizes, ground truth, games).
        others: ``(N, N-1)`` the vehicle index of each inter-vehicle return slot.
        range_bearing_std: ``(2,)`` σ of a landmark return.
        relative_std: ``(2,)`` σ of an inter-vehicle return.
    """

    def __init__(
        self, scenario: Scenario, others: np.ndarray, range_bearing_std: np.ndarray, relative_std: np.ndarray
    ) -> None:
        n, n_lm, k_max = scenario.n_vehicles, scenario.landmarks.shape[0], scenario.horizon
        self.scenario = scenario
        self.others = others
        self.range_bearing_std = np.asarray(range_bearing_std, dtype=float)
        self.relative_std = np.asarray(relative_std, dtype=float)
        self.states = np.empty((n, k_max + 1, 3))
        # the game's controls: yaw rates (N, K), or with the speed channel (ω_k, v_k) pairs (N, K, 2)
        self.controls = np.zeros((n, k_max) + ((2,) if scenario.true_game.speed_channel else ()))
        self.landmark_values = np.zeros((k_max + 1, n, n_lm, 2))
        self.landmark_mask = np.zeros((k_max + 1, n, n_lm), dtype=bool)
        self.relative_values = np.zeros((k_max + 1, n, n - 1, 2))
        self.relative_mask = np.zeros((k_max + 1, n, n - 1), dtype=bool)
        self.odometry_std = scenario.config.get("ego_odometry_std")
        self.odometry_noise = odometry_noise(scenario.config, scenario.seed, k_max, n)

    def record_states(self, k: int, states: np.ndarray) -> None:
        """Every vehicle's true state ``(N, 3)`` at step ``k``."""
        self.states[:, k] = states

    def record_controls(self, k: int, controls: np.ndarray) -> None:
        """The yaw rates ``(N,)`` applied from step ``k`` to ``k + 1`` (speed channel: ``(ω_k, v_k)`` ``(N, 2)``)."""
        self.controls[:, k] = controls

    def record_returns(
        self, k: int, landmarks: np.ndarray, landmark_mask: np.ndarray, relative: np.ndarray, relative_mask: np.ndarray
    ) -> None:
        """Every vehicle's returns at step ``k`` (values ``(N, L, 2)``/``(N, N-1, 2)`` and their masks)."""
        self.landmark_values[k] = landmarks
        self.landmark_mask[k] = landmark_mask
        self.relative_values[k] = relative
        self.relative_mask[k] = relative_mask

    def odometry(self, k: int, observer: int) -> OdometryReturns:
        """``observer``'s odometry return of ``u_k`` (empty without ``ego_odometry_std``): the row
        :meth:`log` holds for it, for a vehicle that drove step ``k``."""
        if self.odometry_noise is None:
            return empty_odometry_returns()
        return OdometryReturns(
            step=np.array([k], dtype=np.int64),
            observer=np.array([observer], dtype=np.int64),
            values=np.array([self.controls[observer, k, ...].flat[0] + self.odometry_noise[k, observer]]),
            std=np.array([float(self.odometry_std)]),
        )

    def log(self, k: int, finish_steps: np.ndarray) -> EpisodeLog:
        """The :class:`~gtpslam_env.log.EpisodeLog` of steps ``0 … k``; ``finish_steps`` ``(N,)``
        holds the step each vehicle finished at, ``-1`` for one still driving (logged as ``k``)."""
        sc = self.scenario
        k1 = k + 1
        step, observer, landmark = np.nonzero(self.landmark_mask[:k1])
        values = self.landmark_values[step, observer, landmark]
        lm = LandmarkReturns(
            step=step.astype(np.int64),
            observer=observer.astype(np.int64),
            landmark=landmark.astype(np.int64),
            values=values,
            std=np.tile(self.range_bearing_std, (values.shape[0], 1)),
        )
        step, observer, slot = np.nonzero(self.relative_mask[:k1])
        values = self.relative_values[step, observer, slot]
        rel = RelativeReturns(
            step=step.astype(np.int64),
            observer=observer.astype(np.int64),
            target=self.others[observer, slot].astype(np.int64),
            values=values,
            std=np.tile(self.relative_std, (values.shape[0], 1)),
        )
        finish = np.where(finish_steps < 0, k, finish_steps)
        odometry = odometry_returns(self.controls[:, :k], finish, self.odometry_noise, self.odometry_std)
        return EpisodeLog.from_episode(
            config=sc.config,
            seed=sc.seed,
            states=self.states[:, :k1],
            controls=self.controls[:, :k],
            landmarks=sc.landmarks,
            landmark_kinds=sc.landmark_kinds,
            landmark_returns=lm,
            relative_returns=rel,
            true_game=sc.true_game,
            nominal_game=sc.nominal_game,
            finish_steps=finish,
            odometry=odometry,
        )
