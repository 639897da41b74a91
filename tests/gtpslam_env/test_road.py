"""The road description: frenet ↔ pose round trips, the straight road as it was, the ring's
edges, progress and frames (lane keeping on the ring costs nothing), and lane keepers on it."""

from __future__ import annotations

import numpy as np
import pytest

from gtpslam_env import dynamics
from gtpslam_env import game as G
from gtpslam_env import scenario as scenario_module
from gtpslam_env.config import validate_config
from gtpslam_env.road import RingRoad, StraightRoad, lane_error, lane_start_states, road_frames
from gtpslam_env.scenario import make_road, make_scenario

CENTERS = np.array([0.0, 4.0, 8.0])


def ring(radius: float = 120.0) -> RingRoad:
    return RingRoad(radius, CENTERS, 4.0)


def test_straight_road_is_x_along_y_across():
    road = StraightRoad(CENTERS, 4.0)
    assert scenario_module.StraightRoad is StraightRoad  # the old import keeps working
    pts = np.array([[12.5, -1.0], [300.0, 9.5]])
    s, d = road.frenet(pts)
    np.testing.assert_array_equal(s, pts[:, 0])
    np.testing.assert_array_equal(d, pts[:, 1])
    np.testing.assert_array_equal(road.pose_at(s, d), np.c_[pts, np.zeros(2)])
    np.testing.assert_array_equal(road.off_road(np.array([[0.0, -2.1, 0], [0, 9.9, 0], [0, 10.1, 0]])), [1, 0, 1])
    assert road.edges == (-2.0, 10.0) and not road.closed
    states = np.array([[0.0, 1.0, 0.0]]), np.array([[6.5, 3.0, 0.2]])
    np.testing.assert_array_equal(road.progress(*states), [6.5])
    assert road_frames(road, np.zeros(2), np.zeros((2, 4)), np.full(2, 30.0), 0.2) == (None, None)


@pytest.mark.parametrize("radius", [40.0, 120.0, 500.0])
def test_ring_frenet_and_pose_round_trip(radius):
    road = ring(radius)
    rng = np.random.default_rng(0)
    s = rng.uniform(0.0, road.length, 200)
    d = rng.uniform(-6.0, 14.0, 200)
    poses = road.pose_at(s, d)
    s2, d2 = road.frenet(poses)
    np.testing.assert_allclose(d2, d, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (s2 - s) / radius)) * radius, 0.0, atol=1e-8)
    # the heading is the tangent: a small step along it keeps d and advances s
    ahead = poses[:, :2] + 1e-4 * np.c_[np.cos(poses[:, 2]), np.sin(poses[:, 2])]
    _, d3 = road.frenet(ahead)
    np.testing.assert_allclose(d3, d, atol=1e-7)
    np.testing.assert_allclose(road.curvature(d), 1.0 / (radius - d))
    np.testing.assert_allclose(road.pose_at(0.0, 3.0), [0.0, 3.0, 0.0], atol=1e-12)  # s = 0: the origin, heading +x


def test_ring_off_road_and_edges():
    road = ring()
    assert road.edges == (-2.0, 10.0) and road.closed
    s = np.array([10.0, 200.0, 400.0, 600.0, 700.0])
    d = np.array([-2.1, -1.9, 9.9, 10.1, 4.0])
    np.testing.assert_array_equal(road.off_road(road.pose_at(s, d)), [True, False, False, True, False])
    with pytest.raises(ValueError, match="cannot hold"):
        RingRoad(9.0, CENTERS, 4.0)


def test_ring_progress_sums_to_the_laps_driven():
    road = ring()
    s = np.linspace(0.0, 2.5 * road.length, 400)
    poses = road.pose_at(s, np.full_like(s, 4.0))
    steps = road.progress(poses[:-1], poses[1:])
    assert steps.sum() == pytest.approx(2.5 * road.length, rel=1e-12)
    assert np.all(steps > 0)


def test_lane_keeping_on_the_ring_has_no_heading_or_effort_residual():
    road = ring()
    dt, k = 0.2, 300
    speeds = np.array([30.0, 27.0, 33.0])
    s0 = np.array([0.0, 100.0, 600.0])
    plan = np.repeat(CENTERS[:, None], k + 1, axis=1)
    frames, u_ref = road_frames(road, s0, plan, speeds, dt)
    states = dynamics.rollout(lane_start_states(road, s0, CENTERS, speeds, dt), u_ref, speeds, dt)
    _, d = road.frenet(states)
    np.testing.assert_allclose(d, plan, atol=1e-9)  # the Euler steps stay on the lane circles
    for i in range(3):
        lane = G.lane_residual(states[i], plan[i], 1.0, frames[i])
        assert np.abs(lane).max() < 5e-3  # d·(cos(u·dt/2) − 1): millimetres
        assert np.abs(G.heading_residual(states[i], 0.1, frames[i])).max() < 1e-9
        assert np.abs(G.control_residual(u_ref[i], 0.03, u_ref[i])).max() == 0.0
    # the yaw rate that keeps the lane is about v / (R − d), well inside the action bound
    np.testing.assert_allclose(u_ref[:, 0], speeds / (road.radius - CENTERS), rtol=1e-3)
    assert u_ref.max() < validate_config({"scenario": "ring"})["max_yaw_rate"]
    # what a lane keeper reads: on the lane, no error, the lane's yaw rate as feed-forward
    d, heading, u_ff = lane_error(road, states[:, 50], speeds, dt)
    np.testing.assert_allclose(d, CENTERS, atol=1e-9)
    np.testing.assert_allclose(heading, 0.0, atol=1e-9)
    np.testing.assert_allclose(u_ff, u_ref[:, 50], rtol=1e-12)


def test_lane_keeping_costs_on_the_ring_what_it_costs_on_a_straight_road():
    """Stage costs of exact lane keeping: ~0 on the ring (frames), exactly 0 on the straight road."""
    ring_sc = make_scenario(validate_config({"scenario": "ring", "initial_state_std": [0.0, 0.0, 0.0]}), 0)
    g = ring_sc.true_game
    states = dynamics.rollout(ring_sc.initial_states, g.control_ref, g.speed, g.dt)
    for k in (1, 100, 250):
        costs = G.stage_costs_at(
            states[:, k], g.control_ref[:, k - 1], g.lane_targets[:, k], g.sigma_lane, g.sigma_heading,
            g.sigma_control, None, **G.stage_frames(g, k),
        )  # fmt: skip
        assert costs.max() < 1e-4


def test_make_road_follows_the_config():
    assert isinstance(make_road(validate_config()), StraightRoad)
    road = make_road(validate_config({"scenario": "ring", "ring_radius": 150.0}))
    assert isinstance(road, RingRoad) and road.radius == 150.0
