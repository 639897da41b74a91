"""Landmarks as highway-env road objects (drawn by highway-env's road graphics)."""

from __future__ import annotations

from collections.abc import Sequence

from highway_env.vehicle.objects import Landmark

# drawn footprint (length, width) [m] of each kind in gtpslam_env.scenario.LANDMARK_KINDS,
# larger than life so a landmark is a few pixels wide at the default 5 px/m
LANDMARK_SIZES: dict[str, tuple[float, float]] = {
    "speed_limit_sign": (3.0, 3.0),
    "exit_sign": (4.0, 2.0),
    "light_pole": (2.0, 2.0),
}


class LandmarkObject(Landmark):
    """A roadside landmark (sign or pole) on the highway-env road.

    Not collidable: vehicles pass it (it stands beyond the road edge anyway). highway-env
    draws a :class:`~highway_env.vehicle.objects.Landmark` blue, and green when ``hit``;
    the world sets ``hit`` on the landmarks the observer currently measures, so a rendered
    frame shows the lidar returns.
    """

    def __init__(self, position: Sequence[float], kind: str = "speed_limit_sign", index: int = -1) -> None:
        self.LENGTH, self.WIDTH = LANDMARK_SIZES.get(kind, (1.0, 1.0))
        super().__init__(None, position, 0.0, 0.0)  # road set by the world (skips a lane look-up)
        self.kind = kind
        self.index = index
        self.collidable = False
        self.check_collisions = False
