r"""The road (:mod:`gtpslam_env.road`) as a highway-env :class:`~highway_env.road.road.RoadNetwork`.

The straight road: ``StraightLane``\ s along +x; with ``ramp_end`` set, lane 0 is an on-ramp: drawn
up to ``ramp_end``, after which lane 1's outer line is continuous (the road's edge). The ring:
each lane a circle of ``CircularLane`` quarter arcs (highway-env's roundabout layout) around the
ring's centre, in the driving direction.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

from gtpslam_env.config import horizon, vehicle_speeds

ROAD_MARGIN = 50.0  # [m] of road drawn before the first start and after the last reachable x


def road_extent(config: Mapping[str, Any]) -> tuple[float, float]:
    """The x range ``(start, end)`` [m] of the drawn road: slightly longer than ``road_length`` and
    than the distance the vehicles can cover in the horizon, so the episode ends on the road."""
    offsets = np.asarray(config["start_offsets"], dtype=float)
    reach = horizon(config) * float(vehicle_speeds(config).max()) * config["dt"]
    start = min(0.0, float(offsets.min())) - ROAD_MARGIN
    end = max(float(config["road_length"]), float(offsets.max()) + reach) + ROAD_MARGIN
    return start, end


def ring_network(config: Mapping[str, Any]) -> RoadNetwork:
    """``lanes_count`` concentric circular lanes of the ring (lane ``i`` of radius
    ``ring_radius − i · lane_width`` around ``(0, ring_radius)``), four quarter arcs each between
    nodes ``"q0" … "q3"``, in the driving (counter-clockwise, increasing-angle) direction."""
    from gtpslam_env.scenario import make_road

    road = make_road(config)
    lanes = config["lanes_count"]
    width = float(config["lane_width"])
    limit = float(vehicle_speeds(config).max())
    net = RoadNetwork()
    nodes = [f"q{q}" for q in range(4)]
    for i in range(lanes):
        # highway-env's lateral axis points to the centre for increasing-angle lanes, as the ring's d
        line_types = (  # CONTINUOUS (a curve): highway-env draws CONTINUOUS_LINE as one straight stripe
            LineType.CONTINUOUS if i == 0 else LineType.STRIPED,
            LineType.CONTINUOUS if i == lanes - 1 else LineType.NONE,
        )
        for q in range(4):
            start = -np.pi / 2 + q * np.pi / 2
            lane = CircularLane(
                road.center,
                road.radius - float(road.lane_centers[i]),
                start,
                start + np.pi / 2,
                clockwise=True,  # increasing phase (highway-env's screen y points down)
                width=width,
                line_types=line_types,
                speed_limit=limit,
            )
            net.add_lane(nodes[q], nodes[(q + 1) % 4], lane)
    return net


def highway_network(config: Mapping[str, Any]) -> RoadNetwork:
    """The config's road as a highway-env network: :func:`ring_network` for a ring, else
    ``lanes_count`` straight lanes of ``lane_width`` along +x, lane ``i`` centred at
    ``y = i · lane_width`` (highway-env's convention), between nodes ``"0"`` and ``"1"``; with a
    ramp, lane 0 runs from ``"0"`` to ``"ramp"`` only and lane 1 is split there."""
    if config.get("road_shape", "straight") == "ring":
        return ring_network(config)
    start, end = road_extent(config)
    lanes = config["lanes_count"]
    width = float(config["lane_width"])
    limit = float(vehicle_speeds(config).max())
    ramp = config.get("ramp_end")
    net = RoadNetwork()
    for i in range(lanes):
        y = i * width
        line_types = (
            LineType.CONTINUOUS_LINE if i == 0 else LineType.STRIPED,
            LineType.CONTINUOUS_LINE if i == lanes - 1 else LineType.NONE,
        )
        if ramp is None or i > 1:
            net.add_lane(
                "0", "1", StraightLane([start, y], [end, y], width=width, line_types=line_types, speed_limit=limit)
            )
        elif i == 0:
            net.add_lane(
                "0", "ramp", StraightLane([start, y], [ramp, y], width=width, line_types=line_types, speed_limit=limit)
            )
        else:
            net.add_lane(
                "0", "ramp", StraightLane([start, y], [ramp, y], width=width, line_types=line_types, speed_limit=limit)
            )
            after = (LineType.CONTINUOUS_LINE, line_types[1])
            net.add_lane(
                "ramp", "1", StraightLane([ramp, y], [end, y], width=width, line_types=after, speed_limit=limit)
            )
    return net
