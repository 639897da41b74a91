"""The simulator: every vehicle advanced, sensed and checked for contacts with one vectorised step.

Plain numpy; no highway-env (the highway-env adapter, :mod:`gtpslam_env.highway.scene`, only
draws). :meth:`Simulation.step`

1. advances all vehicles at once with :func:`gtpslam_env.dynamics.step` plus process noise
   ``w ~ N(0, diag(process_noise_std)²)`` drawn from the seed's ``"process"`` stream;
2. computes every vehicle's sensor returns with :mod:`gtpslam_env.sensors`, noise drawn
   from the ``"sensors"`` stream (so the truth never depends on the noise level);
   landmarks outside ``sensing_range``/``field_of_view`` give no return;
3. detects collisions (a distance pre-filter, then an exact test of the two vehicles'
   ``VEHICLE_LENGTH × VEHICLE_WIDTH`` rectangles, :func:`rectangles_overlap`) and vehicles
   leaving the road (centre beyond a road edge);
4. computes each vehicle's stage cost with :func:`gtpslam_env.game.stage_costs` on the
   drivers' true game and its reward with :func:`gtpslam_env.reward.rewards`;
5. records the step (:class:`gtpslam_env.recorder.EpisodeRecorder`) for the episode log.

A vehicle that finishes (collision or off road, when those terminate) stops taking part:
it no longer senses, is sensed, collides or is rewarded. So that every vehicle keeps
``K+1`` states in the log, its state continues with zero yaw rate and no process noise (the
motion model, exactly).

The front ends (:class:`gtpslam_env.envs.HighwaySlamEnv`, :class:`gtpslam_env.envs.HighwayParallelEnv`)
drive it through :meth:`Simulation.start` and :meth:`Simulation.step`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from gtpslam_env import dynamics, sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.config import vehicle_speeds
from gtpslam_env.errors import EpisodeOverError
from gtpslam_env.game import Game, stage_costs
from gtpslam_env.log import EpisodeLog
from gtpslam_env.noise import SensorNoise, gaussian
from gtpslam_env.observation import SensorFrame, flat_layout, flatten_frame, lane_target_table, progress_table
from gtpslam_env.recorder import EpisodeRecorder
from gtpslam_env.reward import RewardWeights, rewards
from gtpslam_env.scenario import Scenario, make_scenario, random_streams

# a vehicle's body [m], highway-env's Vehicle.LENGTH and Vehicle.WIDTH (what the viewer draws)
VEHICLE_LENGTH = 5.0
VEHICLE_WIDTH = 2.0


def agent_names(n: int) -> list[str]:
    """The agent names ``vehicle_0 … vehicle_{n-1}`` (``vehicle_0`` is the ego)."""
    return [f"vehicle_{i}" for i in range(n)]


@dataclass(frozen=True)
class StepOutcome:
    """What one simulator step produced, per vehicle (arrays of length N).

    Entries of vehicles that had already finished before this step are meaningless
    (``costs`` and ``rewards`` are NaN there); ``stepped`` marks the vehicles that took part.
    """

    step: int  # the step index k of the states just reached
    stepped: np.ndarray  # (N,) bool: driving at the start of this step
    costs: np.ndarray  # (N,) stage cost of reaching x_k (gtpslam_env.game.stage_costs)
    rewards: np.ndarray  # (N,) the RL reward of the step (gtpslam_env.reward.rewards)
    collision: np.ndarray  # (N,) bool
    off_road: np.ndarray  # (N,) bool
    terminated: np.ndarray  # (N,) bool: finished at this step by collision / leaving the road
    truncated: bool  # the horizon was reached


def rectangles_overlap(a: np.ndarray, b: np.ndarray, length: float, width: float) -> np.ndarray:
    """Whether the ``length × width`` rectangles centred at states ``a`` and ``b`` ``(M, 3)``,
    oriented by their headings, overlap (touching counts): ``(M,)`` bool.

    The separating-axis test: two convex shapes are apart iff their projections on one of
    the four edge normals are apart. Written here rather than calling highway-env's
    ``utils.are_polygons_intersecting`` so the simulation needs no highway-env vehicle objects
    (their poses are copied only when a frame is drawn) and tests all close pairs in one
    vectorised call; a test checks it agrees with highway-env's on 2,000 random pairs.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    ca, sa, cb, sb = np.cos(a[:, 2]), np.sin(a[:, 2]), np.cos(b[:, 2]), np.sin(b[:, 2])
    axes = np.stack([np.stack([ca, sa], -1), np.stack([-sa, ca], -1), np.stack([cb, sb], -1), np.stack([-sb, cb], -1)])
    d = b[:, :2] - a[:, :2]  # (M, 2)
    half_l, half_w = 0.5 * length, 0.5 * width
    apart = np.zeros(a.shape[0], dtype=bool)
    for u in axes:  # (M, 2)
        proj = np.abs(np.einsum("aij,ij->ai", axes, u))  # |each rectangle axis · u|, (4, M)
        reach = half_l * (proj[0] + proj[2]) + half_w * (proj[1] + proj[3])
        apart |= np.abs(np.einsum("ij,ij->i", d, u)) > reach
    return ~apart


