"""The scenario suite: named sets of config defaults (config key ``scenario``).

A scenario is a set of config values (vehicles, speeds, lanes, starts, lane changes, road,
landmarks) layered between :func:`gtpslam_env.config.default_config` and the user's config:
``default_config() ← SCENARIOS[name].defaults ← the user's overrides``. So
``config={"scenario": "merge", "noise_std": 0.5}`` is the merge scenario at σ = 0.5, and a
user key replaces the scenario's. :func:`gtpslam_env.config.validate_config` applies the
layers and checks the result: a user key that contradicts the scenario (``speeds`` or
``start_offsets`` of another length than the scenario's vehicles) is a
:class:`~gtpslam_env.config.ConfigError` naming the scenario.

The paper's ``highway`` keeps the paper's game exactly. The other scenarios add the traffic
extensions of the game (:mod:`gtpslam_env.game`: a proximity hinge on a 10 m × 4 m safety
ellipse, a contact barrier with no ceiling where two cars' bodies overlap (:data:`CONTACT`), and
road limits; :data:`TRAFFIC`), used by the world's drivers and by the game every estimator is
told, because with the paper's 1/d term alone drivers of different speeds close to 3 m and pass
each other through the road's edge, and the bounded hinge alone let a pair touch where a start
perturbation closed a planned gap (``dense`` seeds 41 and 95). ``dense`` also halves the paper's 1/d weight
(σ_b = 0.1 instead of 0.05): in a road this full, the paper's weight charges a lane change more
for the cars beside the target slot than a 4 m lane error costs, so nobody changes lanes.
The drivers' lane plans say only where each driver wants to be; the passing, merging and
giving way come from the equilibrium, not from scripted manoeuvres.

========== == ========= ======================================================================
scenario   N drivers   what happens
========== == ========= ======================================================================
highway    4 open-loop the paper's: 1 km, 3 lanes, 30 m/s, four lane changes (the default)
overtaking 8 feedback  600 m, 3 lanes, speeds 25.5–34.5 m/s (±15 %): in every lane a faster
                       driver starts behind a slower one and passes it
merge      8 feedback  450 m; an on-ramp (lane 0) that ends at 300 m beside a 2-lane road; its
                       three drivers (27 m/s) join lane 1 between the four drivers there (31 m/s)
dense      16 feedback 360 m, 4 lanes, four per lane 20 m apart (three car lengths of gap); in
                       every lane fast and slow drivers alternate, 3 m/s apart (28–34 m/s, each
                       lane 1 m/s faster than the one to its right): every fast driver closes on
                       the slow one ahead and gets by while the cars beside it do the same, so
                       the moves conflict and the slow drivers move over to make room
ring       8 feedback  a closed 3-lane ring (R = 120 m, 754 m a lap) for two laps, speeds 27.5–32
                       m/s: faster drivers pass slower ones; the ego's second lap revisits the
                       landmarks of its first (loop closures, same landmark ids)
========== == ========= ======================================================================

The ``ring`` is the one curved road (``road_shape="ring"``, :class:`gtpslam_env.road.RingRoad`):
its starts are arc lengths along lane 0's circle, its lanes concentric circles inside it, and
the game charges lane, heading, effort, road and proximity terms in each driver's road frame
(:mod:`gtpslam_env.game`).

Drivers (``agents.play_episode(drivers=None)``): open-loop replays of the per-seed equilibrium
collided in trial designs (overtaking: 1 of 2 seeds; a passing dense road: 1 of 1), because the
process noise and the start perturbation move drivers that pass at 3–4 m, so the suite's default
drivers play the feedback Nash strategies (:mod:`agents.feedback`), which react to the true
states. They also cost one solve per scenario (cached across seeds) instead of one per seed.

Tasks (config key ``task``, :data:`TASKS`) are RL and planning tasks on a scenario's road in which
lane keeping is not near optimal: a fourth layer, ``default_config() ← scenario ← task ← the
user's overrides``. A task names its scenario (``{"task": "overtake"}`` alone picks
``overtaking``; a ``scenario`` key that names another is a :class:`~gtpslam_env.config.ConfigError`)
and sets the traffic and the ego's start and lane plan; every scenario has one, and each has a
Gymnasium id (``gtpslam_env/Overtaking-Task-v0``, ``gtpslam_env/Merge-Task-v0``,
``gtpslam_env/Highway-Task-v0``, ``gtpslam_env/Dense-Task-v0``, ``gtpslam_env/Ring-Task-v0``).
The traffic of a task keeps its lanes and speeds (``opponent="lane-keeping"``): it does not
make room, so the ego has to find its own way through it, as a driver does among traffic that
does not yield. The reward is the env's (:mod:`gtpslam_env.reward`), unchanged: finishing pays
most (a test per task checks it on simple policies).

=========== ========== ================================================================================
task        scenario   what the ego must do
=========== ========== ================================================================================
overtake    overtaking the ego (34.5 m/s, lane 1) is faster than the traffic (five cars at 27 m/s, two
                       lanes' worth in every lane); 55 m ahead in its lane is a slower car: it must pass
                       it through a free lane (lane 2 is free until 13 s; lane 0 has a car beside it at
                       4 s), then may come back to its lane (its lane plan stays lane 1); kept in its
                       lane it runs into that car after about 7 s
merge-in    merge      the ego is the merging car: on the on-ramp (lane 0, which ends at 300 m) at
                       31 m/s, its lane plan asks for lane 1 from 4 s; the main road's traffic (25 m/s)
                       has a car that comes beside the ego just when that lane change would land, and
                       a clear gap once the ego has passed it: the ego must time its merge into that
                       gap before the ramp ends
lane-change highway    the paper's road, game and four vehicles; the traffic keeps the paper's 30 m/s, the
                       ego is faster (33 m/s, lane 1) and its lane plan is the paper's change to lane 0
                       at 8 s, when a car is beside it there: it must pass that car first and change
                       lanes in the window before it runs into the car ahead in lane 1 (about 11-14 s;
                       lane 2 has a car ahead too); lane keeping changes lanes into the car beside
thread      dense      a fast ego (34 m/s, lane 1) among eleven slower cars on four lanes (each lane's cars
                       share its speed, 28-31 m/s, each lane 1 m/s faster than the one to its right):
                       out to lane 2 at once (lane 0 has a car beside it, and its own lane a car 22 m
                       ahead), back to its lane once it has passed that car and before it runs into the
                       car ahead in lane 2
pass-twice  ring       a faster ego (33 m/s, lane 1) over the ring's two laps must pass two slower cars
                       (27 m/s) in its lane: the first (caught at about 9 s) on the inside, lane 2, while
                       lane 0 has a car beside it; the second (at about 37 s) on the outside, lane 0,
                       while lane 2 has one
=========== ========== ================================================================================

This module imports nothing from the package at import time, so the config can read it.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

# Keys a scenario sets per vehicle: a subset of its vehicles keeps these entries.
PER_VEHICLE_KEYS = ("start_lanes", "start_offsets", "speeds")


@dataclass(frozen=True)
class ScenarioSpec:
    """One scenario of the suite: a name, one line of description and its config defaults."""

    name: str
    description: str
    defaults: Mapping[str, Any] = field(default_factory=dict)
    gym_id: str = ""
    # the drivers of agents.play_episode(drivers=None): "open-loop" (replay of the equilibrium
    # solved from the true starts) or "feedback" (feedback Nash strategies on the true states)
    drivers: str = "open-loop"

    @property
    def n_vehicles(self) -> int | None:
        lanes = self.defaults.get("start_lanes")
        return None if lanes is None else len(lanes)


# The traffic extensions of the game (gtpslam_env.game) that every scenario but the paper's uses:
# a safety ellipse of 10 m (two car lengths) along the road and 4 m (a lane) across it, and the road
# limits with the centre kept 1 m (half a car) inside the edges.
#
# The contact barrier (gtpslam_env.game; docs/environments/scenarios.md, "The contact barrier"): two
# cars of VEHICLE_LENGTH × VEHICLE_WIDTH = 5 m × 2 m touch when their centres are within 5 m along and
# 2 m across; the contact ellipse has that rectangle's aspect and runs through its corners grown by
# CONTACT_MARGIN = 0.25 m: semi-axes √2·(5 + 0.25) = 7.425 m and √2·(2 + 0.25) = 3.182 m. σ_c makes the
# barrier where the cars touch end to end (c = 5/7.425 = 0.673, the lower of the two on-axis contacts)
# cost more a step than a whole dodge, CONTACT_DODGE_COST = 1000 (2 m sideways in 1 s and back: a yaw
# rate of 0.27 rad/s for 10 steps at σ_control = 0.03): σ_c ≤ (1/0.673 − 1)/√1000 = 0.0153, rounded
# down to 0.01 (2350 a step at that contact, 3490 side by side, 73 at the corners).
CONTACT_MARGIN = 0.25  # [m]
CONTACT_DODGE_COST = 1000.0
CONTACT: dict[str, Any] = {"contact": [7.425, 3.182], "sigma_contact": 0.01}
TRAFFIC: dict[str, Any] = {"proximity": [10.0, 4.0], "road_margin": 1.0, **CONTACT}

# The road barrier (opt-in: config["road_barrier"] = ROAD_BARRIER; gtpslam_env.game; docs/environments/scenarios.md,
# "The road barrier"): max(0, w/e − 1)/σ_rb on the centre's distance e to the nearer road edge. w = 1.5 m: zero
# while the car's body keeps 0.5 m from the edge (half a car plus 0.5 m; the edge lane's centre is 2 m from it);
# σ_rb = 0.05 m: at the road limit (the body on the edge, e = 1 m) it charges (0.5/0.05)² = 100 a step, what the
# hinge charges a centre on the edge. Relaxed (continued along its tangent) below the edge distance δ where it
# charges what the contact barrier charges two cars touching end to end (r_c = (7.425/5 − 1)/0.01 = 48.5):
# w/δ − 1 = σ_rb·r_c, δ = 1.5/(1 + 0.05·48.5) = 0.438 m; a centre on the edge then costs 13,700 a step.
ROAD_BARRIER_REACH = 1.5  # [m] w
SIGMA_ROAD_BARRIER = 0.05  # [m] σ_rb
_END_TO_END = (CONTACT["contact"][0] / 5.0 - 1.0) / CONTACT["sigma_contact"]  # r_c end to end (5 m: VEHICLE_LENGTH)
ROAD_BARRIER_RELAX = ROAD_BARRIER_REACH / (1.0 + SIGMA_ROAD_BARRIER * _END_TO_END)  # [m] δ
ROAD_BARRIER: dict[str, Any] = {"road_barrier": [ROAD_BARRIER_REACH, SIGMA_ROAD_BARRIER, ROAD_BARRIER_RELAX]}


def _spec(name: str, description: str, defaults: dict[str, Any], drivers: str = "open-loop") -> ScenarioSpec:
    return ScenarioSpec(name, description, defaults, f"gtpslam_env/{name.capitalize()}-v0", drivers)


SCENARIOS: dict[str, ScenarioSpec] = {
    spec.name: spec
    for spec in (
        _spec("highway", "the paper's 4-vehicle, 1 km, 3-lane highway at 30 m/s (the default)", {}),
        _spec(
            "overtaking",
            "8 vehicles at speeds spread ±15 % around 30 m/s; faster drivers come up behind slower ones and pass",
            {
                "road_length": 600.0,
                "lanes_count": 3,
                "start_lanes": [1, 1, 0, 0, 2, 2, 1, 0],
                "start_offsets": [20.0, 70.0, 0.0, 60.0, 10.0, 80.0, 130.0, 120.0],
                "speeds": [34.5, 27.0, 33.5, 26.0, 33.0, 25.5, 28.0, 26.5],
                "lane_changes": [],
                "landmarks_count": 16,
                **TRAFFIC,
            },
            drivers="feedback",
        ),
        _spec(
            "merge",
            "an on-ramp that ends at 300 m beside a 2-lane road; its drivers join between the drivers already there",
            {
                "road_length": 450.0,
                "lanes_count": 3,
                "ramp_end": 300.0,
                "start_lanes": [1, 1, 1, 0, 0, 0, 2, 1],
                "start_offsets": [60.0, 30.0, 0.0, 62.0, 32.0, 2.0, 45.0, -28.0],
                "speeds": [31.0, 31.0, 31.0, 27.0, 27.0, 27.0, 30.0, 31.0],
                "lane_changes": [[3, 20, 1], [4, 20, 1], [5, 20, 1]],
                "landmarks_count": 12,
                **TRAFFIC,
            },
            drivers="feedback",
        ),
        _spec(
            "dense",
            "16 vehicles on 4 lanes, 20 m apart; in every lane fast drivers close on slow ones and get by beside "
            "the passes in the next lanes",
            {
                "road_length": 360.0,
                "lanes_count": 4,
                "start_lanes": [1, 0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3],
                # four per lane, 20 m apart (three car lengths of gap), lanes 0 and 2 10 m ahead of 1 and 3
                "start_offsets": [40.0, 10.0, 30.0, 50.0, 70.0, 0.0, 20.0, 60.0, 10.0, 30.0, 50.0, 70.0]
                + [0.0, 20.0, 40.0, 60.0],
                # per lane, back to front: fast, slow, fast, slow, 3 m/s apart; each lane 1 m/s faster than the
                # one to its right (lane 0: 31/28, lane 1: 32/29, lane 2: 33/30, lane 3: 34/31 m/s)
                "speeds": [32.0, 31.0, 28.0, 31.0, 28.0, 32.0, 29.0, 29.0, 33.0, 30.0, 33.0, 30.0]
                + [34.0, 31.0, 34.0, 31.0],
                "lane_changes": [],
                "sigma_interaction": 0.1,
                "landmarks_count": 12,
                **TRAFFIC,
            },
            drivers="feedback",
        ),
        _spec(
            "ring",
            "a closed 3-lane ring road (R = 120 m) driven for two laps: 8 vehicles, faster ones pass slower "
            "ones, and the ego returns to the landmarks it mapped on its first lap (loop closures)",
            {
                "road_shape": "ring",
                "ring_radius": 120.0,
                "laps": 2.0,
                "lanes_count": 3,
                # arc lengths along the ring (754 m a lap): in lanes 0-2 a faster driver starts 50-60 m
                # behind a slower one and comes up on it within the first lap
                "start_lanes": [1, 1, 0, 0, 2, 2, 1, 0],
                "start_offsets": [0.0, 60.0, 180.0, 230.0, 330.0, 390.0, 500.0, 620.0],
                "speeds": [31.0, 28.0, 32.0, 28.0, 31.5, 27.5, 29.0, 30.0],
                "lane_changes": [],
                "landmarks_count": 24,
                **TRAFFIC,
            },
            drivers="feedback",
        ),
    )
}

DEFAULT_SCENARIO = "highway"


@dataclass(frozen=True)
class TaskSpec:
    """One RL task: a name, its scenario, what the ego must do, and its config defaults (a layer
    on top of the scenario's)."""

    name: str
    scenario: str
    description: str
    defaults: Mapping[str, Any] = field(default_factory=dict)
    gym_id: str = ""

    @property
    def n_vehicles(self) -> int:
        return len(self.defaults["start_lanes"])


# the traffic of every task: it keeps its lanes and speeds (it does not make room for the ego)
TASK_TRAFFIC: dict[str, Any] = {"opponent": "lane-keeping", "opponent_options": {}}

TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec(
            "overtake",
            "overtaking",
            "the ego is faster than the traffic: it must pass the slower car ahead in its lane through a free lane",
            {
                "start_lanes": [1, 1, 0, 0, 2, 1],
                "start_offsets": [0.0, 60.0, 30.0, 170.0, 120.0, 200.0],
                "speeds": [34.5, 27.0, 27.0, 27.0, 27.0, 27.0],
                "lane_changes": [],
                **TASK_TRAFFIC,
            },
            "gtpslam_env/Overtaking-Task-v0",
        ),
        TaskSpec(
            "merge-in",
            "merge",
            "the ego is the merging car: it must time its merge from the on-ramp into a gap of the main road's "
            "traffic before the ramp ends",
            {
                "start_lanes": [0, 1, 1, 1, 2],
                "start_offsets": [20.0, 53.0, 200.0, -10.0, 80.0],
                "speeds": [31.0, 25.0, 25.0, 25.0, 25.0],
                "lane_changes": [[0, 20, 1]],
                **TASK_TRAFFIC,
            },
            "gtpslam_env/Merge-Task-v0",
        ),
        TaskSpec(
            "lane-change",
            "highway",
            "the ego is faster than the paper's traffic (33 against 30 m/s): it must time its planned lane change "
            "into lane 0 after it has passed the car beside it there, and before it runs into the car ahead",
            {
                # the paper's four vehicles and road; the traffic keeps the paper's 30 m/s
                "start_lanes": [1, 1, 0, 2],
                "start_offsets": [0.0, 50.0, 30.0, 40.0],
                "speeds": [33.0, 30.0, 30.0, 30.0],
                "lane_changes": [[0, 40, 0]],
                **TASK_TRAFFIC,
            },
            "gtpslam_env/Highway-Task-v0",
        ),
        TaskSpec(
            "thread",
            "dense",
            "a fast ego (34 m/s) threads eleven slower cars on four lanes (28-31 m/s, each lane 1 m/s faster than "
            "the one to its right): out of its lane at once, back into it once it has passed the car there",
            {
                # per lane, back to front; each lane's cars share its speed, so the traffic never closes up
                "start_lanes": [1, 1, 1, 0, 0, 0, 2, 2, 2, 3, 3, 3],
                "start_offsets": [0.0, 22.0, 90.0, -10.0, 20.0, 60.0, -12.0, 40.0, 75.0, 5.0, 35.0, 70.0],
                "speeds": [34.0, 29.0, 29.0, 28.0, 28.0, 28.0, 30.0, 30.0, 30.0, 31.0, 31.0, 31.0],
                "lane_changes": [],
                **TASK_TRAFFIC,
            },
            "gtpslam_env/Dense-Task-v0",
        ),
        TaskSpec(
            "pass-twice",
            "ring",
            "a faster ego (33 m/s) on the ring's two laps must pass two slower cars (27 m/s) in its lane: the first "
            "on the inside (lane 2) while lane 0 has a car beside it, the second on the outside (lane 0) while "
            "lane 2 has one",
            {
                # arc lengths along lane 0's circle; every other car at 27 m/s keeps its lane
                "start_lanes": [1, 1, 1, 0, 0, 2, 2],
                "start_offsets": [0.0, 60.0, 240.0, 57.0, 143.0, 120.0, 183.0],
                "speeds": [33.0, 27.0, 27.0, 27.0, 27.0, 27.0, 27.0],
                "lane_changes": [],
                **TASK_TRAFFIC,
            },
            "gtpslam_env/Ring-Task-v0",
        ),
    )
}


