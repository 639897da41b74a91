"""The scenario: road, landmarks, vehicles' starts and lane targets, and what differs
between the world and what an estimator is told.

:func:`make_scenario` turns a validated config and a seed into a :class:`Scenario`.
Independent random streams (derived from the seed) draw the landmark layout, the
initial-state perturbation and the hidden driver variation, so changing one setting
(say the noise level) leaves the others' draws unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from gtpslam_env.config import horizon as config_horizon
from gtpslam_env.config import vehicle_speeds
from gtpslam_env.game import Game, with_objectives
from gtpslam_env.road import RingRoad, Road, StraightRoad, lane_start_states, road_frames

__all__ = [
    "Road",
    "RingRoad",
    "Scenario",
    "StraightRoad",
    "make_scenario",
    "make_road",
]  # the roads live in gtpslam_env.road

LANDMARK_KINDS = ("speed_limit_sign", "exit_sign", "light_pole")
# New streams go at the end: SeedSequence.spawn gives child i the same entropy whatever
# the count, so appending a name leaves every existing stream's draws unchanged.
STREAMS = ("layout", "perturbation", "driver", "process", "sensors", "odometry")


def random_streams(seed: int | None, names: tuple[str, ...] | None = None) -> dict[str, np.random.Generator]:
    """One independent generator per purpose (see ``STREAMS``), all derived from ``seed``; ``names``: only
    those (the same generators, fewer built)."""
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {
        name: np.random.default_rng(child)
        for name, child in zip(STREAMS, children, strict=False)
        if names is None or name in names
    }


@dataclass(frozen=True)
class Scenario:
    """Everything about an episode that is fixed before the first step."""

    config: dict[str, Any]
    seed: int | None
    lane_centers: np.ndarray  # (lanes,) lateral offset (y on the straight road) of each lane centre [m]
    road_edges: tuple[float, float]  # (d_min, d_max) [m]: lateral offsets (y on the straight road)
    road: Road
    landmarks: np.ndarray  # (L, 2)
    landmark_kinds: np.ndarray  # (L,) str, one of LANDMARK_KINDS
    nominal_initial_states: np.ndarray  # (N, 3)
    initial_states: np.ndarray  # (N, 3): the perturbed truth
    lane_plan: np.ndarray  # (N, K+1) int: target lane of each state
    driver_lane_offsets: np.ndarray  # (N,) hidden [m]
    driver_weight_scales: np.ndarray  # (N, 3) hidden scales of σ_lane, σ_heading, σ_control
    true_game: Game  # the drivers' objectives, from their true initial states
    # what an estimator is told: the nominal objectives, the initial-state knowledge, and a
    # dynamics σ that adds the process noise to the drivers' planning σ (hypot, per component)
    nominal_game: Game

    @property
    def n_vehicles(self) -> int:
        return int(self.initial_states.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.lane_plan.shape[1] - 1)


def lane_plan(config: Mapping[str, Any], horizon: int) -> np.ndarray:
    """Target lane ``(N, K+1)`` of each vehicle's state at each step, from the start lanes
    and the ``lane_changes`` ([vehicle, step, lane]: from state ``step`` on)."""
    start = np.asarray(config["start_lanes"], dtype=np.int64)
    plan = np.repeat(start[:, None], horizon + 1, axis=1)
    for vehicle, step, lane in sorted(config["lane_changes"], key=lambda c: c[1]):
        if step <= horizon:
            plan[vehicle, step:] = lane
    return plan


def make_road(config: Mapping[str, Any]) -> Road:
    """The road description of a validated config (:mod:`gtpslam_env.road`): ``road_shape`` with
    ``lanes_count`` lanes of ``lane_width`` (and ``ramp_end`` or ``ring_radius``)."""
    width = float(config["lane_width"])
    centers = (np.arange(config["lanes_count"]) * config["lane_width"]).astype(float)
    if config.get("road_shape", "straight") == "ring":
        return RingRoad(float(config["ring_radius"]), centers, width)
    return StraightRoad(centers, width, config.get("ramp_end"))


def _landmarks(config: Mapping[str, Any], road: Road, rng: np.random.Generator):
    """Landmarks at even arc-length spacing (seeded jitter) along the road, alternately beyond its
    lower and upper edges (on a ring: outside and inside it)."""
    edges = road.edges
    count = config["landmarks_count"]
    length = road.length if road.closed else config["road_length"]
    spacing = length / max(count, 1)
    x = (np.arange(count) + 0.5) * spacing + rng.uniform(-1.0, 1.0, count) * min(config["landmark_jitter"], spacing / 2)
    lo, hi = config["landmark_offset_range"]
    offset = rng.uniform(lo, hi, count)
    side = np.arange(count) % 2 == 0  # alternate shoulders
    y = np.where(side, edges[0] - offset, edges[1] + offset)
    kinds = np.asarray(LANDMARK_KINDS, dtype=object)[rng.integers(0, len(LANDMARK_KINDS), count)].astype(str)
    return road.pose_at(x, y)[:, :2].copy(), kinds


def nominal_initial_states(config: Mapping[str, Any]) -> np.ndarray:
    """The nominal (unperturbed) initial states ``(N, 3)``: ``start_offsets`` along the road (arc
    length), the centre of each vehicle's ``start_lanes`` lane, heading along the lane
    (:func:`gtpslam_env.road.lane_start_states`; on the straight road ``(x, y, 0)``)."""
    n = len(config["start_lanes"])
    offsets = np.asarray(config["start_lanes"]) * float(config["lane_width"])
    if config.get("road_shape", "straight") == "ring":
        s = np.asarray(config["start_offsets"], dtype=float)
        return lane_start_states(make_road(config), s, offsets, vehicle_speeds(config), float(config["dt"]))
    nominal = np.zeros((n, 3))
    nominal[:, 0] = config["start_offsets"]
    nominal[:, 1] = offsets
    return nominal


def traffic_terms(
    config: Mapping[str, Any], road: Road, nominal: np.ndarray, speeds: np.ndarray, horizon: int
) -> dict[str, Any]:
    """The game's proximity and road fields of a config (:mod:`gtpslam_env.game`; empty when off).

    The road limits of driver ``i`` at step ``k`` are the road's edges at its nominal position
    ``s̄_0 + v_i·k·dt``, inset by ``road_margin``: time-indexed like its lane targets (lateral
    offsets, read in the road frames on a curved road).
    """
    out: dict[str, Any] = {}
    if config.get("proximity") is not None:
        a, b = config["proximity"]
        out.update(
            proximity_length=float(a), proximity_width=float(b), sigma_proximity=float(config["sigma_proximity"])
        )
    margin = config.get("road_margin")
    if margin is not None:
        x = nominal[:, :1] + speeds[:, None] * float(config["dt"]) * np.arange(horizon + 1)[None, :]
        out.update(
            road_low=road.lower_edge(x) + margin,
            road_high=np.full(x.shape, road.edges[1] - margin),
            sigma_road=float(config["sigma_road"]),
        )
    return out


def make_scenario(config: Mapping[str, Any], seed: int | None = None) -> Scenario:
    """Build the scenario of one episode from a validated config and a seed."""
    streams = random_streams(seed)
    k = config_horizon(config)
    width = config["lane_width"]
    centers = np.arange(config["lanes_count"]) * width
    road = make_road(config)
    edges = road.edges
    landmarks, kinds = _landmarks(config, road, streams["layout"])

    n = len(config["start_lanes"])
    nominal = nominal_initial_states(config)
    init_std = np.asarray(config["initial_state_std"], dtype=float)
    initial = nominal + streams["perturbation"].standard_normal((n, 3)) * init_std
    told_std = np.broadcast_to(init_std, (n, 3))
    if road.closed:
        # initial_state_std is (along, across, θ) of the road: turned into the world frame at each start,
        # and told as an isotropic position prior of the larger σ (the Game's prior is world-diagonal)
        delta = initial - nominal
        c, s = np.cos(nominal[:, 2]), np.sin(nominal[:, 2])
        initial = nominal + np.stack(
            [c * delta[:, 0] - s * delta[:, 1], s * delta[:, 0] + c * delta[:, 1], delta[:, 2]], 1
        )
        told_std = np.broadcast_to(np.array([init_std[:2].max(), init_std[:2].max(), init_std[2]]), (n, 3))

    offsets = streams["driver"].standard_normal(n) * config["driver_lane_offset_std"]
    log_scales = streams["driver"].standard_normal((n, 3)) * config["driver_weight_std"]

    plan = lane_plan(config, k)
    targets = centers[plan]
    ones = np.ones(n)
    speeds = vehicle_speeds(config)
    frames, control_ref = road_frames(road, config["start_offsets"], targets.astype(float), speeds, float(config["dt"]))
    curved = {} if frames is None else {"road_frames": frames, "control_ref": control_ref}
    common = dict(
        speed=speeds,
        dt=float(config["dt"]),
        sigma_dynamics=np.asarray(config["sigma_dynamics"], dtype=float),
        sigma_interaction=float(config["sigma_interaction"]),
        **traffic_terms(config, road, nominal, speeds, k),
        **curved,
    )
    told_objectives = dict(
        lane_targets=targets.astype(float),
        sigma_lane=config["sigma_lane"] * ones,
        sigma_heading=config["sigma_heading"] * ones,
        sigma_control=config["sigma_control"] * ones,
    )
    true_game = with_objectives(
        Game(**told_objectives, initial_states=initial, initial_std=np.zeros((n, 3)), **common), offsets, log_scales
    )
    known = np.ones(n, dtype=bool) if config["known_initial_states"] == "all" else np.arange(n) == config["observer"]
    # The estimator's dynamics factor models the world's process noise too (the paper's Σ_f):
    # a stiffer one cannot follow the true, noise-driven trajectories.
    told_dynamics = np.hypot(common["sigma_dynamics"], np.asarray(config["process_noise_std"], dtype=float))
    nominal_game = Game(
        **told_objectives,
        initial_states=np.where(known[:, None], initial, nominal),
        initial_std=np.where(known[:, None], 0.0, told_std),
        **{**common, "sigma_dynamics": told_dynamics},
    )
    return Scenario(
        config=dict(config),
        seed=seed,
        lane_centers=centers.astype(float),
        road_edges=edges,
        road=road,
        landmarks=landmarks,
        landmark_kinds=kinds,
        nominal_initial_states=nominal,
        initial_states=initial,
        lane_plan=plan,
        driver_lane_offsets=offsets,
        driver_weight_scales=np.exp(log_scales),
        true_game=true_game,
        nominal_game=nominal_game,
    )
