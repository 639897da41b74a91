"""The simulator's per-step models and the highway-env adapter pieces."""

from __future__ import annotations

import numpy as np
import pytest
from highway_env import utils
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle

import gtpslam_env
from gtpslam_env.action import action_space
from gtpslam_env.config import horizon, validate_config
from gtpslam_env.highway import DubinsVehicle, LandmarkObject, highway_network, road_extent
from gtpslam_env.simulation import VEHICLE_LENGTH, VEHICLE_WIDTH, Simulation, rectangles_overlap


def test_road_network_follows_highway_env_conventions():
    config = validate_config({"lanes_count": 4, "lane_width": 3.5})
    net = highway_network(config)
    lanes = net.graph["0"]["1"]
    assert len(lanes) == 4
    for i, lane in enumerate(lanes):
        assert lane.width == 3.5
        np.testing.assert_allclose(lane.position(100.0, 0.0), [lane.start[0] + 100.0, i * 3.5])
    start, end = road_extent(config)
    reach = horizon(config) * config["speed"] * config["dt"]
    assert start < 0.0 and end > max(config["road_length"], max(config["start_offsets"]) + reach)
    assert end - start < config["road_length"] + 300.0  # "slightly longer"


def test_dubins_vehicle_shows_a_pose_and_derives_its_lane():
    road = Road(network=highway_network(validate_config()))
    v = DubinsVehicle(road, [10.0, 4.0], 0.05, 30.0)
    assert v.lane_index == ("0", "1", 1) and v.speed == 30.0
    v.set_pose(50.0, 0.3, 0.1)
    np.testing.assert_allclose(v.state, [50.0, 0.3, 0.1])
    assert v.lane_index == ("0", "1", 0)  # derived from the position, never stale
    assert (DubinsVehicle.LENGTH, DubinsVehicle.WIDTH) == (VEHICLE_LENGTH, VEHICLE_WIDTH)
    assert (Vehicle.LENGTH, Vehicle.WIDTH) == (VEHICLE_LENGTH, VEHICLE_WIDTH)  # what the viewer draws


def test_action_space():
    space = action_space(0.3)
    assert space.shape == (1,) and space.dtype == np.float32
    assert space.low[0] == pytest.approx(-0.3) and space.high[0] == pytest.approx(0.3)


def test_landmarks_are_non_collidable_road_objects():
    env = gtpslam_env.parallel_env()
    env.reset(seed=0)
    objects = env.scene.road.objects
    assert len(objects) == 20 and all(isinstance(o, LandmarkObject) for o in objects)
    assert not any(o.collidable for o in objects)
    np.testing.assert_array_equal([o.position for o in objects], env.scenario.landmarks)
    assert {o.kind for o in objects} <= {"speed_limit_sign", "exit_sign", "light_pole"}


def started() -> Simulation:
    sim = Simulation(validate_config())
    sim.start(0)
    return sim


