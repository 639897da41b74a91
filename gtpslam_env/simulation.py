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

With the speed channel (``config["longitudinal"] = "acceleration"``) each vehicle's speed is a state
(:attr:`Simulation.speeds`): the controls are ``(N, 2)`` (yaw rate, acceleration), the speed over a step is
:func:`gtpslam_env.dynamics.speed_after` clipped to ``config["speed_bounds"]``, the stage costs charge the
speed tracking and the acceleration, and the log records each step's ``(ω_k, v_k)``.

The front ends (:class:`gtpslam_env.envs.HighwaySlamEnv`, :class:`gtpslam_env.envs.HighwayParallelEnv`)
drive it through :meth:`Simulation.start` and :meth:`Simulation.step`. The per-step models are the
kernels of :mod:`gtpslam_env.batch`, which :class:`gtpslam_env.batch.WorldBatch` (the vector env's
core) calls on ``B`` worlds at once; noise is drawn ``NOISE_CHUNK`` steps at a time (the same numbers).

With the ``fast`` extra (numba, :mod:`gtpslam_env.jit`) one world's motion step, sensing, collision
test, stage costs (of the default game: the straight road without road or close-range terms) and
rewards run as compiled loops instead (:data:`gtpslam_env.dynamics.ADVANCE_KERNEL`,
:data:`gtpslam_env.sensors.LANDMARK_RETURNS_KERNEL` and ``VEHICLE_RETURNS_KERNEL``,
:data:`COLLISIONS_KERNEL` here, :data:`gtpslam_env.game.STRAIGHT_STAGE_COSTS_KERNEL`,
:data:`gtpslam_env.reward.REWARDS_KERNEL`), each held equal to its NumPy function by a test (to
1e-12) and whole episodes equal with and without them (to 1e-9); the noise is drawn as before,
outside the kernels, so every stream is unchanged. Each :meth:`Simulation.start` calls every kernel
once, so a process compiles them (or loads numba's disk cache) at its first reset, not inside an
episode. ``GTPSLAM_JIT=0`` (read at import) turns them off; a module attribute set to ``None`` before
a reset turns one off (what the tests and ``gtpslam speed env --kernel-ablation`` do).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from gtpslam_env import dynamics, jit, reward, sensors
from gtpslam_env import game as game_terms
from gtpslam_env.batch import (
    NOISE_CHUNK,
    VEHICLE_LENGTH,
    VEHICLE_WIDTH,
    advance,
    contacts,
    landmark_returns,
    next_episode_seed,
    rectangles_overlap,
    vehicle_returns,
)
from gtpslam_env.config import vehicle_speeds
from gtpslam_env.errors import EpisodeOverError
from gtpslam_env.game import Game, stage_costs_at, stage_frames, stage_proximity, stage_road
from gtpslam_env.log import EpisodeLog
from gtpslam_env.noise import SensorNoise
from gtpslam_env.observation import (
    SensorFrame,
    active_normalization,
    flat_layout,
    flatten_frame,
    lane_target_table,
    progress_table,
)
from gtpslam_env.recorder import EpisodeRecorder
from gtpslam_env.reward import RewardWeights, rewards
from gtpslam_env.scenario import Scenario, make_scenario, random_streams

__all__ = ["VEHICLE_LENGTH", "VEHICLE_WIDTH", "Simulation", "StepOutcome", "agent_names", "rectangles_overlap"]


def collisions_loop(
    states: np.ndarray, active: np.ndarray, first: np.ndarray, second: np.ndarray, length: float, width: float
) -> np.ndarray:
    """The collision flags ``(N,)`` of :func:`gtpslam_env.batch.contacts` for one world as a loop: for each
    pair ``(first[p], second[p])`` of driving vehicles (``active`` ``(N,)`` bool) closer than the
    rectangles' diagonal, the separating-axis test of :func:`gtpslam_env.batch.rectangles_overlap`
    (touching counts)."""
    collision = np.zeros(states.shape[0], dtype=np.bool_)
    diagonal2 = length**2 + width**2
    half_l, half_w = 0.5 * length, 0.5 * width
    axes = np.empty((4, 2))
    for p in range(first.shape[0]):
        i, j = first[p], second[p]
        gx, gy = states[i, 0] - states[j, 0], states[i, 1] - states[j, 1]
        if not (gx * gx + gy * gy < diagonal2) or not (active[i] and active[j]):
            continue
        ca, sa = math.cos(states[i, 2]), math.sin(states[i, 2])
        cb, sb = math.cos(states[j, 2]), math.sin(states[j, 2])
        axes[0, 0], axes[0, 1], axes[1, 0], axes[1, 1] = ca, sa, -sa, ca
        axes[2, 0], axes[2, 1], axes[3, 0], axes[3, 1] = cb, sb, -sb, cb
        dx, dy = states[j, 0] - states[i, 0], states[j, 1] - states[i, 1]
        apart = False
        for q in range(4):
            ux, uy = axes[q, 0], axes[q, 1]
            p0 = abs(axes[0, 0] * ux + axes[0, 1] * uy)
            p1 = abs(axes[1, 0] * ux + axes[1, 1] * uy)
            p2 = abs(axes[2, 0] * ux + axes[2, 1] * uy)
            p3 = abs(axes[3, 0] * ux + axes[3, 1] * uy)
            reach = half_l * (p0 + p2) + half_w * (p1 + p3)
            if abs(dx * ux + dy * uy) > reach:
                apart = True
                break
        if not apart:
            collision[i] = True
            collision[j] = True
    return collision


COLLISIONS_KERNEL = jit.kernel(collisions_loop)


_kernel_limits = sensors.kernel_limits  # (range, half field of view), inf for unlimited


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


class Simulation:
    """The highway simulator of one validated config (see the module docstring).

    Args:
        config: a config validated by :func:`gtpslam_env.config.validate_config`.
    """

    def __init__(self, config: Mapping[str, Any]) -> None:
        self.config = config
        # the speed channel: each vehicle's speed is a state, its control (yaw rate, acceleration)
        self.speed_channel = config.get("longitudinal", "constant") == "acceleration"
        self._speed_bounds = tuple(float(v) for v in config["speed_bounds"]) if self.speed_channel else None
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
        self._flat = config["observation"] == "flat"
        self._flat_layout = flat_layout(config)
        self._norm = active_normalization(config)
        self._weights = RewardWeights.from_config(config)
        self._process_std = np.asarray(config["process_noise_std"], dtype=float)
        self._process_on = bool(np.any(self._process_std > 0.0))
        noise = SensorNoise.from_config(config)
        self._rb_std = noise.range_bearing_std
        self._rel_std = noise.relative_position_std
        self._speed, self._dt = vehicle_speeds(config), float(config["dt"])
        self._step_length = self._speed * self._dt  # each vehicle's v·dt [m], the reward's progress unit
        # one state's sensor draw: (N, L, 2) landmark noise, then (N, N-1, 2) inter-vehicle noise
        self._sensor_split = n * int(config["landmarks_count"]) * 2
        self._sensor_size = self._sensor_split + n * (n - 1) * 2
        self._sensing = (config["sensing_range"], config["field_of_view"])
        self._vehicle_sensing = (config["vehicle_sensing_range"], config["vehicle_field_of_view"])
        self._terminate = (bool(config["terminate_on_collision"]), bool(config["terminate_off_road"]))
        # the compiled kernels' limits: inf for unlimited, half the field of view (in_view's comparison)
        self._kernel_sensing = _kernel_limits(*self._sensing)
        self._kernel_vehicle_sensing = _kernel_limits(*self._vehicle_sensing)
        self._no_noise = np.zeros((n, 3))

    # --- episodes ---------------------------------------------------------------------

    def next_seed(self, seed: int | None = None) -> int:
        """The seed of the next episode: ``seed``, or (``None``) a draw from a generator seeded
        by the last explicit seed (unseeded before any), Gymnasium's ``reset(seed=…)`` rule."""
        self._np_random, seed = next_episode_seed(self._np_random, seed)
        return seed

    def start(self, seed: int | None = None) -> Scenario:
        """Start an episode: the scenario of ``seed`` (see :meth:`next_seed`), vehicles at
        their perturbed initial states, and every vehicle's returns at step 0."""
        seed = self.next_seed(seed)
        sc = make_scenario(self.config, seed)
        streams = random_streams(seed, ("process", "sensors"))
        self.scenario = sc
        self._process_rng = streams["process"]
        self._sensor_rng = streams["sensors"]
        self._road = sc.road
        # noise drawn NOISE_CHUNK steps at a time (the same numbers as one draw per step, fewer calls),
        # scaled by its σ when drawn: (chunk, N, 3) process noise, (chunk, N, L, 2) and (chunk, N, N-1, 2) sensor noise
        self._process_chunk = np.empty((0, self.n_vehicles, 3))
        self._landmark_noise = self._relative_noise = np.empty(0)
        self._landmarks = sc.landmarks
        n, k_max = sc.n_vehicles, sc.horizon
        self.recorder = EpisodeRecorder(sc, self._others, self._rb_std, self._rel_std)
        self._lane_target_table = lane_target_table(sc.true_game.lane_targets, self._dt)
        self._progress_table = progress_table(k_max, n)
        # the per-episode constants of the observation (normalised once, not every step) and of the stage costs
        scaled_tables = {"lane_target": self._lane_target_table, "progress": self._progress_table}
        if self._norm is not None:
            scaled_tables = self._norm.apply(scaled_tables)
        self._scaled_lane_target_table, self._scaled_progress_table = (
            scaled_tables["lane_target"],
            scaled_tables["progress"],
        )
        g = sc.true_game
        self._cost_weights = (
            g.sigma_lane,
            g.sigma_heading,
            g.sigma_control,
            g.sigma_interaction if g.interactions else None,
        )
        self._proximity = stage_proximity(g)
        self.active = np.ones(n, dtype=bool)
        self._all_active = True
        # the compiled kernels of this episode (module attributes read here: a test can switch them off)
        self._advance_kernel = dynamics.ADVANCE_KERNEL
        self._landmark_kernel = sensors.LANDMARK_RETURNS_KERNEL
        self._vehicle_kernel = sensors.VEHICLE_RETURNS_KERNEL
        self._collisions_kernel = COLLISIONS_KERNEL
        # the compiled stage costs cover the default game only: the straight road, no road or close-range terms
        simple = not g.curved and stage_road(g, 0) is None and self._proximity is None and not self.speed_channel
        self._stage_costs_kernel = game_terms.STRAIGHT_STAGE_COSTS_KERNEL if simple else None
        positive = np.all(self._step_length > 0.0) and self._weights.cost_scale > 0.0  # no division by zero
        self._rewards_kernel = reward.REWARDS_KERNEL if positive else None
        self._pairs_kernel = (np.ascontiguousarray(self._pairs[0]), np.ascontiguousarray(self._pairs[1]))
        self._edges_array = np.asarray(sc.road_edges, dtype=float)
        self.finish_steps = np.full(n, -1, dtype=np.int64)
        self.crashed = np.zeros(n, dtype=bool)  # finished by a collision
        self.k = 0
        self.done = False
        self.states = sc.initial_states.copy()
        # each vehicle's speed now (over the step before; the speed channel's state): its initial speed
        self.speeds = g.initial_speed.copy() if self.speed_channel else self._speed.copy()
        self.recorder.record_states(0, self.states)
        self._warm_up()
        self._sense()
        self.collision, self.off_road = self.contacts(self.states)
        return sc

    def _warm_up(self) -> None:
        """Call every compiled kernel of a step once with this episode's arrays (the types of the real
        calls): the first episode of a process compiles them (or loads them from numba's disk cache) here,
        so that cost lands at the first reset and never inside an episode; later calls cost microseconds.
        Draws nothing: the streams are unchanged."""
        n, s = self.n_vehicles, self.states
        zeros, active = np.zeros(n), self.active
        if self._advance_kernel is not None:
            self._advance_kernel(s, zeros, self._speed, self._dt, self._no_noise, False, active)
        if self._landmark_kernel is not None:
            noise = np.zeros((n, self._landmarks.shape[0], 2))
            self._landmark_kernel(s, self._landmarks, noise, *self._kernel_sensing, active)
        if self._vehicle_kernel is not None:
            self._vehicle_kernel(s, self._others, np.zeros((n, n - 1, 2)), *self._kernel_vehicle_sensing, active)
        if self._collisions_kernel is not None:
            self._collisions_kernel(s, active, *self._pairs_kernel, VEHICLE_LENGTH, VEHICLE_WIDTH)
        if self._stage_costs_kernel is not None:
            self._stage_costs(zeros, None)
        if self._rewards_kernel is not None:
            x = s[:, 0] if self._road.kind == "straight" else zeros  # the layouts step() passes
            flags = np.zeros(n, dtype=bool)
            w = self._weights
            self._rewards_kernel(x, x, zeros, flags, flags, self._step_length, w.progress, w.cost, w.cost_scale,
                                 w.collision, w.off_road)  # fmt: skip

    def step(self, controls: np.ndarray) -> StepOutcome:
        """Advance every vehicle by one step with yaw rates ``controls`` ``(N,)`` [rad/s].

        ``controls`` must already be valid (finite, within the bound): the front ends
        validate and clip actions. Entries of finished vehicles are ignored.

        The speed channel (``config["longitudinal"] = "acceleration"``): ``controls`` ``(N, 2)`` are each
        vehicle's yaw rate and acceleration [m/s²]; its speed over the step is
        :func:`gtpslam_env.dynamics.speed_after` clipped to ``config["speed_bounds"]`` (:attr:`speeds`), and the
        log records ``(ω_k, v_k)``. A finished vehicle coasts at its last speed.
        """
        if self.scenario is None:
            raise EpisodeOverError("step before reset: call reset() to start an episode")
        if self.done:
            raise EpisodeOverError(
                f"the episode is over (it ended at step {self.k} of {self.scenario.horizon}): call reset() first"
            )
        stepped = self.active.copy()
        states_before = self.states
        x_before = states_before[:, 0]
        controls = np.asarray(controls, dtype=float)
        speeds_before = None
        if self.speed_channel:
            if controls.shape != (self.n_vehicles, 2):
                raise ValueError(f"speed-channel controls must be (N, 2) (yaw rate, acceleration): {controls.shape}")
            if not self._all_active:
                controls = np.where(stepped[:, None], controls, 0.0)
            speeds_before = self.speeds
            lo, hi = self._speed_bounds
            self.speeds = np.minimum(np.maximum(dynamics.speed_after(self.speeds, controls[:, 1], self._dt), lo), hi)
            speed = self.speeds
            recorded = np.stack([controls[:, 0], self.speeds], axis=1)  # the game's control (ω_k, v_k)
            controls = np.ascontiguousarray(controls[:, 0])
        else:
            if not self._all_active:
                controls = np.where(stepped, controls, 0.0)
            speed, recorded = self._speed, None
        noise = None
        if self._process_on:
            slot = self.k % NOISE_CHUNK
            if slot == 0:
                self._process_chunk = (
                    self._process_rng.standard_normal((NOISE_CHUNK, self.n_vehicles, 3)) * self._process_std
                )
            noise = self._process_chunk[slot]
        if self._advance_kernel is not None:
            new = self._advance_kernel(
                self.states,
                controls,
                speed,
                self._dt,
                self._no_noise if noise is None else noise,
                noise is not None,
                stepped,
            )
        else:
            new = advance(self.states, controls, speed, self._dt, noise, None if self._all_active else stepped)
        self.k += 1
        k = self.k
        self.states = new
        self.recorder.record_states(k, new)
        self.recorder.record_controls(k - 1, controls if recorded is None else recorded)
        self._sense()
        self.collision, self.off_road = self.contacts(new)
        costs = self._stage_costs(controls, speeds_before)
        if self._road.kind == "straight":
            x_after = new[:, 0]
        else:  # the distance gained along the road's reference line
            x_after, x_before = self._road.progress(states_before, new), np.zeros(self.n_vehicles)
        if self._rewards_kernel is not None:
            w = self._weights
            step_rewards = self._rewards_kernel(
                x_before,
                x_after,
                costs,
                self.collision,
                self.off_road,
                self._step_length,
                w.progress,
                w.cost,
                w.cost_scale,
                w.collision,
                w.off_road,
            )
        else:
            step_rewards = rewards(
                x_before, x_after, costs, self.collision, self.off_road, self._step_length, self._weights
            )
        on_collision, on_off_road = self._terminate
        if on_collision and on_off_road:
            terminated = self.collision | self.off_road
        elif on_collision or on_off_road:
            terminated = (self.collision if on_collision else self.off_road).copy()
        else:
            terminated = np.zeros(self.n_vehicles, dtype=bool)
        truncated = k >= self.scenario.horizon
        if np.count_nonzero(terminated):  # np.count_nonzero: .any()'s answer at a fraction of its overhead
            self._finish(terminated)
        if truncated:
            self.finish_steps[self.active] = k
            self.done = True
        elif not np.count_nonzero(self.active):
            self.done = True
        return StepOutcome(k, stepped, costs, step_rewards, self.collision, self.off_road, terminated, truncated)

    @property
    def world_states(self) -> np.ndarray:
        """The states the feedback drivers act on: the poses ``(N, 3)`` (:attr:`states`), or with the speed
        channel the 4-states ``(N, 4)`` of pose and current speed (:attr:`speeds`)."""
        if not self.speed_channel:
            return self.states
        return np.concatenate([self.states, self.speeds[:, None]], axis=1)

    @property
    def all_active(self) -> bool:
        """Whether every vehicle still drives (no one has finished)."""
        return self._all_active

    def _finish(self, mask: np.ndarray) -> None:
        self.finish_steps[mask] = self.k
        self.crashed |= mask & self.collision
        self.active = self.active & ~mask
        self._all_active = np.count_nonzero(self.active) == self.n_vehicles

    # --- the per-step models ------------------------------------------------------------

    def _sense(self) -> None:
        """Every vehicle's landmark and inter-vehicle returns at the current step, into the
        frame and the recorder."""
        s = self.states
        n = self.n_vehicles
        all_active = self._all_active
        k = self.k
        slot = k % NOISE_CHUNK
        if slot == 0:
            raw = self._sensor_rng.standard_normal((NOISE_CHUNK, self._sensor_size))
            split = self._sensor_split
            self._landmark_noise = raw[:, :split].reshape(NOISE_CHUNK, n, -1, 2) * self._rb_std
            self._relative_noise = raw[:, split:].reshape(NOISE_CHUNK, n, n - 1, 2) * self._rel_std
        if self._landmark_kernel is not None:
            z, lm_mask = self._landmark_kernel(
                s, self._landmarks, self._landmark_noise[slot], *self._kernel_sensing, self.active
            )
        else:
            active = None if all_active else self.active
            z, lm_mask = landmark_returns(s, self._landmarks, self._landmark_noise[slot], *self._sensing, active)
        rel_noise = self._relative_noise[slot]
        if self._vehicle_kernel is not None:
            zr, rel_mask = self._vehicle_kernel(s, self._others, rel_noise, *self._kernel_vehicle_sensing, self.active)
        else:
            pair_active = None if all_active else self.active[:, None] & self.active[self._others]
            zr, rel_mask = vehicle_returns(s, s[self._others], rel_noise, *self._vehicle_sensing, pair_active)
        self.recorder.record_returns(k, z, lm_mask, zr, rel_mask)
        parts = {
            "state": s.copy(),
            "lane_target": self._lane_target_table[k],
            "progress": self._progress_table[k],
            "landmarks": z,
            "landmarks_mask": lm_mask.astype(np.float64),
            "vehicles": zr,
            "vehicles_mask": rel_mask.astype(np.float64),
        }
        scaled = None
        if self._norm is not None:  # the per-step keys normalised here, the tables' rows at reset
            fresh = self._norm.apply({"state": s, "landmarks": z, "vehicles": zr})
            scaled = {
                "state": fresh["state"],
                "lane_target": self._scaled_lane_target_table[k],
                "progress": self._scaled_progress_table[k],
                "landmarks": fresh["landmarks"],
                "landmarks_mask": parts["landmarks_mask"],
                "vehicles": fresh["vehicles"],
                "vehicles_mask": parts["vehicles_mask"],
            }
        seen = parts if scaled is None else scaled
        flat = flatten_frame(seen, self._flat_layout) if self._flat else None
        self.frame = SensorFrame(**parts, flat=flat, scaled=scaled)

    def contacts(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-vehicle collision and off-road flags ``(N,)`` of the driving vehicles at ``states`` ``(N, 3)``
        (:func:`gtpslam_env.batch.contacts`)."""
        if self._collisions_kernel is None:
            return contacts(states, self.active, self._road, self._pairs)
        off_road = self._road.off_road(states) & self.active
        first, second = self._pairs_kernel
        return self._collisions_kernel(states, self.active, first, second, VEHICLE_LENGTH, VEHICLE_WIDTH), off_road

    def _stage_costs(self, controls: np.ndarray, speeds_before: np.ndarray | None) -> np.ndarray:
        g, k = self.scenario.true_game, self.k
        if self.speed_channel:  # the speed tracking and acceleration terms too (gtpslam_env.game.stage_costs)
            return game_terms.stage_costs(
                self.states,
                np.stack([controls, self.speeds], axis=1),
                k,
                g,
                speeds_before=speeds_before,
                active=None if self._all_active else self.active,
            )
        if self._stage_costs_kernel is not None:
            sigma_lane, sigma_heading, sigma_control, sigma_interaction = self._cost_weights
            return self._stage_costs_kernel(
                self.states,
                controls,
                g.lane_targets[:, k],
                sigma_lane,
                sigma_heading,
                sigma_control,
                math.nan if sigma_interaction is None else float(sigma_interaction),
                self.active,
            )
        return stage_costs_at(
            self.states,
            controls,
            g.lane_targets[:, k],
            *self._cost_weights,
            None if self._all_active else self.active,
            road=stage_road(g, k),
            proximity=self._proximity,
            **stage_frames(g, k),
        )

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
