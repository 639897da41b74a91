"""The simulator: road, vehicles and landmarks on highway-env, advanced with one vectorised step.

:class:`HighwayWorld` subclasses highway-env's :class:`~highway_env.envs.common.abstract.AbstractEnv`
so highway-env's viewer (``render``), ``EnvViewer`` and video recording work unchanged; it
does not use highway-env's ``Road.act``/``Road.step`` machinery. Each step

1. advances all vehicles at once with :func:`gtpslam_env.dynamics.step` plus process noise
   ``w ~ N(0, diag(process_noise_std)²)`` drawn from the seed's ``"process"`` stream;
2. writes the poses back to the highway-env vehicle objects (for rendering);
3. computes every vehicle's sensor returns with :mod:`gtpslam_env.sensors`, noise drawn
   from the ``"sensors"`` stream (so the truth never depends on the noise level);
   landmarks outside ``sensing_range``/``field_of_view`` give no return;
4. detects collisions (a distance pre-filter, then highway-env's polygon test for the few
   close pairs) and vehicles leaving the road (centre beyond a road edge);
5. computes each vehicle's stage cost with :func:`gtpslam_env.game.stage_costs` on the
   drivers' true game (the reward is minus it).

A vehicle that finishes (collision or off road, when those terminate) stops taking part:
it no longer senses, is sensed, collides or is rewarded, and is drawn where it finished
(red after a collision). So that every vehicle keeps ``K+1`` states in the log, its state
continues with zero yaw rate and no process noise (the motion model, exactly).

The front ends (:class:`gtpslam_env.envs.HighwayEnv`, :class:`gtpslam_env.envs.HighwayParallelEnv`)
drive it through :meth:`HighwayWorld.new_episode` and :meth:`HighwayWorld.step_all`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import gymnasium as gym
import numpy as np
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.graphics import EnvViewer
from highway_env.road.road import Road
from highway_env.vehicle.graphics import VehicleGraphics

from gtpslam_env import dynamics, sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.game import Game, stage_costs
from gtpslam_env.highway.action import YawRateAction
from gtpslam_env.highway.errors import EpisodeOverError
from gtpslam_env.highway.objects import LandmarkObject
from gtpslam_env.highway.observation import SlamObservation
from gtpslam_env.highway.road import highway_network
from gtpslam_env.highway.vehicle import DubinsVehicle
from gtpslam_env.log import EpisodeLog
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns
from gtpslam_env.noise import SensorNoise, gaussian
from gtpslam_env.observation import (
    SensorFrame,
    flat_layout,
    flatten_frame,
    lane_target_table,
    observation_space,
    progress_table,
)
from gtpslam_env.reward import RewardWeights, rewards
from gtpslam_env.scenario import Scenario, make_scenario, random_streams

EGO_COLOR = VehicleGraphics.EGO_COLOR
OTHER_COLOR = VehicleGraphics.YELLOW
CRASHED_COLOR = VehicleGraphics.RED


def agent_names(n: int) -> list[str]:
    """The agent names ``vehicle_0 … vehicle_{n-1}`` (``vehicle_0`` is the ego)."""
    return [f"vehicle_{i}" for i in range(n)]


@dataclass(frozen=True)
class StepOutcome:
    """What one world step produced, per vehicle (arrays of length N).

    Entries of vehicles that had already finished before this step are meaningless
    (``costs`` is NaN there); ``stepped`` marks the vehicles that took part.
    """

    step: int  # the step index k of the states just reached
    stepped: np.ndarray  # (N,) bool: driving at the start of this step
    costs: np.ndarray  # (N,) stage cost of reaching x_k (gtpslam_env.game.stage_costs)
    rewards: np.ndarray  # (N,) the RL reward of the step (gtpslam_env.reward.rewards)
    collision: np.ndarray  # (N,) bool
    off_road: np.ndarray  # (N,) bool
    terminated: np.ndarray  # (N,) bool: finished at this step by collision / leaving the road
    truncated: bool  # the horizon was reached


class HighwayWorld(AbstractEnv):
    """The four-vehicle highway simulator (see the module docstring).

    Args:
        config: overrides of :func:`gtpslam_env.config.default_config`, validated.
        render_mode: ``None``, ``"human"`` or ``"rgb_array"``.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 5}

    def __init__(self, config: Mapping[str, Any] | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode = {render_mode!r} is invalid: expected None, 'human' or 'rgb_array'")
        self._overrides: dict[str, Any] = dict(config or {})
        self.env_config = validate_config(config)
        self.n_vehicles = len(self.env_config["start_lanes"])
        self.agent_names = agent_names(self.n_vehicles)
        self.scenario: Scenario | None = None
        self.frame: SensorFrame | None = None
        self.states: np.ndarray | None = None
        self.k = 0
        self._network = highway_network(self.env_config)
        self._in_init = True
        super().__init__(config=None, render_mode=render_mode)  # calls configure, define_spaces, reset
        self._in_init = False

    # --- highway-env configuration and spaces ------------------------------------------

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({"observation": {"type": "gtpslam_env.SlamObservation"}, "action": {"type": "YawRateAction"}})
        return config

    def configure(self, config: Mapping[str, Any] | None) -> None:
        """Change config keys; they take effect at the next reset.

        Keys that would change an observation or action space raise
        :class:`~gtpslam_env.config.ConfigError`: make a new environment for those.
        """
        if config:
            merged = {**self._overrides, **config}
            new = validate_config(merged)
            if observation_space(new) != observation_space(self.env_config) or (
                new["max_yaw_rate"] != self.env_config["max_yaw_rate"]
            ):
                raise ConfigError(
                    f"configure({dict(config)!r}) would change the observation or action spaces: "
                    "expected keys that keep them; create a new environment instead"
                )
            previous = self._overrides, self.env_config
            self._overrides, self.env_config = merged, new
            try:
                self._configured()
            except Exception:
                self._overrides, self.env_config = previous
                raise
            self._network = highway_network(new)
        hz = 1.0 / self.env_config["dt"]
        self.config.update(
            {
                "simulation_frequency": hz,
                "policy_frequency": hz,
                "screen_width": self.env_config["screen_width"],
                "screen_height": self.env_config["screen_height"],
                "scaling": self.env_config["scaling"],
                "offscreen_rendering": self.render_mode != "human",
            }
        )
        self.config.update(self.env_config)
        self.update_metadata()

    def _configured(self) -> None:
        """Hook for front ends: the config changed (rebuild what depends on it)."""

    def update_metadata(self, video_real_time_ratio: float = 1.0) -> None:
        # an instance dict: highway-env writes render_fps into the class-level metadata
        self.metadata = {**type(self).metadata, "render_fps": self.env_config["render_fps"]}

    def define_spaces(self) -> None:
        """One observation type and one action type per vehicle; vehicle_0's are the env's spaces."""
        m = self.env_config["max_yaw_rate"]
        self.observation_types = [SlamObservation(self, i) for i in range(self.n_vehicles)]
        self.action_types = [YawRateAction(self, m) for _ in range(self.n_vehicles)]
        self.observation_type = self.observation_types[0]
        self.action_type = self.action_types[0]
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    # --- episodes ---------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if self._in_init:  # AbstractEnv.__init__ resets; an episode starts at the caller's reset
            return None
        raise NotImplementedError(
            "HighwayWorld is the simulator behind gtpslam_env's HighwayEnv and HighwayParallelEnv: "
            "use those, or new_episode() and step_all()"
        )

    def step(self, action):
        raise NotImplementedError(
            "HighwayWorld is the simulator behind gtpslam_env's HighwayEnv and HighwayParallelEnv: "
            "use those, or new_episode() and step_all()"
        )

    def new_episode(self, seed: int | None = None) -> None:
        """Start an episode: the scenario of ``seed`` (``None``: the next seed of the env's
        generator, itself seeded by the last explicit seed), vehicles at their perturbed initial
        states, and every vehicle's returns at step 0."""
        gym.Env.reset(self, seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(2**31 - 1))
        cfg = self.env_config
        sc = make_scenario(cfg, seed)
        streams = random_streams(seed)
        self.scenario = sc
        self._process_rng = streams["process"]
        self._sensor_rng = streams["sensors"]
        self._process_std = np.asarray(cfg["process_noise_std"], dtype=float)
        self._process_on = bool(np.any(self._process_std > 0.0))
        noise = SensorNoise.from_config(cfg)
        self._rb_std = noise.range_bearing_std
        self._rel_std = noise.relative_position_std
        self._speed, self._dt = float(cfg["speed"]), float(cfg["dt"])
        self._sensing = (cfg["sensing_range"], cfg["field_of_view"])
        self._vehicle_sensing = (cfg["vehicle_sensing_range"], cfg["vehicle_field_of_view"])
        self._vehicle_limited = any(v is not None for v in self._vehicle_sensing)
        self._terminate = (bool(cfg["terminate_on_collision"]), bool(cfg["terminate_off_road"]))
        self._weights = RewardWeights.from_config(cfg)
        self._flat = cfg["observation"] == "flat"
        self._flat_layout = flat_layout(cfg)
        self._edges = sc.road_edges
        self._landmarks = sc.landmarks

        n, n_lm, k_max = sc.n_vehicles, sc.landmarks.shape[0], sc.horizon
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64).reshape(n, n - 1)
        self._pairs = np.triu_indices(n, 1)
        self._diag2 = DubinsVehicle.LENGTH**2 + DubinsVehicle.WIDTH**2  # both are vehicle-sized
        self._states_hist = np.empty((n, k_max + 1, 3))
        self._controls_hist = np.zeros((n, k_max))
        self._lm_hist = np.zeros((k_max + 1, n, n_lm, 2))
        self._lm_mask_hist = np.zeros((k_max + 1, n, n_lm), dtype=bool)
        self._rel_hist = np.zeros((k_max + 1, n, n - 1, 2))
        self._rel_mask_hist = np.zeros((k_max + 1, n, n - 1), dtype=bool)
        self._lane_target_table = lane_target_table(sc.true_game.lane_targets, self._dt)
        self._progress_table = progress_table(k_max, n)
        self.active = np.ones(n, dtype=bool)
        self._all_active = True
        self._game = sc.true_game
        self.finish_steps = np.full(n, -1, dtype=np.int64)
        self.k = 0
        self.states = sc.initial_states.copy()
        self._states_hist[:, 0] = self.states
        self._build_scene()
        self._sense()
        self.collision, self.off_road = self._contacts()
        if self.render_mode == "human":
            self.render()

    def _build_scene(self) -> None:
        sc = self.scenario
        road = Road(network=self._network, np_random=self.np_random, record_history=False)
        vehicles = []
        for i, (x, y, heading) in enumerate(self.states.tolist()):
            v = DubinsVehicle(road, [x, y], heading, self._speed)
            v.color = EGO_COLOR if i == 0 else OTHER_COLOR
            vehicles.append(v)
        road.vehicles = list(vehicles)
        for index, (position, kind) in enumerate(zip(sc.landmarks, sc.landmark_kinds, strict=True)):
            obj = LandmarkObject(position, str(kind), index)
            obj.road = road
            road.objects.append(obj)
        for action_type, v in zip(self.action_types, vehicles, strict=True):
            action_type.controlled_vehicle = v
        self.road = road
        self.controlled_vehicles = vehicles
        self.time = 0.0
        self.steps = 0
        self.done = False

    def step_all(self, controls: np.ndarray) -> StepOutcome:
        """Advance every vehicle by one step with yaw rates ``controls`` ``(N,)`` [rad/s].

        ``controls`` must already be valid (finite, within the bound): the front ends
        validate and clip actions. Entries of finished vehicles are ignored.
        """
        if self.scenario is None:
            raise EpisodeOverError("step before reset: call reset() to start an episode")
        if self.done:
            raise EpisodeOverError(
                f"the episode is over (it ended at step {self.k} of {self.scenario.horizon}): call reset() first"
            )
        stepped = self.active.copy()
        x_before = self.states[:, 0]
        controls = np.asarray(controls, dtype=float)
        if not self._all_active:
            controls = np.where(stepped, controls, 0.0)
        new = dynamics.step(self.states, controls, self._speed, self._dt)
        if self._process_on:
            w = gaussian(self._process_rng, self._process_std, (self.n_vehicles,))
            if not self._all_active:
                w *= stepped[:, None]
            new += w
            new[:, 2] = wrap_angle(new[:, 2])
        self.k += 1
        k = self.k
        self.states = new
        self._states_hist[:, k] = new
        self._controls_hist[:, k - 1] = controls
        self.time += self._dt
        self.steps += 1
        rows = new.tolist()
        vehicles = self.controlled_vehicles
        for i in np.flatnonzero(stepped).tolist() if not self._all_active else range(self.n_vehicles):
            vehicles[i].set_pose(*rows[i])
        self._sense()
        self.collision, self.off_road = self._contacts()
        costs = self._stage_costs(controls)
        step_rewards = rewards(
            x_before, new[:, 0], costs, self.collision, self.off_road, self._speed * self._dt, self._weights
        )

        on_collision, on_off_road = self._terminate
        terminated = np.zeros(self.n_vehicles, dtype=bool)
        if on_collision:
            terminated |= self.collision
        if on_off_road:
            terminated |= self.off_road
        truncated = k >= self.scenario.horizon
        if terminated.any():
            self._finish(terminated)
        if truncated:
            self.finish_steps[self.active] = k
            self.done = True
        elif not self.active.any():
            self.done = True
        if self.render_mode == "human":
            self.render()
        return StepOutcome(k, stepped, costs, step_rewards, self.collision, self.off_road, terminated, truncated)

    def _finish(self, mask: np.ndarray) -> None:
        for i in np.flatnonzero(mask).tolist():
            if self.collision[i]:
                self.controlled_vehicles[i].color = CRASHED_COLOR
                self.controlled_vehicles[i].crashed = True
        self.finish_steps[mask] = self.k
        self.active = self.active & ~mask
        self._all_active = bool(self.active.all())
        idx = np.flatnonzero(self.active)
        g = self.scenario.true_game
        self._game = replace(
            g,
            lane_targets=g.lane_targets[idx],
            sigma_lane=g.sigma_lane[idx],
            sigma_heading=g.sigma_heading[idx],
            sigma_control=g.sigma_control[idx],
            initial_states=g.initial_states[idx],
            initial_std=g.initial_std[idx],
        )

    # --- the per-step models ------------------------------------------------------------

    def _sense(self) -> None:
        """Every vehicle's landmark and inter-vehicle returns at the current step, into the
        frame and the episode's history."""
        s = self.states
        n = self.n_vehicles
        truth = sensors.range_bearing(s[:, None, :], self._landmarks)  # (N, L, 2)
        lm_mask = sensors.in_view(truth[..., 0], truth[..., 1], *self._sensing)
        z = truth + gaussian(self._sensor_rng, self._rb_std, lm_mask.shape)
        z[..., 1] = wrap_angle(z[..., 1])
        rel = sensors.relative_position(s[:, None, :], s[self._others])  # (N, N-1, 2)
        zr = rel + gaussian(self._sensor_rng, self._rel_std, (n, n - 1))
        if self._all_active:
            rel_mask = np.ones((n, n - 1), dtype=bool)
        else:
            lm_mask &= self.active[:, None]
            rel_mask = self.active[:, None] & self.active[self._others]
        if self._vehicle_limited:
            rel_mask = rel_mask & sensors.in_view(
                np.hypot(rel[..., 0], rel[..., 1]), np.arctan2(rel[..., 1], rel[..., 0]), *self._vehicle_sensing
            )
        if not (self._all_active and not self._vehicle_limited):
            zr = np.where(rel_mask[..., None], zr, 0.0)
        z = np.where(lm_mask[..., None], z, 0.0)
        k = self.k
        self._lm_hist[k] = z
        self._lm_mask_hist[k] = lm_mask
        self._rel_hist[k] = zr
        self._rel_mask_hist[k] = rel_mask
        parts = {
            "state": s.copy(),
            "lane_target": self._lane_target_table[k],
            "progress": self._progress_table[k],
            "landmarks": z,
            "landmarks_mask": lm_mask.view(np.int8),
            "vehicles": zr,
            "vehicles_mask": rel_mask.view(np.int8),
        }
        self.frame = SensorFrame(**parts, flat=flatten_frame(parts, self._flat_layout) if self._flat else None)

    def _contacts(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-vehicle collision and off-road flags of the driving vehicles at the current step."""
        s = self.states
        y = s[:, 1]
        off_road = ((y < self._edges[0]) | (y > self._edges[1])) & self.active
        collision = np.zeros(self.n_vehicles, dtype=bool)
        a, b = self._pairs
        if a.size:
            d = s[a, :2] - s[b, :2]
            close = np.flatnonzero(np.einsum("ij,ij->i", d, d) < self._diag2)
            if close.size:
                vehicles = self.controlled_vehicles
                zero = np.zeros(2)
                for p in close.tolist():
                    i, j = int(a[p]), int(b[p])
                    if not (self.active[i] and self.active[j]):
                        continue
                    hit = utils.are_polygons_intersecting(vehicles[i].polygon(), vehicles[j].polygon(), zero, zero)[0]
                    if hit:
                        collision[i] = collision[j] = True
        return collision, off_road

    def _stage_costs(self, controls: np.ndarray) -> np.ndarray:
        if self._all_active:
            return stage_costs(self.states, controls, self.k, self._game)
        costs = np.full(self.n_vehicles, np.nan)
        idx = self.active
        if idx.any():
            costs[idx] = stage_costs(self.states[idx], controls[idx], self.k, self._game)
        return costs

    # --- results --------------------------------------------------------------------

    @property
    def game(self) -> Game:
        """The drivers' true game of the current episode."""
        if self.scenario is None:
            raise EpisodeOverError("no episode yet: call reset() first")
        return self.scenario.true_game

    @property
    def episode_log(self) -> EpisodeLog:
        """The :class:`~gtpslam_env.log.EpisodeLog` of the current episode so far (every
        vehicle's returns, at reset and after each step)."""
        sc = self.scenario
        if sc is None:
            raise EpisodeOverError("no episode yet: call reset() first")
        k1 = self.k + 1
        step, observer, landmark = np.nonzero(self._lm_mask_hist[:k1])
        values = self._lm_hist[step, observer, landmark]
        lm = LandmarkReturns(
            step=step.astype(np.int64),
            observer=observer.astype(np.int64),
            landmark=landmark.astype(np.int64),
            values=values,
            std=np.tile(self._rb_std, (values.shape[0], 1)),
        )
        step, observer, slot = np.nonzero(self._rel_mask_hist[:k1])
        values = self._rel_hist[step, observer, slot]
        rel = RelativeReturns(
            step=step.astype(np.int64),
            observer=observer.astype(np.int64),
            target=self._others[observer, slot].astype(np.int64),
            values=values,
            std=np.tile(self._rel_std, (values.shape[0], 1)),
        )
        return EpisodeLog.from_episode(
            config=sc.config,
            seed=sc.seed,
            states=self._states_hist[:, :k1],
            controls=self._controls_hist[:, : self.k],
            landmarks=sc.landmarks,
            landmark_kinds=sc.landmark_kinds,
            landmark_returns=lm,
            relative_returns=rel,
            true_game=sc.true_game,
            nominal_game=sc.nominal_game,
            finish_steps=np.where(self.finish_steps < 0, self.k, self.finish_steps),
        )

    # --- rendering ------------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        """Draw the road, landmarks (green: measured by the observer now) and vehicles with
        highway-env's viewer, centred on the ego. ``"rgb_array"``: an ``(H, W, 3)`` uint8 array."""
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None: pass render_mode='rgb_array' or 'human'")
            return None
        if self.road is None:
            raise EpisodeOverError("render before reset: call reset() to start an episode")
        if self.viewer is None:
            self.viewer = EnvViewer(self)
            self.viewer.enabled = True  # EnvViewer stops drawing under SDL_VIDEODRIVER=dummy; we draw headless
        mask = self.frame.landmarks_mask[self.env_config["observer"]]
        for obj, seen in zip(self.road.objects, mask.tolist(), strict=True):
            obj.hit = bool(seen)
        return super().render()
