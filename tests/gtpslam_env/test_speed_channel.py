"""The speed channel (``longitudinal="acceleration"``): its dynamics, its two game terms, its config
keys, and the clear refusals of the parts that do not model it yet."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gtpslam_env import dynamics
from gtpslam_env import game as G
from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.scenario import make_scenario
from tests.helpers import numerical_jacobian, random_arrays, small_game, speed_controls, speed_game


def test_a_constant_speed_rollout_is_the_dubins_rollout():
    rng = np.random.default_rng(0)
    x0 = np.array([[0.0, 0.0, 0.1], [5.0, 4.0, -0.05]])
    yaw = rng.normal(size=(2, 7)) * 0.2
    speeds = np.array([30.0, 25.5])
    controls = np.stack([yaw, np.broadcast_to(speeds[:, None], yaw.shape)], axis=-1)
    np.testing.assert_array_equal(
        dynamics.rollout_controls(x0, controls, None, 0.2, "acceleration"), dynamics.rollout(x0, yaw, speeds, 0.2)
    )
    np.testing.assert_array_equal(
        dynamics.rollout_controls(x0, yaw, speeds, 0.2), dynamics.rollout(x0, yaw, speeds, 0.2)
    )


def test_each_step_drives_its_own_speed():
    controls = np.array([[0.0, 10.0], [0.0, 20.0], [0.0, 0.0]])
    states = dynamics.rollout_controls(np.zeros(3), controls, None, 0.5, "acceleration")
    np.testing.assert_allclose(states[:, 0], [0.0, 5.0, 15.0, 15.0])  # braked to a stop: no motion in the last step
    np.testing.assert_allclose(states[:, 1:], 0.0)


def test_the_speed_jacobian_matches_a_numerical_derivative():
    rng = np.random.default_rng(1)
    states = np.column_stack([rng.normal(size=(4, 2)), rng.uniform(-1, 1, 4)])
    yaw = rng.normal(size=4) * 0.2
    v = 30.0 + rng.normal(size=4)
    numeric = numerical_jacobian(lambda s: dynamics.step(states, yaw, s, 0.2), v)  # (4, 3, 4)
    analytic = dynamics.speed_jacobian(states, 0.2)[..., 0]
    np.testing.assert_allclose(np.einsum("iji->ij", numeric), analytic, atol=1e-8)


def test_split_controls_refuses_controls_without_a_speed():
    with pytest.raises(ValueError, match=r"\(ω, v\) pairs"):
        dynamics.split_controls(np.zeros((2, 5)), 30.0, "acceleration")
    with pytest.raises(ValueError, match="longitudinal must be one of"):
        dynamics.split_controls(np.zeros((2, 5)), 30.0, "jerk")


def test_the_speed_and_acceleration_terms_are_their_formulas():
    v = np.array([[30.0, 28.0, 27.0], [25.0, 25.5, 26.5]])
    np.testing.assert_allclose(
        G.speed_residual(v, np.array([[30.0], [25.0]]), 2.0)[..., 0], [[0, -1, -1.5], [0, 0.25, 0.75]]
    )
    accel = G.acceleration_residual(v, np.array([31.0, 25.0]), 0.5, 4.0)[..., 0]
    # ((v_k − v_{k−1}) / dt) / σ_accel, v_{−1} the current speed
    np.testing.assert_allclose(accel, [[-0.5, -1.0, -0.5], [0.0, 0.25, 0.5]])


def test_a_drivers_objective_charges_speed_and_acceleration():
    game = speed_game()
    rng = np.random.default_rng(2)
    states, _, _ = random_arrays(game, rng)
    controls = speed_controls(game, rng)
    yaw, v = controls[..., 0], controls[..., 1]
    i = 1
    expected = (
        np.sum((states[i, :, 1] - game.lane_targets[i]) ** 2) / game.sigma_lane[i] ** 2
        + np.sum(G.wrap_angle(states[i, :, 2]) ** 2) / game.sigma_heading[i] ** 2
        + np.sum(yaw[i] ** 2) / game.sigma_control[i] ** 2
        + np.sum((v[i] - game.speed[i]) ** 2) / 0.8**2
        + np.sum((np.diff(np.r_[31.0, v[i]]) / 0.2) ** 2) / 1.5**2
        + np.sum(G.dynamics_residual(states[i, :-1], yaw[i], states[i, 1:], v[i], 0.2, game.sigma_dynamics) ** 2)
        + G.initial_residual(states[i, 0], game.initial_states[i], game.initial_std[i])
        @ G.initial_residual(states[i, 0], game.initial_states[i], game.initial_std[i])
    )
    unary = G._flat(G._unary_residuals(i, states, controls, game))
    assert unary @ unary == pytest.approx(expected, rel=1e-12)
    # the fast evaluations agree with the reference ones, and the game stays a potential game (unary terms)
    assert G.potential_value(states, controls, game) == pytest.approx(G.potential(states, controls, game), rel=1e-12)
    for j in range(game.n_players):
        assert G.player_cost_value(j, states, controls, game) == pytest.approx(
            G.player_cost(j, states, controls, game), rel=1e-12
        )


def test_the_game_validates_the_speed_channel():
    game = small_game()
    with pytest.raises(ValueError, match="longitudinal must be one of"):
        replace(game, longitudinal="brake")
    with pytest.raises(ValueError, match="sigma_accel must be a positive number"):
        replace(game, longitudinal="acceleration", sigma_accel=0.0)
    with pytest.raises(ValueError, match=r"initial_speed must be a number or one per player \(3,\)"):
        replace(game, longitudinal="acceleration", initial_speed=np.ones(2))
    with pytest.raises(ValueError, match="initial_speed belongs to the speed channel"):
        replace(game, initial_speed=np.ones(3))
    channel = replace(game, longitudinal="acceleration")
    np.testing.assert_array_equal(channel.initial_speed, game.speed)  # by default each driver is at its preferred speed
    assert (channel.control_dim, channel.controls_shape()) == (2, (3, game.horizon, 2))
    assert (game.control_dim, game.controls_shape()) == (1, (3, game.horizon))
    np.testing.assert_array_equal(channel.players([2, 0]).initial_speed, channel.initial_speed[[2, 0]])


def test_the_config_selects_the_speed_channel_for_both_games():
    cfg = validate_config({"scenario": "overtaking", "longitudinal": "acceleration", "sigma_accel": 2.0})
    sc = make_scenario(cfg, 0)
    for game in (sc.true_game, sc.nominal_game):
        assert game.longitudinal == "acceleration" and game.sigma_accel == 2.0 and game.sigma_speed == 1.0
        np.testing.assert_array_equal(game.initial_speed, game.speed)
    default = make_scenario(validate_config({"scenario": "overtaking"}), 0)
    assert default.true_game.longitudinal == "constant" and default.true_game.initial_speed is None


@pytest.mark.parametrize(
    ("key", "value", "message"),
    [
        ("longitudinal", "braking", "longitudinal"),
        ("sigma_speed", 0.0, "sigma_speed"),
        ("sigma_accel", -1.0, "sigma_accel"),
    ],
)
def test_bad_speed_channel_keys_are_config_errors(key, value, message):
    with pytest.raises(ConfigError, match=message):
        validate_config({key: value})


def test_the_parts_without_the_speed_channel_refuse_it():
    from pettingzoo.utils.env import ParallelEnv  # noqa: F401  (the PettingZoo front end is installed)

    from gtpslam_env.batch import WorldBatch
    from gtpslam_env.envs import HighwayParallelEnv
    from gtpslam_env.problem import Problem

    cfg = validate_config({"scenario": "merge", "longitudinal": "acceleration"})
    with pytest.raises(ConfigError, match="not supported by the PettingZoo env"):
        HighwayParallelEnv(cfg)
    with pytest.raises(ConfigError, match="not supported by the batched worlds"):
        WorldBatch(cfg, 2, None)
    game = make_scenario(cfg, 0).nominal_game
    with pytest.raises(ConfigError, match="the estimators do not model it yet"):
        Problem(game, G.Measurements(), 0, np.zeros(0, dtype=str), 0, np.zeros(0, dtype=int), np.zeros(game.n_players))


def test_the_stage_costs_charge_the_speed_tracking_and_the_acceleration():
    """The speed channel's stage cost is the constant game's on the yaw rates plus ``((v − v_pref)/σ_s)²`` and
    ``((v − v_before)/(dt σ_a))²``."""
    game = speed_game()
    rng = np.random.default_rng(3)
    states = game.initial_states + rng.normal(size=(3, 3)) * [1.0, 0.5, 0.02]
    u = np.stack([rng.normal(size=3) * 0.1, game.speed + rng.normal(size=3)], axis=1)
    before = game.initial_speed + 0.5
    constant = replace(game, longitudinal="constant", initial_speed=None)
    base = G.stage_costs(states, u[:, 0], 3, constant)
    expected = base + ((u[:, 1] - game.speed) / game.sigma_speed) ** 2
    expected += ((u[:, 1] - before) / (game.dt * game.sigma_accel)) ** 2
    np.testing.assert_allclose(G.stage_costs(states, u, 3, game, speeds_before=before), expected, rtol=1e-12)
    at_one = base + ((u[:, 1] - game.speed) / game.sigma_speed) ** 2
    at_one += ((u[:, 1] - game.initial_speed) / (game.dt * game.sigma_accel)) ** 2
    np.testing.assert_allclose(
        G.stage_costs(states, u, 1, game, speeds_before=before) - G.stage_costs(states, u[:, 0], 1, constant) + base,
        at_one,
        rtol=1e-12,
    )  # at k = 1 the speed before is the initial speed
