"""The highway-env adapter: the road, vehicles and landmarks as highway-env objects, and the picture.

:class:`HighwayScene` mirrors a :class:`~gtpslam_env.simulation.Simulation` in highway-env's
objects (a :class:`~highway_env.road.road.Road` on :func:`~gtpslam_env.highway.road.highway_network`,
one :class:`~gtpslam_env.highway.vehicle.DubinsVehicle` per vehicle, one
:class:`~gtpslam_env.highway.objects.LandmarkObject` per landmark) and draws frames with
highway-env's viewer. The simulation never reads these objects: the objects are made at an
episode's first frame (:meth:`HighwayScene.attach`) and poses are copied to them only when a frame is
drawn, so an episode without rendering costs nothing here.

A frame, centred on the observer (``config["observer"]``, the ego by default), shows the
road; the landmarks (highway-env's blue, green while the observer measures them); the
observer's returns of this step as rays from it to where each return places the landmark
(teal) or vehicle (orange), so the sensor noise shows; and the vehicles (the ego green,
others yellow, red after a collision). The view is centred on the observer, so at the
default 5 px/m and 900 px it spans ±90 m, about the default 100 m ``sensing_range``.

Headless runs stay quiet: when ``XDG_RUNTIME_DIR`` is unset, a private one is made before
pygame's display starts (SDL would print "XDG_RUNTIME_DIR is invalid or not set").
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from typing import Any

import numpy as np
import pygame
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.graphics import EnvViewer
from highway_env.road.graphics import RoadGraphics
from highway_env.road.road import Road
from highway_env.vehicle.graphics import VehicleGraphics

from gtpslam_env import sensors
from gtpslam_env.config import vehicle_speeds
from gtpslam_env.errors import EpisodeOverError
from gtpslam_env.highway.objects import LandmarkObject
from gtpslam_env.highway.road import highway_network
from gtpslam_env.highway.vehicle import DubinsVehicle
from gtpslam_env.simulation import Simulation

EGO_COLOR = VehicleGraphics.EGO_COLOR
OTHER_COLOR = VehicleGraphics.YELLOW
CRASHED_COLOR = VehicleGraphics.RED
LANDMARK_RAY_COLOR = (0, 230, 170)  # teal: a landmark return of the observer
VEHICLE_RAY_COLOR = (255, 150, 40)  # orange: an inter-vehicle return of the observer
RENDER_MODES = ("human", "rgb_array")


def quiet_headless_display() -> None:
    """Give SDL a private ``XDG_RUNTIME_DIR`` when none is set (it prints an error otherwise)."""
    if not os.environ.get("XDG_RUNTIME_DIR"):
        os.environ["XDG_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="gtpslam-xdg-")


class SceneViewer(EnvViewer):
    """highway-env's :class:`EnvViewer`, drawing the sensing rays between the road and the traffic."""

    def __init__(self, scene: HighwayScene) -> None:
        super().__init__(scene)
        self.enabled = True  # EnvViewer stops drawing under SDL_VIDEODRIVER=dummy; we draw headless

    def display(self) -> None:
        scene: HighwayScene = self.env
        surface = self.sim_surface
        surface.move_display_window_to(self.window_position())
        RoadGraphics.display(scene.road, surface)
        scene.draw_returns(surface)
        RoadGraphics.display_road_objects(scene.road, surface, offscreen=self.offscreen)
        RoadGraphics.display_traffic(scene.road, surface, offscreen=self.offscreen)
        if not self.offscreen:
            self.screen.blit(surface, (0, 0))
            pygame.display.flip()


