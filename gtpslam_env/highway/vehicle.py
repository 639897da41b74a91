"""The constant-speed Dubins vehicle as a highway-env ``Vehicle`` (drawn, not driven)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.kinematics import Vehicle


class DubinsVehicle(Vehicle):
    """A highway-env vehicle that shows a Dubins vehicle's pose (:func:`gtpslam_env.dynamics.step`).

    The simulator (:class:`gtpslam_env.simulation.Simulation`) advances all vehicles at once
    with one vectorised step; the scene copies the resulting pose here (:meth:`set_pose`)
    when it draws a frame. Speed never changes.

    ``lane_index`` and ``lane`` are derived from the current position when read (the
    closest lane), so they never go stale and cost nothing when unused.
    """

    def __init__(self, road: Road | None, position: Sequence[float], heading: float = 0.0, speed: float = 0.0):
        super().__init__(road, position, heading, speed)
        self.action = {"steering": 0.0, "acceleration": 0.0}

    # lane_index / lane: computed on demand (Vehicle assigns them; those writes are ignored)
    @property
    def lane_index(self) -> LaneIndex | None:
        if self.road is None:
            return None
        return self.road.network.get_closest_lane_index(self.position, self.heading)

    @lane_index.setter
    def lane_index(self, value: Any) -> None:
        pass

    @property
    def lane(self):
        index = self.lane_index
        return None if index is None else self.road.network.get_lane(index)

    @lane.setter
    def lane(self, value: Any) -> None:
        pass

    @property
    def state(self) -> np.ndarray:
        """The Dubins state ``(px, py, θ)``."""
        return np.array([self.position[0], self.position[1], self.heading])

    def set_pose(self, x: float, y: float, heading: float) -> None:
        """Move the vehicle to a pose (cheap attribute writes, no lane look-up)."""
        self.position[0] = x
        self.position[1] = y
        self.heading = heading

    def on_state_update(self) -> None:
        # the lane is derived on demand; only the display history needs updating
        if self.road is not None and self.road.record_history:
            self.history.appendleft(self.create_from(self))
