"""The straight highway as a highway-env :class:`~highway_env.road.road.RoadNetwork`."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import RoadNetwork

from gtpslam_env.config import horizon

ROAD_MARGIN = 50.0  # [m] of road drawn before the first start and after the last reachable x


def road_extent(config: Mapping[str, Any]) -> tuple[float, float]:
    """The x range ``(start, end)`` [m] of the drawn road: slightly longer than ``road_length`` and
    than the distance the vehicles can cover in the horizon, so the episode ends on the road."""
    offsets = np.asarray(config["start_offsets"], dtype=float)
    reach = horizon(config) * config["speed"] * config["dt"]
    start = min(0.0, float(offsets.min())) - ROAD_MARGIN
    end = max(float(config["road_length"]), float(offsets.max()) + reach) + ROAD_MARGIN
    return start, end


def highway_network(config: Mapping[str, Any]) -> RoadNetwork:
    """``lanes_count`` straight lanes of ``lane_width`` along +x, lane ``i`` centred at
    ``y = i · lane_width`` (highway-env's convention), between nodes ``"0"`` and ``"1"``."""
    start, end = road_extent(config)
    lanes = config["lanes_count"]
    width = float(config["lane_width"])
    net = RoadNetwork()
    for i in range(lanes):
        y = i * width
        line_types = (
            LineType.CONTINUOUS_LINE if i == 0 else LineType.STRIPED,
            LineType.CONTINUOUS_LINE if i == lanes - 1 else LineType.NONE,
        )
        net.add_lane(
            "0",
            "1",
            StraightLane([start, y], [end, y], width=width, line_types=line_types, speed_limit=config["speed"]),
        )
    return net
