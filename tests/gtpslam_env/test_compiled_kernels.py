"""The single world's compiled kernels (the ``fast`` extra) against the NumPy kernels they replace.

Each loop (:func:`gtpslam_env.sensors.landmark_returns_loop`, :func:`~gtpslam_env.sensors.vehicle_returns_loop`,
:func:`gtpslam_env.dynamics.advance_loop`, :func:`gtpslam_env.simulation.collisions_loop`) is checked as plain
Python (always) and compiled (when numba is installed) against :mod:`gtpslam_env.batch`'s NumPy kernel on many
random worlds and on the edge cases: ranges at the limit, bearings at ±π, field-of-view edges, finished vehicles,
touching rectangles. Then whole episodes with and without the kernels agree to 1e-9.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import agents.feedback
import gtpslam_env  # noqa: F401  (registers the ids)
from agents import LaneKeepingAgent
from gtpslam_env import batch, dynamics, game, jit, reward, sensors, simulation
from tests.helpers import assert_close, run_parallel

KERNELS = [
    (sensors, "LANDMARK_RETURNS_KERNEL"),
    (sensors, "VEHICLE_RETURNS_KERNEL"),
    (dynamics, "ADVANCE_KERNEL"),
    (simulation, "COLLISIONS_KERNEL"),
    (game, "STRAIGHT_STAGE_COSTS_KERNEL"),
    (agents.feedback, "WORLD_CONTROLS_KERNEL"),
    (reward, "REWARDS_KERNEL"),
]
compiled = pytest.mark.skipif(not jit.enabled(), reason="numba (the fast extra) is not installed or GTPSLAM_JIT=0")


def _limits(sensing_range, field_of_view):
    return (
        math.inf if sensing_range is None else sensing_range,
        math.inf if field_of_view is None else 0.5 * field_of_view,
    )


def _forms(loop, kernel):
    """The loop as plain Python and, when numba is there, compiled."""
    return [loop] if kernel is None else [loop, kernel]


LIMITS = [(None, None), (60.0, None), (None, 2.0), (60.0, 2.0), (45.0, 2 * np.pi), (80.0, 0.3)]


@pytest.mark.parametrize(("sensing_range", "field_of_view"), LIMITS)
def test_landmark_returns_loop_is_the_numpy_kernel(sensing_range, field_of_view):
    rng = np.random.default_rng(0)
    for form in _forms(sensors.landmark_returns_loop, sensors.LANDMARK_RETURNS_KERNEL):
        for _ in range(40):
            m, n_lm = rng.integers(1, 6), rng.integers(0, 25)
            observers = np.column_stack([rng.uniform(0, 200, m), rng.uniform(-10, 10, m), rng.uniform(-4, 4, m)])
            landmarks = np.column_stack([rng.uniform(-50, 250, n_lm), rng.uniform(-30, 30, n_lm)])
            noise = rng.normal(0, [0.5, 0.3], (m, n_lm, 2))
            active = rng.random(m) < 0.7
            want, want_mask = batch.landmark_returns(observers, landmarks, noise, sensing_range, field_of_view, active)
            z, mask = form(observers, landmarks, noise, *_limits(sensing_range, field_of_view), active)
            np.testing.assert_array_equal(mask, want_mask)
            np.testing.assert_allclose(z, want, rtol=0, atol=1e-12)
            if m and n_lm and np.all(active):  # all driving: the NumPy kernel's active=None path too
                all_z, all_mask = batch.landmark_returns(observers, landmarks, noise, sensing_range, field_of_view)
                z, mask = form(observers, landmarks, noise, *_limits(sensing_range, field_of_view), active)
                np.testing.assert_array_equal(mask, all_mask)
                np.testing.assert_allclose(z, all_z, rtol=0, atol=1e-12)


def test_landmark_returns_loop_at_the_edges():
    # one observer at the origin heading along x; landmarks at the range limit (3-4-5: hypot exact),
    # straight behind (bearing ±π, from +0 and -0 in y), on the field-of-view edge (atan2(1, 1) = π/4)
    # and just past it, and one beyond the range
    observers = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi], [0.0, 0.0, -np.pi], [5.0, 5.0, 1.0]])
    landmarks = np.array([[30.0, 40.0], [-10.0, 0.0], [-10.0, -0.0], [10.0, 10.0], [10.0, 10.0 + 1e-9], [60.0, 0.0]])
    for noise_scale in (0.0, 1.0):
        noise = noise_scale * np.random.default_rng(1).normal(0, 0.1, (4, 6, 2))
        for limits in [(50.0, None), (50.0, np.pi / 2), (None, np.pi / 2), (50.0, 2 * np.pi), (None, None)]:
            active = np.array([True, True, True, False])  # the last observer has finished
            want, want_mask = batch.landmark_returns(observers, landmarks, noise, *limits, active)
            for form in _forms(sensors.landmark_returns_loop, sensors.LANDMARK_RETURNS_KERNEL):
                z, mask = form(observers, landmarks, noise, *_limits(*limits), active)
                np.testing.assert_array_equal(mask, want_mask)
                np.testing.assert_allclose(z, want, rtol=0, atol=1e-12)
                assert not mask[3].any() and not z[3].any()
    # the edges themselves are in view: the range limit and the field-of-view edge count as inside
    z, mask = sensors.landmark_returns_loop(observers[:1], landmarks, np.zeros((1, 6, 2)), 50.0, np.pi / 4, [True])
    assert mask[0].tolist() == [False, False, False, True, False, False]
    z, mask = sensors.landmark_returns_loop(observers[:1], landmarks, np.zeros((1, 6, 2)), 50.0, math.inf, [True])
    assert mask[0].tolist() == [True, True, True, True, True, False]
    assert z[0, 0, 0] == 50.0 and z[0, 1, 1] == -np.pi and z[0, 2, 1] == -np.pi  # wrap_angle's [-π, π)


def test_landmark_returns_loop_decides_the_range_as_hypot_does_near_it():
    """The loop skips ``hypot`` for landmarks surely out of range (their squared distance past the squared range
    by a relative 1e-9); at and around the range, a few ulps to 1e-8 either side, in every direction, its mask is
    NumPy's ``hypot(dx, dy) <= range`` exactly, and so are its returns."""
    observers = np.array([[3.25, -1.5, 0.4]])
    for sensing_range in (50.0, 100.0, 37.1):
        angles = np.linspace(-np.pi, np.pi, 29)
        factors = 1.0 + np.array([-1e-8, -1e-9, -1e-10, -4e-16, -2e-16, 0.0, 2e-16, 4e-16, 1e-10, 1e-9, 2e-9, 1e-8])
        r = (sensing_range * factors)[:, None] * np.ones_like(angles)
        landmarks = np.column_stack(
            [(observers[0, 0] + r * np.cos(angles)).ravel(), (observers[0, 1] + r * np.sin(angles)).ravel()]
        )
        noise = np.random.default_rng(2).normal(0, 0.1, (1, landmarks.shape[0], 2))
        want, want_mask = batch.landmark_returns(observers, landmarks, noise, sensing_range, None, np.ones(1, bool))
        assert 0 < want_mask.sum() < want_mask.size  # both sides of the range are there
        for form in _forms(sensors.landmark_returns_loop, sensors.LANDMARK_RETURNS_KERNEL):
            z, mask = form(observers, landmarks, noise, sensing_range, math.inf, np.ones(1, bool))
            np.testing.assert_array_equal(mask, want_mask)
            np.testing.assert_allclose(z, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize(("sensing_range", "field_of_view"), LIMITS)
def test_vehicle_returns_loop_is_the_numpy_kernel(sensing_range, field_of_view):
    rng = np.random.default_rng(2)
    for form in _forms(sensors.vehicle_returns_loop, sensors.VEHICLE_RETURNS_KERNEL):
        for _ in range(40):
            n = int(rng.integers(1, 7))
            others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64).reshape(n, n - 1)
            states = np.column_stack([rng.uniform(0, 120, n), rng.uniform(-8, 8, n), rng.uniform(-4, 4, n)])
            noise = rng.normal(0, 0.2, (n, n - 1, 2))
            active = rng.random(n) < 0.75
            pairs = active[:, None] & active[others]
            limits = (sensing_range, field_of_view)
            want, want_mask = batch.vehicle_returns(states, states[others], noise, *limits, pairs)
            z, mask = form(states, others, noise, *_limits(*limits), active)
            np.testing.assert_array_equal(mask, want_mask)
            np.testing.assert_allclose(z, want, rtol=0, atol=1e-12)
            if np.all(active):
                all_z, all_mask = batch.vehicle_returns(states, states[others], noise, *limits)
                z, mask = form(states, others, noise, *_limits(*limits), active)
                np.testing.assert_array_equal(mask, all_mask)
                np.testing.assert_allclose(z, all_z, rtol=0, atol=1e-12)


