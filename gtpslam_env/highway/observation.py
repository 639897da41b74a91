"""highway-env :class:`ObservationType` classes over the world's :class:`SensorFrame`.

highway-env's lidar cannot see landmarks: the world computes every vehicle's returns at
once, vectorised, into a :class:`~gtpslam_env.observation.SensorFrame` after each reset and
step, and these classes hand one vehicle's slice of it to highway-env's machinery. The
layout of an observation (the dict keys ``state``, ``lane_target``, ``progress``,
``landmarks``, ``landmarks_mask``, ``vehicles``, ``vehicles_mask``, and the flat ``Box`` of
``config["observation"] = "flat"``) is documented in :mod:`gtpslam_env.observation`, which
does not need highway-env; its names are re-exported here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.observation import ObservationType

from gtpslam_env.observation import (
    OBSERVATION_KEYS,
    SensorFrame,
    flat_layout,
    flat_space,
    observation_space,
    observation_spaces,
    unflatten,
)

if TYPE_CHECKING:
    from gtpslam_env.highway.world import HighwayWorld

__all__ = [
    "OBSERVATION_KEYS",
    "LandmarkLidarObservation",
    "SensorFrame",
    "SlamObservation",
    "VehicleObservation",
    "flat_layout",
    "flat_space",
    "observation_space",
    "observation_spaces",
    "unflatten",
]


class _FrameObservation(ObservationType):
    """A slice of the world's :class:`SensorFrame` for one observer vehicle."""

    KEYS: tuple[str, ...] = ()

    def __init__(self, env: HighwayWorld, observer: int = 0, **kwargs: Any) -> None:
        super().__init__(env)
        self.observer = int(observer)
        parts = observation_spaces(env.env_config)
        self._space = spaces.Dict({key: parts[key] for key in self.KEYS})

    def space(self) -> spaces.Space:
        """The observation space (the same object on every call)."""
        return self._space

    def observe(self) -> dict[str, np.ndarray]:
        frame = self.env.frame
        if frame is None:
            raise RuntimeError("the world has not been reset: there is nothing to observe yet")
        i = self.observer
        return {key: getattr(frame, key)[i] for key in self.KEYS}


class LandmarkLidarObservation(_FrameObservation):
    """The observer's landmark lidar: ``"landmarks"`` ``(L, 2)`` (range, bearing) and ``"landmarks_mask"``."""

    KEYS = ("landmarks", "landmarks_mask")


class VehicleObservation(_FrameObservation):
    """The observer's inter-vehicle sensor: ``"vehicles"`` ``(N-1, 2)`` and ``"vehicles_mask"``."""

    KEYS = ("vehicles", "vehicles_mask")


class SlamObservation(_FrameObservation):
    """A vehicle's full observation: the ``Dict`` of every key or, with
    ``config["observation"] = "flat"``, the flat ``Box`` (see :mod:`gtpslam_env.observation`)."""

    KEYS = OBSERVATION_KEYS

    def __init__(self, env: HighwayWorld, observer: int = 0, **kwargs: Any) -> None:
        ObservationType.__init__(self, env)
        self.observer = int(observer)
        self.flat = env.env_config["observation"] == "flat"
        self._space = observation_space(env.env_config)

    def observe(self) -> dict[str, np.ndarray] | np.ndarray:
        frame = self.env.frame
        if frame is None:
            raise RuntimeError("the world has not been reset: there is nothing to observe yet")
        return frame.flat[self.observer] if self.flat else frame.observation(self.observer)
