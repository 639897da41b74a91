"""The unilateral-deviation check: passes at equilibria, fails elsewhere."""

from __future__ import annotations

import numpy as np
import pytest

from gtpslam_env.solver import NASH_TOLERANCE, best_response, dead_reckoning, nash_gap, solve_ibr


@pytest.mark.slow
def test_ibr_equilibrium_passes_the_nash_check(ibr_solution, scenario):
    gap = nash_gap(ibr_solution, scenario.true_game)
    assert gap.passed and gap.max_gap < NASH_TOLERANCE
    assert gap.gaps.shape == (4,)
    np.testing.assert_allclose(gap.costs, ibr_solution.costs, rtol=1e-12)


@pytest.mark.slow
def test_joint_potential_minimiser_passes_the_nash_check(potential_solution, scenario):
    assert nash_gap(potential_solution, scenario.true_game).passed


@pytest.mark.parametrize("order", [(0, 1, 2, 3), (3, 2, 1, 0)])
@pytest.mark.slow
def test_other_player_orders_reach_equilibria(order, scenario, ibr_solution):
    sol = solve_ibr(scenario.true_game, order=order)
    assert sol.converged
    assert nash_gap(sol, scenario.true_game, starts=("solution",)).passed
    assert np.abs(sol.states[..., :2] - ibr_solution.states[..., :2]).max() < 5e-3


@pytest.mark.slow
def test_check_fails_when_each_player_ignores_the_others(scenario):
    game = scenario.true_game
    alone = solve_ibr(game.without_interactions())
    gap = nash_gap(alone, game, starts=("solution",))
    assert not gap.passed
    assert gap.max_gap > 3 * NASH_TOLERANCE


@pytest.mark.slow
def test_check_fails_after_only_the_first_best_response(scenario):
    game = scenario.true_game
    states, controls = dead_reckoning(game)
    br = best_response(1, game, states, controls)
    gap = nash_gap((br.states, br.controls), game, starts=("solution",))
    assert not gap.passed
    assert gap.gaps[1] < NASH_TOLERANCE  # the player that just responded cannot gain
    assert gap.gaps[[0, 2, 3]].min() > 0.1


@pytest.mark.slow
def test_check_fails_one_round_short_of_convergence(scenario):
    game = scenario.true_game
    gap = nash_gap(solve_ibr(game, max_rounds=1), game, starts=("solution",))
    assert not gap.passed


@pytest.mark.slow
def test_perturbed_starts_find_no_better_deviation(ibr_solution, scenario):
    gap = nash_gap(ibr_solution, scenario.true_game, starts=("perturbed", "dead_reckoning"), seed=3)
    assert gap.passed
    with pytest.raises(ValueError, match="unknown start"):
        nash_gap(ibr_solution, scenario.true_game, starts=("nowhere",))
