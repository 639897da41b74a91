"""The highway-env integration pieces and the world's per-step models."""

from __future__ import annotations

import numpy as np
import pytest
from highway_env.road.road import Road

from gtpslam_env import dynamics
from gtpslam_env.config import horizon, validate_config
from gtpslam_env.highway import (
    DubinsVehicle,
    HighwayWorld,
    LandmarkLidarObservation,
    LandmarkObject,
    VehicleObservation,
    YawRateAction,
    highway_network,
    road_extent,
)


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


def test_dubins_vehicle_steps_with_the_motion_model():
    road = Road(network=highway_network(validate_config()))
    v = DubinsVehicle(road, [10.0, 4.0], 0.05, 30.0)
    assert v.lane_index == ("0", "1", 1)
    v.act(0.3)
    v.step(0.2)
    expected = dynamics.step(np.array([10.0, 4.0, 0.05]), np.array(0.3), 30.0, 0.2)
    np.testing.assert_allclose(v.state, expected)
    assert v.speed == 30.0
    v.act({"yaw_rate": -0.1})
    assert v.yaw_rate == -0.1
    v.set_pose(50.0, 0.3, 0.0)
    assert v.lane_index == ("0", "1", 0)  # derived from the position, never stale


def test_yaw_rate_action_type():
    world = HighwayWorld({"max_yaw_rate": 0.3})
    world.new_episode(0)
    action = world.action_types[2]
    assert isinstance(action, YawRateAction) and action.space() is action.space()
    assert action.space().low[0] == pytest.approx(-0.3) and action.vehicle_class is DubinsVehicle
    action.act(np.array([1.0]))
    assert world.controlled_vehicles[2].yaw_rate == pytest.approx(0.3)


def test_component_observation_types():
    world = HighwayWorld()
    world.new_episode(0)
    lidar = LandmarkLidarObservation(world, observer=1).observe()
    assert set(lidar) == {"landmarks", "landmarks_mask"}
    np.testing.assert_array_equal(lidar["landmarks"], world.frame.landmarks[1])
    vehicles = VehicleObservation(world, observer=3).observe()
    assert vehicles["vehicles"].shape == (3, 2)
    assert vehicles in VehicleObservation(world).space()


def test_landmarks_are_non_collidable_road_objects():
    world = HighwayWorld()
    world.new_episode(0)
    objects = world.road.objects
    assert len(objects) == 20 and all(isinstance(o, LandmarkObject) for o in objects)
    assert not any(o.collidable for o in objects)
    np.testing.assert_array_equal([o.position for o in objects], world.scenario.landmarks)
    assert {o.kind for o in objects} <= {"speed_limit_sign", "exit_sign", "light_pole"}


def place(world: HighwayWorld, states) -> tuple[np.ndarray, np.ndarray]:
    world.states = np.asarray(states, dtype=float)
    for v, (x, y, h) in zip(world.controlled_vehicles, world.states.tolist(), strict=True):
        v.set_pose(x, y, h)
    return world._contacts()


def test_collision_uses_the_vehicle_rectangles():
    world = HighwayWorld()
    world.new_episode(0)
    far = [[0.0, 0.0, 0.0], [50.0, 0.0, 0.0], [100.0, 4.0, 0.0], [150.0, 8.0, 0.0]]
    collision, off_road = place(world, far)
    assert not collision.any() and not off_road.any()
    # side by side 2.5 m apart: inside the distance pre-filter but the 2 m wide bodies do not touch
    collision, _ = place(world, [[0.0, 0.0, 0.0], [0.0, 2.5, 0.0], *far[2:]])
    assert not collision.any()
    # 4.5 m nose to tail in one lane: the 5 m long bodies overlap
    collision, _ = place(world, [[0.0, 0.0, 0.0], [4.5, 0.0, 0.0], *far[2:]])
    np.testing.assert_array_equal(collision, [True, True, False, False])
    # diagonal: 3.5 m apart along x and 2.5 m along y; rotated by 0.6 rad, its rear corner cuts in
    collision, _ = place(world, [[0.0, 0.0, 0.0], [3.5, 2.5, 0.6], *far[2:]])
    assert collision[0] and collision[1]
    # the same offset turned the other way: the rectangles miss each other
    collision, _ = place(world, [[0.0, 0.0, 0.0], [3.5, 2.5, -0.6], *far[2:]])
    assert not collision.any()


def test_off_road_is_the_centre_beyond_a_road_edge():
    world = HighwayWorld()
    world.new_episode(0)
    y_min, y_max = world.scenario.road_edges
    _, off_road = place(world, [[0, y_min - 0.01, 0], [50, y_max + 0.01, 0], [100, y_min + 0.01, 0], [150, y_max, 0]])
    np.testing.assert_array_equal(off_road, [True, True, False, False])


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
