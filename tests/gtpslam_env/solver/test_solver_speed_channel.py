"""The Nash solve of the driving game with the speed channel: its factors are the game's terms, and
the equilibrium it finds is one (a driver that can brake does, where a constant-speed one collides)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtpslam_env import dynamics
from gtpslam_env import game as G
from gtpslam_env.interaction import smallest_gap
from gtpslam_env.solver.factors import build_problem
from gtpslam_env.solver.ibr import dead_reckoning, initial_arrays, solve_ibr, solve_potential
from gtpslam_env.solver.nash import nash_gap, solve_nash
from gtpslam_env.solver.variables import Layout
from tests.helpers import (
    FOLLOW_HORIZON,
    analytic_jacobians,
    follow_game,
    numerical_jacobians,
    random_arrays,
    random_measurements,
    speed_controls,
    speed_game,
)


def _problems(seed: int):
    rng = np.random.default_rng(seed)
    game = speed_game(seed=seed)
    states, _, landmarks = random_arrays(game, rng)
    controls = speed_controls(game, rng)
    obs = random_measurements(game, states, landmarks, rng)
    moved = (states + rng.normal(size=states.shape) * [0.5, 0.5, 0.05], controls + [0.1, 0.7], landmarks + 0.5)
    return [
        (build_problem(game, objective, states, controls, landmarks, obs), moved, game, obs)
        for objective in (0, 2, None)
    ]


@pytest.mark.parametrize("seed", range(2))
def test_every_speed_channel_factor_jacobian_matches_numerical_derivative(seed):
    accelerations = 0
    for problem, moved, _, _ in _problems(seed):
        values = problem.layout.to_values(*moved)
        for m in range(problem.graph.size()):
            factor = problem.graph.at(m)
            keys = list(factor.keys())
            accelerations += isinstance(factor, gtsam.CustomFactor) and all(
                gtsam.Symbol(k).chr() == ord("u") for k in keys
            )
            for a, n in zip(analytic_jacobians(factor, values), numerical_jacobians(factor, values), strict=True):
                np.testing.assert_allclose(a, n, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(n).max()))
    assert accelerations >= 3 * speed_game().horizon  # the acceleration factors were among them


@pytest.mark.parametrize("seed", range(2))
def test_speed_channel_primed_linearisation_equals_unprimed(seed):
    for problem, moved, _, _ in _problems(seed):
        values = problem.layout.to_values(*moved)
        plain = problem.graph.linearize(values).jacobian()
        problem.prime(*problem.arrays(values))
        primed = problem.graph.linearize(values).jacobian()
        problem.unprime()
        np.testing.assert_allclose(primed[0], plain[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(primed[1], plain[1], rtol=1e-12, atol=1e-12)


def test_the_speed_channel_graph_error_is_the_potential():
    rng = np.random.default_rng(4)
    game = speed_game(seed=4, initial_std=np.tile([1.0, 0.2, 0.01], (3, 1)))
    states, _, landmarks = random_arrays(game, rng)
    controls = speed_controls(game, rng)
    obs = random_measurements(game, states, landmarks, rng)
    problem = build_problem(game, None, states, controls, landmarks, obs)
    expected = G.potential(states, controls, game, landmarks=landmarks, measurements=obs)
    assert 2.0 * problem.graph.error(problem.initial_values()) == pytest.approx(expected, rel=1e-12)


def test_speed_channel_values_round_trip():
    rng = np.random.default_rng(5)
    game = speed_game(seed=5)
    states, _, _ = random_arrays(game, rng)
    controls = speed_controls(game, rng)
    layout = Layout(players=(0, 2), free_initial=(False, True, True), horizon=game.horizon, control_dim=2)
    s, u, _ = layout.from_values(
        layout.to_values(states, controls, None), np.zeros_like(states), np.zeros_like(controls), None
    )
    np.testing.assert_array_equal(u[[0, 2]], controls[[0, 2]])
    assert np.all(u[1] == 0) and np.all(s[1] == 0)
    np.testing.assert_allclose(s[2], states[2], rtol=0, atol=1e-15)


def test_the_speed_channel_starts_at_the_current_speeds():
    game = speed_game()
    states, controls = dead_reckoning(game)
    assert controls.shape == (3, game.horizon, 2)
    np.testing.assert_array_equal(controls[..., 1], np.broadcast_to(game.initial_speed[:, None], (3, game.horizon)))
    np.testing.assert_array_equal(
        states, dynamics.rollout(game.initial_states, controls[..., 0], game.initial_speed, game.dt)
    )
    with pytest.raises(ValueError, match=r"expected \(3, 7, 3\) / \(3, 6, 2\) \(longitudinal='acceleration'\)"):
        initial_arrays(game, (states, controls[..., 0]))


def _braking_start(game: G.Game) -> tuple[np.ndarray, np.ndarray]:
    """Both drivers at the speed of the one ahead (a start without the one behind driving through it)."""
    controls = np.zeros((2, FOLLOW_HORIZON, 2))
    controls[..., 1] = game.speed[1]
    return dynamics.rollout_controls(game.initial_states, controls, None, game.dt, game.longitudinal), controls


def test_a_driver_that_can_brake_follows_where_one_at_constant_speed_collides():
    finish = np.full(2, FOLLOW_HORIZON)
    constant = follow_game("constant")
    held = solve_ibr(constant, initial=solve_potential(constant))
    assert held.converged and nash_gap(held, constant).passed
    assert smallest_gap(held.states, finish) < 5.0  # closer than a car length: the cars touch

    game = follow_game()
    solution = solve_ibr(game, initial=solve_potential(game, initial=_braking_start(game)))
    assert solution.converged
    gap = nash_gap(solution, game)
    assert gap.passed, gap.gaps
    assert smallest_gap(solution.states, finish) > 8.0
    behind, ahead = solution.controls[0, :, 1], solution.controls[1, :, 1]
    assert behind.max() < game.speed[0] - 0.3 and behind.min() < 28.5  # the one behind brakes
    assert ahead.max() > game.speed[1] + 1.0  # and the one ahead gives way by speeding up
    assert np.max(np.abs(np.diff(behind) / game.dt)) < 4.0  # within comfortable braking


def test_a_nash_gap_keeps_each_players_best_deviation():
    game = speed_game(seed=3)
    candidate = solve_potential(game)
    gap = nash_gap(candidate, game, perturbation=30.0, seed=1)
    for i in range(game.n_players):
        states, controls = candidate.states.copy(), candidate.controls.copy()
        states[i], controls[i] = gap.deviation_states[i], gap.deviation_controls[i]
        assert G.player_cost_value(i, states, controls, game) == pytest.approx(gap.deviation_costs[i], rel=1e-9)


def test_solve_nash_returns_a_checked_equilibrium():
    game = follow_game()
    result = solve_nash(game, initial=_braking_start(game))
    assert result.gap.passed and result.restarts == ()
    assert result.potentials == (result.solution.potentials[-1],)
    with pytest.raises(ValueError, match="max_restarts must be >= 0"):
        solve_nash(game, max_restarts=-1)