def test_vehicle_returns_loop_at_the_edges():
    # vehicle 1 at exactly 50 m ahead-left (30, 40), vehicle 2 straight behind, vehicle 3 on the 45° edge
    states = np.array([[0.0, 0.0, 0.0], [30.0, 40.0, 0.5], [-10.0, 0.0, np.pi], [10.0, 10.0, -np.pi]])
    others = np.array([[j for j in range(4) if j != i] for i in range(4)], dtype=np.int64)
    noise = np.random.default_rng(3).normal(0, 0.1, (4, 3, 2))
    for active in (np.ones(4, dtype=bool), np.array([True, True, False, True])):
        pairs = active[:, None] & active[others]
        for limits in [(50.0, None), (None, np.pi / 2), (50.0, np.pi / 2), (49.9, 2 * np.pi), (None, None)]:
            want, want_mask = batch.vehicle_returns(states, states[others], noise, *limits, pairs)
            for form in _forms(sensors.vehicle_returns_loop, sensors.VEHICLE_RETURNS_KERNEL):
                z, mask = form(states, others, noise, *_limits(*limits), active)
                np.testing.assert_array_equal(mask, want_mask)
                np.testing.assert_allclose(z, want, rtol=0, atol=1e-12)
    _, mask = sensors.vehicle_returns_loop(states, others, noise, 50.0, np.pi / 4, np.ones(4, dtype=bool))
    assert mask[0].tolist() == [False, False, True]  # 50 m away but at 53°; behind; on the 45° edge