class HighwayScene:
    """highway-env's picture of a simulation (see the module docstring).

    Duck-types the part of highway-env's ``AbstractEnv`` its viewer reads (``config``,
    ``road``, ``vehicle``, ``action_type``, ``observation_type``, ``close``).

    Args:
        config: a validated config.
        render_mode: ``None``, ``"human"`` or ``"rgb_array"``.
    """

    def __init__(self, config: Mapping[str, Any], render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode = {render_mode!r} is invalid: expected None, 'human' or 'rgb_array'")
        self.render_mode = render_mode
        self.env_config = config
        self.network = highway_network(config)
        hz = 1.0 / config["dt"]
        self.config = AbstractEnv.default_config()
        self.config.update(
            {
                "simulation_frequency": hz,
                "policy_frequency": hz,
                "screen_width": config["screen_width"],
                "screen_height": config["screen_height"],
                "scaling": config["scaling"],
                "centering_position": [0.5, 0.5],  # the landmarks behind, still in range, show too
                "offscreen_rendering": render_mode != "human",
            }
        )
        self.observer = int(config["observer"])
        self._road: Road | None = None
        self._vehicles: list[DubinsVehicle] = []
        self.viewer: SceneViewer | None = None
        self.action_type = None
        self.observation_type = None
        self._sim: Simulation | None = None
        self._built: Any = None  # the scenario whose objects were made (None: not yet)

    @property
    def road(self) -> Road | None:
        """The highway-env road with the vehicles and landmarks of the current episode (``None`` before
        the first :meth:`attach`; made at the first access of an episode)."""
        self._ensure_built()
        return self._road

    @property
    def controlled_vehicles(self) -> list[DubinsVehicle]:
        """One :class:`~gtpslam_env.highway.vehicle.DubinsVehicle` per vehicle, the ego first."""
        self._ensure_built()
        return self._vehicles

    @property
    def vehicle(self) -> DubinsVehicle | None:
        """The observer's vehicle (the viewer centres on it)."""
        return self.controlled_vehicles[self.observer] if self.controlled_vehicles else None

    def attach(self, sim: Simulation) -> None:
        """Follow ``sim``'s new episode; its highway-env objects are made when first needed (a frame, or
        :attr:`road`/:attr:`controlled_vehicles` read), so an episode that is never drawn builds none."""
        self._sim = sim
        self._built = None

    def _ensure_built(self) -> None:
        sim = self._sim
        if sim is not None and self._built is not sim.scenario:
            self.build(sim)

    def build(self, sim: Simulation) -> None:
        """Make the highway-env road, vehicles and landmarks of ``sim``'s episode now (at its current poses)."""
        sc = sim.scenario
        road = Road(network=self.network, np_random=np.random.default_rng(0), record_history=False)
        vehicles = []
        speeds = vehicle_speeds(sim.config)
        for i, (x, y, heading) in enumerate(sim.states.tolist()):
            v = DubinsVehicle(road, [x, y], heading, float(speeds[i]))
            v.color = EGO_COLOR if i == 0 else OTHER_COLOR
            vehicles.append(v)
        road.vehicles = list(vehicles)
        for index, (position, kind) in enumerate(zip(sc.landmarks, sc.landmark_kinds, strict=True)):
            obj = LandmarkObject(position, str(kind), index)
            obj.road = road
            road.objects.append(obj)
        self._road = road
        self._vehicles = vehicles
        self._sim = sim
        self._built = sc

    def sync(self) -> None:
        """Copy the simulation's poses, crashes and the observer's landmark returns to the objects."""
        sim = self._sim
        rows = sim.states.tolist()
        for v, (x, y, heading), hit in zip(self.controlled_vehicles, rows, sim.crashed.tolist(), strict=True):
            v.set_pose(x, y, heading)
            if hit:
                v.color, v.crashed = CRASHED_COLOR, True
        mask = sim.frame.landmarks_mask[self.observer]
        for obj, seen in zip(self.road.objects, mask.tolist(), strict=True):
            obj.hit = bool(seen)

    def draw_returns(self, surface) -> None:
        """The observer's returns of this step, as rays (world → pixels)."""
        sim, i = self._sim, self.observer
        frame = sim.frame
        state = frame.state[i]
        origin = surface.vec2pix(state[:2])
        seen = frame.landmarks_mask[i].astype(bool)
        for point in sensors.landmark_from_range_bearing(state, frame.landmarks[i][seen]):
            pygame.draw.line(surface, LANDMARK_RAY_COLOR, origin, surface.vec2pix(point), 1)
        seen = frame.vehicles_mask[i].astype(bool)
        for point in sensors.position_from_relative(state, frame.vehicles[i][seen]):
            pygame.draw.line(surface, VEHICLE_RAY_COLOR, origin, surface.vec2pix(point), 2)

    def render(self) -> np.ndarray | None:
        """Draw the current step: an ``(H, W, 3)`` uint8 array (``"rgb_array"``) or a window (``"human"``)."""
        if self.render_mode is None:
            import gymnasium as gym

            gym.logger.warn("render() called with render_mode=None: pass render_mode='rgb_array' or 'human'")
            return None
        if self.road is None:
            raise EpisodeOverError("render before reset: call reset() to start an episode")
        self.sync()
        if self.viewer is None:
            quiet_headless_display()
            self.viewer = SceneViewer(self)
        self.viewer.display()
        if self.render_mode == "human":
            self.viewer.handle_events()
            return None
        return self.viewer.get_image()

    def close(self) -> None:
        """Close the viewer, if any (safe to call twice)."""
        if self.viewer is not None:
            self.viewer.close()
        self.viewer = None
