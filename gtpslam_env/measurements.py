"""Measurement records: what the sensors returned, as arrays an estimator can batch."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LandmarkReturns:
    """Landmark lidar returns ``z = h(x_step^observer, ℓ_landmark) + noise``.

    ``values`` are (range [m], bearing [rad]); ``std`` their noise σ, row by row.
    """

    step: np.ndarray  # (M,) int
    observer: np.ndarray  # (M,) int
    landmark: np.ndarray  # (M,) int
    values: np.ndarray  # (M, 2)
    std: np.ndarray  # (M, 2)

    def __len__(self) -> int:
        return int(self.step.shape[0])

    def select(self, mask: np.ndarray) -> LandmarkReturns:
        return LandmarkReturns(*(a[mask] for a in (self.step, self.observer, self.landmark, self.values, self.std)))


@dataclass(frozen=True)
class RelativeReturns:
    """Inter-vehicle returns ``z = h̄(x_step^observer, x_step^target) + noise`` (planar, observer frame)."""

    step: np.ndarray  # (M,) int
    observer: np.ndarray  # (M,) int
    target: np.ndarray  # (M,) int
    values: np.ndarray  # (M, 2)
    std: np.ndarray  # (M, 2)

    def __len__(self) -> int:
        return int(self.step.shape[0])

    def select(self, mask: np.ndarray) -> RelativeReturns:
        return RelativeReturns(*(a[mask] for a in (self.step, self.observer, self.target, self.values, self.std)))


@dataclass(frozen=True)
class OdometryReturns:
    """Ego odometry: each vehicle's own applied yaw rate ``z = u_step + noise`` [rad/s].

    ``values`` ``(M,)`` the measured yaw rates, ``std`` ``(M,)`` their noise σ
    (config ``ego_odometry_std``); ``observer`` is the vehicle that commanded it.
    """

    step: np.ndarray  # (M,) int: the control u_step
    observer: np.ndarray  # (M,) int
    values: np.ndarray  # (M,)
    std: np.ndarray  # (M,)

    def __len__(self) -> int:
        return int(self.step.shape[0])

    def select(self, mask: np.ndarray) -> OdometryReturns:
        return OdometryReturns(*(a[mask] for a in (self.step, self.observer, self.values, self.std)))


def empty_landmark_returns() -> LandmarkReturns:
    z = np.zeros(0, dtype=np.int64)
    return LandmarkReturns(z, z.copy(), z.copy(), np.zeros((0, 2)), np.zeros((0, 2)))


def empty_relative_returns() -> RelativeReturns:
    z = np.zeros(0, dtype=np.int64)
    return RelativeReturns(z, z.copy(), z.copy(), np.zeros((0, 2)), np.zeros((0, 2)))


def empty_odometry_returns() -> OdometryReturns:
    z = np.zeros(0, dtype=np.int64)
    return OdometryReturns(z, z.copy(), np.zeros(0), np.zeros(0))