def test_advance_loop_is_the_numpy_kernel():
    rng = np.random.default_rng(4)
    for form in _forms(dynamics.advance_loop, dynamics.ADVANCE_KERNEL):
        for trial in range(60):
            n = int(rng.integers(1, 7))
            states = np.column_stack([rng.uniform(0, 900, n), rng.uniform(-8, 8, n), rng.uniform(-np.pi, np.pi, n)])
            if trial % 3 == 0:  # headings at the wrap: the step crosses ±π
                states[:, 2] = rng.choice([np.pi - 1e-3, -np.pi, -np.pi + 1e-12, np.pi - 1e-15], n)
            controls = rng.uniform(-0.5, 0.5, n)
            speed = rng.uniform(20, 35, n)
            noise = rng.normal(0, [0.02, 0.02, 0.05], (n, 3))
            stepped = rng.random(n) < 0.7 if trial % 2 else np.ones(n, dtype=bool)
            for noisy in (False, True):
                want = batch.advance(states, controls, speed, 0.2, noise if noisy else None, stepped)
                got = form(states, controls, speed, 0.2, noise, noisy, stepped)
                np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
                assert np.all((got[:, 2] >= -np.pi) & (got[:, 2] < np.pi))
            want = batch.advance(states, controls, speed, 0.2, noise, None)  # stepped=None: every vehicle
            np.testing.assert_allclose(form(states, controls, speed, 0.2, noise, True, np.ones(n, dtype=bool)), want,
                                       rtol=0, atol=1e-12)  # fmt: skip