def test_collision_uses_the_vehicle_rectangles():
    sim = started()
    far = [[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [100.0, 4.0, 0.0], [150.0, 8.0, 0.0]]
    collision, off_road = sim.contacts(np.array(far))
    assert not collision.any() and not off_road.any()
    # side by side 2.5 m apart: inside the distance pre-filter but the 2 m wide bodies do not touch
    collision, _ = sim.contacts(np.array([[0.0, 0.0, 0.0], [0.0, 2.5, 0.0], *far[2:]]))
    assert not collision.any()
    # 4.5 m nose to tail in one lane: the 5 m long bodies overlap
    collision, _ = sim.contacts(np.array([[0.0, 0.0, 0.0], [4.5, 0.0, 0.0], *far[2:]]))
    np.testing.assert_array_equal(collision, [True, True, False, False])
    # diagonal: 3.5 m apart along x and 2.5 m along y; rotated by 0.6 rad, its rear corner cuts in
    collision, _ = sim.contacts(np.array([[0.0, 0.0, 0.0], [3.5, 2.5, 0.6], *far[2:]]))
    assert collision[0] and collision[1]
    # the same offset turned the other way: the rectangles miss each other
    collision, _ = sim.contacts(np.array([[0.0, 0.0, 0.0], [3.5, 2.5, -0.6], *far[2:]]))
    assert not collision.any()


@pytest.mark.slow
def test_rectangle_test_agrees_with_highway_envs_polygon_test():
    rng = np.random.default_rng(0)
    a = np.column_stack([np.zeros(2000), np.zeros(2000), rng.uniform(-np.pi, np.pi, 2000)])
    b = np.column_stack([rng.uniform(-6, 6, 2000), rng.uniform(-4, 4, 2000), rng.uniform(-np.pi, np.pi, 2000)])
    ours = rectangles_overlap(a, b, VEHICLE_LENGTH, VEHICLE_WIDTH)
    theirs = []
    for sa, sb in zip(a, b, strict=True):
        va, vb = Vehicle(None, sa[:2], sa[2]), Vehicle(None, sb[:2], sb[2])
        theirs.append(utils.are_polygons_intersecting(va.polygon(), vb.polygon(), np.zeros(2), np.zeros(2))[0])
    np.testing.assert_array_equal(ours, theirs)
    assert 0.2 < ours.mean() < 0.8  # both outcomes are well represented


def test_off_road_is_the_centre_beyond_a_road_edge():
    sim = started()
    y_min, y_max = sim.scenario.road_edges
    states = np.array([[0, y_min - 0.01, 0], [50, y_max + 0.01, 0], [100, y_min + 0.01, 0], [150, y_max, 0]])
    _, off_road = sim.contacts(states)
    np.testing.assert_array_equal(off_road, [True, True, False, False])


@pytest.mark.slow
def test_environment_speed_benchmark_runs():
    from gtpslam_env.speed.env import parallel_env_speed

    result = parallel_env_speed(episodes=3)
    assert result["episode_steps"] == 166
    assert result["steps_per_s"] > 0  # a figure, not a timed test: see `gtpslam speed env`


def test_vehicle_sensing_range_and_field_of_view_limit_inter_vehicle_returns():
    import gtpslam_env

    fov = 2 * np.pi / 3
    env = gtpslam_env.parallel_env(config={"vehicle_sensing_range": 15.0, "vehicle_field_of_view": fov})
    observations, _ = env.reset(seed=0)
    states = env.state()
    for i, agent in enumerate(env.possible_agents):
        others = [j for j in range(4) if j != i]
        d = states[others, :2] - states[i, :2]
        c, s = np.cos(states[i, 2]), np.sin(states[i, 2])
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
        expected = (np.hypot(*local.T) <= 15.0) & (np.abs(np.arctan2(local[:, 1], local[:, 0])) <= fov / 2)
        np.testing.assert_array_equal(observations[agent]["vehicles_mask"].astype(bool), expected)
        assert np.all(observations[agent]["vehicles"][~expected] == 0.0)
    # the default scenario: vehicle_1 is 11 m ahead of the ego, vehicles 2 and 3 behind it
    np.testing.assert_array_equal(observations["vehicle_0"]["vehicles_mask"], [1, 0, 0])
    log = env.episode_log
    ego_targets = log.relative_returns.target[log.relative_returns.observer == 0]
    np.testing.assert_array_equal(ego_targets, [1])


@pytest.mark.slow
def test_the_simulation_alone_reproduces_the_parallel_env_episode():
    from agents import LaneKeepingAgent
    from tests.helpers import logs_equal, run_parallel

    _, parallel_log = run_parallel(seed=5)
    sim = Simulation(validate_config())
    sim.start(5)
    drivers = [LaneKeepingAgent(sim.scenario, i) for i in range(sim.n_vehicles)]
    while not sim.done:
        controls = np.array([float(d(sim.frame.observation(i))[0]) for i, d in enumerate(drivers)])
        sim.step(controls)
    logs_equal(sim.episode_log, parallel_log)
