"""Observation types built on :mod:`gtpslam_env.sensors` (highway-env's lidar cannot see landmarks).

The world computes every vehicle's returns at once, vectorised, into a :class:`SensorFrame`
after each reset and step; these highway-env :class:`ObservationType` classes hand one
vehicle's slice of that frame to a policy. Layout (``L`` landmarks, ``N`` vehicles):

- ``"state"`` ``(3,)``: the vehicle's own true state ``(px, py, θ)``;
- ``"landmarks"`` ``(L, 2)``: its noisy ``(range, bearing)`` return of each landmark (slot
  ``l`` is landmark ``l``), zeros where there is no return;
- ``"landmarks_mask"`` ``(L,)``: 1 where slot ``l`` holds a return (the landmark is within
  ``sensing_range`` and ``field_of_view``), else 0;
- ``"vehicles"`` ``(N-1, 2)``: the noisy planar positions of the other vehicles in its frame,
  ``R(θ)ᵀ (p_j − p)``, other vehicles in index order, zeros where there is no return;
- ``"vehicles_mask"`` ``(N-1,)``: 1 where slot holds a return (that vehicle is still driving).

Masks are ``int8`` 0/1 boxes (``MultiBinary`` cannot have zero entries). Noisy values are
unbounded (Gaussian noise); ``"state"`` is bounded by how far a vehicle can drive in the
horizon.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.observation import ObservationType

from gtpslam_env.config import horizon

if TYPE_CHECKING:
    from gtpslam_env.highway.world import HighwayWorld

OBSERVATION_KEYS = ("state", "landmarks", "landmarks_mask", "vehicles", "vehicles_mask")


@dataclass(frozen=True)
class SensorFrame:
    """Every vehicle's observation at one step, batched over vehicles (first axis).

    Arrays are freshly allocated each step, so a vehicle's observation (views into them)
    is never overwritten by later steps.
    """

    state: np.ndarray  # (N, 3)
    landmarks: np.ndarray  # (N, L, 2)
    landmarks_mask: np.ndarray  # (N, L) int8
    vehicles: np.ndarray  # (N, N-1, 2)
    vehicles_mask: np.ndarray  # (N, N-1) int8

    def observation(self, i: int) -> dict[str, np.ndarray]:
        """Vehicle ``i``'s observation dict (views into the frame)."""
        return {
            "state": self.state[i],
            "landmarks": self.landmarks[i],
            "landmarks_mask": self.landmarks_mask[i],
            "vehicles": self.vehicles[i],
            "vehicles_mask": self.vehicles_mask[i],
        }


def observation_spaces(config: Mapping[str, Any]) -> dict[str, spaces.Space]:
    """The component spaces of one vehicle's observation for a validated config."""
    n = len(config["start_lanes"])
    n_landmarks = int(config["landmarks_count"])
    reach = horizon(config) * config["speed"] * config["dt"] + 50.0
    offsets = np.asarray(config["start_offsets"], dtype=float)
    top = (config["lanes_count"] - 1) * config["lane_width"]
    state_low = np.array([offsets.min() - reach, -reach, -math.pi])
    state_high = np.array([offsets.max() + reach, top + reach, math.pi])
    lm_low = np.tile([-np.inf, -math.pi], (n_landmarks, 1))
    lm_high = np.tile([np.inf, math.pi], (n_landmarks, 1))
    return {
        "state": spaces.Box(state_low, state_high, dtype=np.float64),
        "landmarks": spaces.Box(lm_low, lm_high, shape=(n_landmarks, 2), dtype=np.float64),
        "landmarks_mask": spaces.Box(0, 1, shape=(n_landmarks,), dtype=np.int8),
        "vehicles": spaces.Box(-np.inf, np.inf, shape=(n - 1, 2), dtype=np.float64),
        "vehicles_mask": spaces.Box(0, 1, shape=(n - 1,), dtype=np.int8),
    }


class _FrameObservation(ObservationType):
    """A slice of the world's :class:`SensorFrame` for one observer vehicle."""

    KEYS: tuple[str, ...] = ()

    def __init__(self, env: HighwayWorld, observer: int = 0, **kwargs: Any) -> None:
        super().__init__(env)
        self.observer = int(observer)
        parts = observation_spaces(env.env_config)
        self._space = spaces.Dict({key: parts[key] for key in self.KEYS})

    def space(self) -> spaces.Dict:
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
    """A vehicle's full observation: its state, landmark returns and inter-vehicle returns."""

    KEYS = OBSERVATION_KEYS

    def observe(self) -> dict[str, np.ndarray]:
        frame = self.env.frame
        if frame is None:
            raise RuntimeError("the world has not been reset: there is nothing to observe yet")
        return frame.observation(self.observer)