def _contact_worlds(rng, count):
    for _ in range(count):
        n = int(rng.integers(1, 7))
        # crowded: many pairs inside the pre-filter's diagonal, some overlapping, some not
        states = np.column_stack([rng.uniform(0, 12, n), rng.uniform(-3, 3, n), rng.uniform(-np.pi, np.pi, n)])
        yield states, rng.random(n) < 0.8


class _NoRoad:
    def off_road(self, states):
        return np.zeros(states.shape[:-1], dtype=bool)


def test_collisions_loop_is_the_numpy_kernel():
    rng = np.random.default_rng(5)
    hits = 0
    for form in _forms(simulation.collisions_loop, simulation.COLLISIONS_KERNEL):
        for states, active in _contact_worlds(rng, 300):
            n = states.shape[0]
            a, b = np.triu_indices(n, 1)
            want, _ = batch.contacts(states, active, _NoRoad(), (a, b))
            got = form(states, active, a, b, batch.VEHICLE_LENGTH, batch.VEHICLE_WIDTH)
            np.testing.assert_array_equal(got, want)
            hits += int(want.sum())
    assert hits > 50  # the worlds do collide


def test_collisions_loop_touching_and_apart():
    # two aligned cars nose to tail: touching (5 m apart) collides, 5 m + 1e-9 does not; side by side at 2 m
    a, b = np.array([0]), np.array([1])
    for gap, hit in [(5.0, True), (5.0 + 1e-9, False), (4.0, True)]:
        states = np.array([[0.0, 0.0, 0.0], [gap, 0.0, 0.0]])
        for form in _forms(simulation.collisions_loop, simulation.COLLISIONS_KERNEL):
            assert form(states, np.ones(2, dtype=bool), a, b, 5.0, 2.0).tolist() == [hit, hit]
            assert not form(states, np.array([True, False]), a, b, 5.0, 2.0).any()  # a finished car is not hit
    states = np.array([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 2.0 + 1e-9, 0.0]])
    got = simulation.collisions_loop(states[[0, 2]], np.ones(2, dtype=bool), a, b, 5.0, 2.0)
    assert got.tolist() == [False, False]
    got = simulation.collisions_loop(states[:2], np.ones(2, dtype=bool), a, b, 5.0, 2.0)
    assert got.tolist() == [True, True]


@pytest.mark.parametrize("sigma_interaction", [None, 0.1, 2.5])
def test_straight_stage_costs_loop_is_stage_costs_at(sigma_interaction):
    rng = np.random.default_rng(6)
    for form in _forms(game.straight_stage_costs_loop, game.STRAIGHT_STAGE_COSTS_KERNEL):
        for trial in range(80):
            n = int(rng.integers(1, 7))
            states = np.column_stack([rng.uniform(0, 40, n), rng.uniform(-6, 6, n), rng.uniform(-4, 4, n)])
            if trial % 4 == 0 and n > 1:  # edges: headings at ±π, two vehicles on one spot (1/0 = inf)
                states[0, 2] = rng.choice([np.pi, -np.pi])
                states[1, :2] = states[0, :2]
            controls = rng.uniform(-0.5, 0.5, n)
            lane_y = rng.choice([0.0, 4.0, 8.0], n)
            sigmas = [rng.uniform(0.2, 3.0, n) for _ in range(3)]
            active = rng.random(n) < 0.75 if trial % 2 else np.ones(n, dtype=bool)
            with np.errstate(divide="ignore"):  # NumPy's 1/0 on the shared spot
                want = game.stage_costs_at(states, controls, lane_y, *sigmas, sigma_interaction, active)
                want_all = game.stage_costs_at(states, controls, lane_y, *sigmas, sigma_interaction)
            got = form(states, controls, lane_y, *sigmas, math.nan if sigma_interaction is None else sigma_interaction,
                       active)  # fmt: skip
            np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-12)
            assert np.array_equal(np.isnan(got), ~active)
            if np.all(active):
                np.testing.assert_allclose(got, want_all, rtol=1e-14, atol=1e-12)


