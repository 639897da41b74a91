"""The aggressive scripted egos (``agents.CutInAgent``, ``agents.TailgateAgent``): whom they go for,
that they hold the lane they chose, that they read the observation alone, and their errors."""

from __future__ import annotations

import numpy as np
import pytest

import agents
from agents.scripted import lane_keeping_yaw_rate
from gtpslam_env import sensors
from gtpslam_env.config import validate_config
from gtpslam_env.observation import active_normalization, flat_layout
from gtpslam_env.scenario import make_scenario


def overtaking():
    """The overtaking scenario (speeds 25.5–34.5 m/s; vehicle 0 at 34.5 m/s in lane 1, y = 4 m)."""
    return make_scenario(validate_config({"scenario": "overtaking"}), 0)


def world(scenario, placed: dict[int, tuple[float, float]]) -> np.ndarray:
    """World states: vehicle 0 at (100, 4) heading 0, the ``placed`` ones at their (x, y), the rest far behind."""
    states = np.zeros((scenario.n_vehicles, 3))
    states[:, 0] = -500.0 - 50.0 * np.arange(scenario.n_vehicles)
    states[0] = [100.0, 4.0, 0.0]
    for i, (x, y) in placed.items():
        states[i, :2] = [x, y]
    return states


def observation(scenario, states: np.ndarray) -> dict[str, np.ndarray]:
    """Vehicle 0's observation of ``states`` with exact returns (only the keys the egos read),
    normalised as the scenario's config has it (the default)."""
    own = states[0]
    parts = {
        "state": own.copy(),
        "vehicles": sensors.relative_position(own, states[1:]),
        "vehicles_mask": np.ones(scenario.n_vehicles - 1, dtype=np.float64),
    }
    norm = active_normalization(scenario.config)
    return parts if norm is None else norm.apply(parts)


def test_cut_in_goes_for_the_vehicle_beside_it_and_holds_that_lane():
    sc = overtaking()
    ego = agents.CutInAgent(sc, 0)
    # vehicle 3 (26 m/s) in lane 2 will be 12 m behind in 1.5 s; vehicle 4 (33 m/s) in lane 0 about beside
    states = world(sc, {3: (104.0, 8.0), 4: (101.0, 0.0), 2: (100.0, -20.0)})
    u = ego(None, 0, states)
    assert (ego.target_vehicle, ego.target_lane) == (4, 0)
    assert u.shape == (1,) and u.dtype == np.float32 and u[0] < 0.0  # steering to lower y
    assert u[0] == np.float32(lane_keeping_yaw_rate(4.0, 0.0, 0.0, 0.12, 2.7, 0.5))
    # the vehicle gets out of the way: the ego keeps the lane it chose
    states[4, 1] = 8.0
    ego(None, 1, states)
    assert ego.target_lane == 0
    ego.reset()
    assert ego.target_lane is None and ego.step == 0


def test_cut_in_ignores_vehicles_two_lanes_away_or_not_beside_and_keeps_its_plan():
    sc = overtaking()
    ego = agents.CutInAgent(sc, 0)
    states = world(sc, {1: (100.0, 12.0), 2: (130.0, 0.0)})  # two lanes away; 30 m ahead
    u = ego(None, 5, states)
    assert ego.target_vehicle is None
    plan = sc.true_game.lane_targets[0, 5]
    assert u[0] == np.float32(lane_keeping_yaw_rate(4.0, 0.0, plan, 0.12, 2.7, 0.5))


def test_tailgate_takes_the_lane_of_the_nearest_slower_vehicle_ahead():
    sc = overtaking()
    speeds = sc.true_game.speed  # vehicle 0 is the fastest (34.5 m/s)
    assert speeds[0] == speeds.max()
    ego = agents.TailgateAgent(sc, 0)
    # vehicle 5 (25.5) ahead in lane 2, vehicle 3 (26) nearer ahead in lane 0, vehicle 1 (27) behind
    states = world(sc, {5: (140.0, 8.0), 3: (125.0, 0.1), 1: (90.0, 4.0)})
    u = ego(None, 0, states)
    assert (ego.target_vehicle, ego.target_lane) == (3, 0) and u[0] < 0.0


def test_tailgate_without_a_slower_vehicle_ahead_keeps_its_plan():
    sc = make_scenario(validate_config(), 0)  # the paper's highway: one speed for all
    ego = agents.TailgateAgent(sc, 0)
    states = sc.initial_states.copy()
    ego(None, 0, states)
    assert ego.target_vehicle is None


@pytest.mark.parametrize("normalize", [True, False], ids=["normalised", "metres"])
@pytest.mark.parametrize("kind", [agents.CutInAgent, agents.TailgateAgent])
def test_the_observation_alone_gives_the_same_choice_and_action(kind, normalize):
    sc = make_scenario(validate_config({"scenario": "overtaking", "normalize_observation": normalize}), 0)
    states = world(sc, {4: (101.0, 0.0), 3: (125.0, 0.0)})
    states[0, 2] = 0.05  # a heading, so that the returns' frame matters
    obs = observation(sc, states)
    a, b = kind(sc, 0), kind(sc, 0)
    ua, ub = a(None, 0, states), b(obs, 0)
    assert (a.target_vehicle, a.target_lane) == (b.target_vehicle, b.target_lane) != (None, None)
    np.testing.assert_allclose(ua, ub, atol=1e-6)
    # a flat observation too (the slots the ego reads filled in)
    layout = flat_layout(sc.config)
    flat = np.zeros(next(reversed(layout.values()))[0].stop, dtype=np.float32)
    for key in ("state", "vehicles", "vehicles_mask"):
        flat[layout[key][0]] = np.asarray(obs[key], dtype=np.float32).reshape(-1)
    c = kind(sc, 0)
    c(flat, 0)
    assert c.target_vehicle == a.target_vehicle


def test_a_curved_road_is_refused():
    ring = make_scenario(validate_config({"scenario": "ring"}), 0)
    with pytest.raises(ValueError, match="straight roads only"):
        agents.CutInAgent(ring, 0)


def test_vehicles_that_stopped_driving_are_not_targets():
    sc = overtaking()
    states = world(sc, {4: (101.0, 0.0)})
    obs = observation(sc, states)
    obs["vehicles_mask"][3] = 0  # vehicle 4 crashed or finished: it coasts on in the simulator
    ego = agents.CutInAgent(sc, 0)
    ego(obs, 0, states)
    assert ego.target_vehicle is None


@pytest.mark.parametrize(
    ("kind", "options", "match"),
    [
        (agents.CutInAgent, {"reach": -1.0}, "reach"),
        (agents.CutInAgent, {"lead": float("nan")}, "lead"),
        (agents.TailgateAgent, {"gain_lateral": 0.0}, "gain_lateral"),
        (agents.TailgateAgent, {"agent_index": 8}, "agent_index 8"),
    ],
)
def test_bad_options_name_the_value(kind, options, match):
    with pytest.raises(ValueError, match=match):
        kind(overtaking(), **options)


def test_bad_world_states_are_an_error():
    ego = agents.CutInAgent(overtaking(), 0)
    with pytest.raises(ValueError, match="world_states"):
        ego(None, 0, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="neither"):
        ego(None, 0)
