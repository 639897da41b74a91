"""The highway-env adapter: road, Dubins vehicles and landmarks as highway-env objects, and
:class:`HighwayScene`, which draws a :class:`~gtpslam_env.simulation.Simulation` with
highway-env's viewer.

Importing this package imports highway-env (and pygame); ``import gtpslam_env`` does not,
nor does the simulator (:mod:`gtpslam_env.simulation`).
"""

from __future__ import annotations

from gtpslam_env.errors import ActionError, AgentKeyError, EpisodeOverError
from gtpslam_env.highway.objects import LandmarkObject
from gtpslam_env.highway.road import highway_network, road_extent
from gtpslam_env.highway.scene import HighwayScene
from gtpslam_env.highway.vehicle import DubinsVehicle

__all__ = [
    "ActionError",
    "AgentKeyError",
    "DubinsVehicle",
    "EpisodeOverError",
    "HighwayScene",
    "LandmarkObject",
    "highway_network",
    "road_extent",
]
