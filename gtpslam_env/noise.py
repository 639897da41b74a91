"""Noise models: the single benchmark level σ and what it sets.

``σ = noise_std`` sets σ_range = σ [m], σ_relative = σ [m] and
σ_bearing = σ · bearing_scale [rad] (default 0.01 rad per unit σ: equal lateral
error at 100 m). Process noise and the initial-state perturbation are also drawn here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the sensor models."""

    range_std: float
    bearing_std: float
    relative_std: float

    @classmethod
    def from_level(cls, noise_std: float, bearing_scale: float = 0.01) -> SensorNoise:
        """The sensor noise set by the benchmark's single noise level ``noise_std``."""
        return cls(
            range_std=float(noise_std),
            bearing_std=float(noise_std) * float(bearing_scale),
            relative_std=float(noise_std),
        )

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> SensorNoise:
        return cls.from_level(config["noise_std"], config["bearing_scale"])

    @property
    def range_bearing_std(self) -> np.ndarray:
        """σ of a landmark return, ordered as :func:`gtpslam_env.sensors.range_bearing`."""
        return np.array([self.range_std, self.bearing_std])

    @property
    def relative_position_std(self) -> np.ndarray:
        """σ of an inter-vehicle return (x, y)."""
        return np.array([self.relative_std, self.relative_std])


def gaussian(rng: np.random.Generator, std: np.ndarray, shape: tuple[int, ...] = ()) -> np.ndarray:
    """Zero-mean Gaussian samples with per-component standard deviation ``std``."""
    std = np.asarray(std, dtype=float)
    return rng.standard_normal(shape + std.shape) * std