def test_rewards_loop_is_rewards():
    rng = np.random.default_rng(7)
    weights = reward.RewardWeights(progress=1.3, cost=0.5, cost_scale=10.0, collision=50.0, off_road=20.0)
    for form in _forms(reward.rewards_loop, reward.REWARDS_KERNEL):
        for trial in range(60):
            n = int(rng.integers(1, 7))
            x_before = rng.uniform(0, 900, n)
            x_after = x_before + rng.uniform(-2, 8, n)
            costs = rng.exponential(20.0, n)
            if trial % 3 == 0:  # finished vehicles' NaN costs, an infinite cost (1/0 interaction)
                costs[0] = np.nan if trial % 2 else np.inf
            collision, off_road = rng.random(n) < 0.3, rng.random(n) < 0.3
            if trial % 4 == 0:
                collision[:], off_road[:] = False, False
            step_length = rng.uniform(4, 7, n)
            want = reward.rewards(x_before, x_after, costs, collision, off_road, step_length, weights)
            got = form(x_before, x_after, costs, collision, off_road, step_length, weights.progress, weights.cost,
                       weights.cost_scale, weights.collision, weights.off_road)  # fmt: skip
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


# --- whole episodes with and without the kernels -------------------------------------------


@pytest.fixture
def numpy_kernels(monkeypatch):
    """A function that switches the compiled kernels off (the NumPy path, as with ``GTPSLAM_JIT=0``)."""

    def off():
        for module, name in KERNELS:
            monkeypatch.setattr(module, name, None)

    return off


def _gym_episode(config, seed):
    env = gym.make("gtpslam_env/Highway-v0", config=config)
    observation, info = env.reset(seed=seed)
    records = [(observation, info)]
    ego = LaneKeepingAgent(env.unwrapped.scenario, 0)
    done = False
    while not done:
        observation, reward, terminated, truncated, info = env.step(ego(observation))
        records.append((observation, reward, terminated, truncated, info))
        done = terminated or truncated
    return records, env.unwrapped.episode_log


EPISODE_CONFIGS = [
    {},  # the default: feedback opponents, 100 m landmark range
    {"observation": "flat", "normalize_observation": False},
    {"field_of_view": 2.0, "vehicle_sensing_range": 30.0, "vehicle_field_of_view": 3.0, "sensing_range": None},
    {"opponent": "random", "process_noise_std": [0.0, 0.0, 0.0]},  # vehicles leave the road: finished vehicles
]


@compiled
@pytest.mark.parametrize("config", EPISODE_CONFIGS, ids=["default", "flat", "limited-sensing", "random"])
def test_episodes_with_and_without_the_kernels_agree(config, numpy_kernels):
    seeds = (7, 11)
    with_kernels = [_gym_episode(config, seed) for seed in seeds]
    numpy_kernels()
    without = [_gym_episode(config, seed) for seed in seeds]
    assert_close(with_kernels, without, atol=1e-9)
    if config.get("opponent") == "random":
        assert any(log.ended_early.any() for _, log in with_kernels)


@compiled
@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["ring", "merge", "overtaking"])
def test_suite_episodes_with_and_without_the_kernels_agree(scenario, numpy_kernels):
    # the curved road (its stage costs take the NumPy function, its progress the rewards kernel), the
    # on-ramp's lane end, eight vehicles; lane-keeping opponents (no equilibrium solve)
    config = {"scenario": scenario, "opponent": "lane-keeping"}
    with_kernels = _gym_episode(config, 3)
    numpy_kernels()
    assert_close(with_kernels, _gym_episode(config, 3), atol=1e-9)


@compiled
def test_parallel_episode_with_and_without_the_kernels_agree(numpy_kernels):
    with_kernels = run_parallel(seed=5, drivers="random")
    numpy_kernels()
    without = run_parallel(seed=5, drivers="random")
    assert_close(with_kernels, without, atol=1e-9)
    assert with_kernels[1].ended_early.any()  # some vehicles finished early