class Simulation:
    """The highway simulator of one validated config (see the module docstring).

    Args:
        config: a config validated by :func:`gtpslam_env.config.validate_config`.
    """

    def __init__(self, config: Mapping[str, Any]) -> None:
        self.config = config
        self.n_vehicles = len(config["start_lanes"])
        self.agent_names = agent_names(self.n_vehicles)
        self.scenario: Scenario | None = None
        self.frame: SensorFrame | None = None
        self.states: np.ndarray | None = None
        self.k = 0
        self.done = False
        self._np_random: np.random.Generator | None = None
        n = self.n_vehicles
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64).reshape(n, n - 1)
        self._pairs = np.triu_indices(n, 1)
        self._diag2 = VEHICLE_LENGTH**2 + VEHICLE_WIDTH**2
        self._flat = config["observation"] == "flat"
        self._flat_layout = flat_layout(config)
        self._weights = RewardWeights.from_config(config)
        self._process_std = np.asarray(config["process_noise_std"], dtype=float)
        self._process_on = bool(np.any(self._process_std > 0.0))
        noise = SensorNoise.from_config(config)
        self._rb_std = noise.range_bearing_std
        self._rel_std = noise.relative_position_std
        self._speed, self._dt = vehicle_speeds(config), float(config["dt"])
        self._sensing = (config["sensing_range"], config["field_of_view"])
        self._vehicle_sensing = (config["vehicle_sensing_range"], config["vehicle_field_of_view"])
        self._vehicle_limited = any(v is not None for v in self._vehicle_sensing)
        self._terminate = (bool(config["terminate_on_collision"]), bool(config["terminate_off_road"]))

    # --- episodes ---------------------------------------------------------------------

    def next_seed(self, seed: int | None = None) -> int:
        """The seed of the next episode: ``seed``, or (``None``) a draw from a generator seeded
        by the last explicit seed (unseeded before any), Gymnasium's ``reset(seed=…)`` rule."""
        if seed is not None or self._np_random is None:
            self._np_random, _ = seeding.np_random(seed)
        if seed is None:
            seed = int(self._np_random.integers(2**31 - 1))
        return int(seed)

    def start(self, seed: int | None = None) -> Scenario:
        """Start an episode: the scenario of ``seed`` (see :meth:`next_seed`), vehicles at
        their perturbed initial states, and every vehicle's returns at step 0."""
        seed = self.next_seed(seed)
        sc = make_scenario(self.config, seed)
        streams = random_streams(seed)
        self.scenario = sc
        self._process_rng = streams["process"]
        self._sensor_rng = streams["sensors"]
        self._road = sc.road
        self._landmarks = sc.landmarks
        n, k_max = sc.n_vehicles, sc.horizon
        self.recorder = EpisodeRecorder(sc, self._others, self._rb_std, self._rel_std)
        self._lane_target_table = lane_target_table(sc.true_game.lane_targets, self._dt)
        self._progress_table = progress_table(k_max, n)
        self.active = np.ones(n, dtype=bool)
        self._all_active = True
        self._game = sc.true_game
        self.finish_steps = np.full(n, -1, dtype=np.int64)
        self.crashed = np.zeros(n, dtype=bool)  # finished by a collision
        self.k = 0
        self.done = False
        self.states = sc.initial_states.copy()
        self.recorder.record_states(0, self.states)
        self._sense()
        self.collision, self.off_road = self.contacts(self.states)
        return sc

    def step(self, controls: np.ndarray) -> StepOutcome:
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
        self.recorder.record_states(k, new)
        self.recorder.record_controls(k - 1, controls)
        self._sense()
        self.collision, self.off_road = self.contacts(new)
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
        return StepOutcome(k, stepped, costs, step_rewards, self.collision, self.off_road, terminated, truncated)

    def _finish(self, mask: np.ndarray) -> None:
        self.finish_steps[mask] = self.k
        self.crashed |= mask & self.collision
        self.active = self.active & ~mask
        self._all_active = bool(self.active.all())
        idx = np.flatnonzero(self.active)
        self._game = self.scenario.true_game.players(idx)

    # --- the per-step models ------------------------------------------------------------

    def _sense(self) -> None:
        """Every vehicle's landmark and inter-vehicle returns at the current step, into the
        frame and the recorder."""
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
        self.recorder.record_returns(k, z, lm_mask, zr, rel_mask)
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

    def contacts(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-vehicle collision and off-road flags ``(N,)`` of the driving vehicles at ``states`` ``(N, 3)``."""
        off_road = self._road.off_road(states) & self.active
        collision = np.zeros(self.n_vehicles, dtype=bool)
        a, b = self._pairs
        if a.size:
            d = states[a, :2] - states[b, :2]
            close = np.flatnonzero(np.einsum("ij,ij->i", d, d) < self._diag2)
            if close.size:
                i, j = a[close], b[close]
                hit = rectangles_overlap(states[i], states[j], VEHICLE_LENGTH, VEHICLE_WIDTH)
                hit &= self.active[i] & self.active[j]
                collision[i[hit]] = True
                collision[j[hit]] = True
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
        if self.scenario is None:
            raise EpisodeOverError("no episode yet: call reset() first")
        return self.recorder.log(self.k, self.finish_steps)