def task_names() -> tuple[str, ...]:
    """The task names."""
    return tuple(TASKS)


def task_defaults(name: str) -> dict[str, Any]:
    """A deep copy of task ``name``'s config defaults (``KeyError`` for an unknown name)."""
    return copy.deepcopy(dict(TASKS[name].defaults))


def names() -> tuple[str, ...]:
    """The scenario names, the default first."""
    return tuple(SCENARIOS)


def defaults(name: str) -> dict[str, Any]:
    """A deep copy of scenario ``name``'s config defaults (``KeyError`` for an unknown name)."""
    return copy.deepcopy(dict(SCENARIOS[name].defaults))


def first_vehicles(name: str, n: int) -> dict[str, Any]:
    """The config of scenario ``name`` with only its first ``n`` vehicles (their starts, speeds
    and lane changes): the same road with fewer drivers, for scaling studies."""
    spec = SCENARIOS[name]
    total = spec.n_vehicles
    if total is None:
        from gtpslam_env.config import default_config

        total = len(default_config()["start_lanes"])
        base = {k: default_config()[k] for k in ("start_lanes", "start_offsets", "lane_changes")}
    else:
        base = defaults(name)
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= total:
        raise ValueError(f"n = {n!r} vehicles: scenario {name!r} has {total}, expected an integer in [1, {total}]")
    out: dict[str, Any] = {"scenario": name}
    for key in PER_VEHICLE_KEYS:
        if base.get(key) is not None:
            out[key] = list(base[key])[:n]
    out["lane_changes"] = [c for c in base.get("lane_changes", []) if c[0] < n]
    return out
