"""The world's speed channel: each vehicle's speed is a state, bounded, driven by the action's acceleration;
the Gymnasium env's (yaw rate, acceleration) action; the episode log of (ω, v) controls."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.errors import ActionError
from gtpslam_env.log import EpisodeLog
from gtpslam_env.simulation import Simulation

QUIET = {"initial_state_std": [0.0, 0.0, 0.0], "process_noise_std": [0.0, 0.0, 0.0]}


def speed_config(**extra):
    return validate_config({"scenario": "merge", "longitudinal": "acceleration", "horizon": 8, **QUIET, **extra})


def test_each_vehicles_speed_is_a_bounded_state_driven_by_its_acceleration():
    cfg = speed_config(speed_bounds=[20.0, 31.0])
    sim = Simulation(cfg)
    sc = sim.start(0)
    n, dt = sc.n_vehicles, cfg["dt"]
    np.testing.assert_array_equal(sim.speeds, sc.true_game.initial_speed)
    accel = np.zeros(n)
    accel[0], accel[1] = -5.0, 40.0  # vehicle 1 is held at v_max
    before, speeds = sim.states.copy(), sim.speeds.copy()
    sim.step(np.stack([np.zeros(n), accel], axis=1))
    expected = np.clip(speeds + accel * dt, 20.0, 31.0)
    np.testing.assert_allclose(sim.speeds, expected, rtol=0, atol=1e-12)
    moved = np.hypot(*(sim.states[:, :2] - before[:, :2]).T)
    np.testing.assert_allclose(moved, expected * dt, rtol=1e-12)  # each drove the step at its new speed
    assert sim.world_states.shape == (n, 4)
    np.testing.assert_array_equal(sim.world_states[:, 3], sim.speeds)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        sim.step(np.zeros(n))


def test_the_log_holds_each_steps_yaw_rate_and_speed_and_round_trips(tmp_path):
    cfg = speed_config()
    sim = Simulation(cfg)
    sc = sim.start(1)
    n = sc.n_vehicles
    for k in range(3):
        sim.step(np.stack([np.full(n, 0.01 * k), np.full(n, -2.0)], axis=1))
    log = sim.episode_log
    assert log.controls.shape == (n, 3, 2)
    np.testing.assert_allclose(log.speeds[:, -1], sc.true_game.initial_speed - 3 * 2.0 * cfg["dt"], atol=1e-12)
    np.testing.assert_allclose(log.controls[:, :, 0], [[0.0, 0.01, 0.02]] * n, atol=1e-12)
    back = EpisodeLog.load(log.save(tmp_path / "speed.npz"))
    np.testing.assert_array_equal(back.controls, log.controls)
    assert back.true_game.speed_channel and back.nominal_game.speed_channel
    np.testing.assert_array_equal(back.true_game.initial_speed, log.true_game.initial_speed)
    assert back.true_game.sigma_accel == log.true_game.sigma_accel
    with pytest.raises(ConfigError, match="the estimators do not model it yet"):
        back.problem()


def test_a_constant_speed_log_keeps_the_version_3_layout(tmp_path):
    from tests.helpers import tiny_log

    path = tiny_log().save(tmp_path / "constant.npz")
    with np.load(path) as saved:
        assert not any(name.endswith(("longitudinal", "sigma_speed", "sigma_accel", "initial_speed")) for name in saved)
    assert EpisodeLog.load(path).controls.ndim == 2


def test_the_env_takes_a_yaw_rate_and_an_acceleration():
    env = gym.make("gtpslam_env/Merge-v0", config={**speed_config(), "opponent": "lane-keeping"})
    assert env.action_space.shape == (2,)
    np.testing.assert_allclose(env.action_space.high, [0.5, 8.0])
    env.reset(seed=0)
    world = env.unwrapped
    v0 = world.sim.speeds.copy()
    env.step(np.array([0.0, -30.0], dtype=np.float32))  # clipped to the ±8 m/s² bound
    assert world.sim.speeds[0] == pytest.approx(v0[0] - 8.0 * 0.2)
    np.testing.assert_allclose(world.sim.speeds[1:], v0[1:])  # the lane keepers keep their speeds
    assert world.states.shape == (world.sim.n_vehicles, 4)
    with pytest.raises(ActionError, match="acceleration nan is not finite"):
        env.step(np.array([0.0, np.nan]))
    with pytest.raises(ActionError, match=r"shape \(1,\).*\(2,\)"):
        env.step(np.array([0.1]))


def test_a_scripted_aggressive_ego_keeps_its_speed():
    from agents.scripted import CutInAgent

    env = gym.make("gtpslam_env/Merge-v0", config={**speed_config(), "opponent": "lane-keeping"})
    observation, _ = env.reset(seed=0)
    world = env.unwrapped
    ego = CutInAgent(world.scenario, 0)
    action = ego(observation, 0, world.states)
    assert action.shape == (2,) and action[1] == 0.0


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"speed_bounds": [30.0, 20.0]}, r"speed_bounds.*0 <= v_min < v_max"),
        ({"speed_bounds": [-1.0, 20.0]}, "speed_bounds"),
        ({"max_acceleration": 0.0}, "max_acceleration"),
        ({"speed_bounds": [0.0, 25.0]}, r"leaves out the speed of vehicle\(s\)"),
    ],
)
def test_bad_speed_channel_world_keys_are_config_errors(overrides, message):
    with pytest.raises(ConfigError, match=message):
        validate_config({"scenario": "overtaking", "longitudinal": "acceleration", **overrides})
