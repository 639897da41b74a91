"""The highway-env integration: road, Dubins vehicles, landmarks, yaw-rate action, sensor
observations, and :class:`HighwayWorld`, the simulator behind both environment front ends.

Importing this package imports highway-env (and pygame); ``import gtpslam_env`` does not.
"""

from __future__ import annotations

from gtpslam_env.highway.action import YawRateAction, yaw_rate
from gtpslam_env.highway.errors import ActionError, AgentKeyError, EpisodeOverError
from gtpslam_env.highway.objects import LandmarkObject
from gtpslam_env.highway.observation import (
    LandmarkLidarObservation,
    SensorFrame,
    SlamObservation,
    VehicleObservation,
    observation_spaces,
)
from gtpslam_env.highway.road import highway_network, road_extent
from gtpslam_env.highway.vehicle import DubinsVehicle
from gtpslam_env.highway.world import HighwayWorld, StepOutcome, agent_names

__all__ = [
    "ActionError",
    "AgentKeyError",
    "DubinsVehicle",
    "EpisodeOverError",
    "HighwayWorld",
    "LandmarkLidarObservation",
    "LandmarkObject",
    "SensorFrame",
    "SlamObservation",
    "StepOutcome",
    "VehicleObservation",
    "YawRateAction",
    "agent_names",
    "highway_network",
    "observation_spaces",
    "road_extent",
    "yaw_rate",
]
