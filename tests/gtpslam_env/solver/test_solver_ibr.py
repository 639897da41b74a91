"""IBR and the joint potential LM on the default scenario: convergence, the potential,
plausible equilibria, agreement between the methods, and the public API's inputs."""

from __future__ import annotations

import numpy as np
import pytest

from gtpslam_env import dynamics
from gtpslam_env import game as G
from gtpslam_env.config import validate_config
from gtpslam_env.scenario import make_scenario
from gtpslam_env.solver import (
    DEFAULT_ORDER,
    GameSolution,
    LMOptions,
    best_response,
    dead_reckoning,
    solve_ibr,
    solve_potential,
    trajectory_change,
)
from gtpslam_env.solver.ibr import BestResponseProblems


def _min_distance(states):
    d = np.hypot(states[:, None, :, 0] - states[None, :, :, 0], states[:, None, :, 1] - states[None, :, :, 1])
    n = states.shape[0]
    d[np.arange(n), np.arange(n)] = np.inf
    return float(d.min())


@pytest.mark.slow
def test_ibr_converges_within_the_round_limit(ibr_solution, scenario):
    sol = ibr_solution
    assert isinstance(sol, GameSolution) and sol.method == "ibr"
    assert sol.converged and sol.rounds <= 10 and sol.max_change < 1e-3
    n, k = scenario.true_game.n_players, scenario.true_game.horizon
    assert sol.states.shape == (n, k + 1, 3) and sol.controls.shape == (n, k) and sol.landmarks is None
    assert len(sol.potentials) == sol.rounds + 1
    assert sol.iterations == sum(h.iterations for h in sol.history)
    assert [h.player for h in sol.history[:4]] == list(DEFAULT_ORDER)
    assert sol.wall_time > 0


@pytest.mark.slow
def test_potential_never_increases_and_moves_exactly_with_each_best_response(ibr_solution, scenario):
    game = scenario.true_game
    pots = np.array(ibr_solution.potentials)
    assert np.all(np.diff(pots) <= 0.0)
    previous = pots[0]
    for h in ibr_solution.history:
        assert h.cost_after <= h.cost_before
        # p − L^i involves no variable of player i, so both change by the same amount
        assert h.potential_after - previous == pytest.approx(h.cost_after - h.cost_before, rel=1e-7, abs=1e-7)
        previous = h.potential_after
    final = G.potential(ibr_solution.states, ibr_solution.controls, game)
    assert final == pytest.approx(ibr_solution.potential, rel=1e-12)


@pytest.mark.slow
def test_best_response_changes_only_its_player():
    game = make_scenario(validate_config(), seed=0).true_game
    states, controls = dead_reckoning(game)
    br = best_response(2, game, states, controls)
    assert br.converged and br.cost < br.cost_before
    others = [0, 1, 3]
    np.testing.assert_array_equal(br.states[others], states[others])
    np.testing.assert_array_equal(br.controls[others], controls[others])
    np.testing.assert_array_equal(br.states[2, 0], states[2, 0])  # fixed initial state
    assert br.cost == pytest.approx(G.player_cost(2, br.states, br.controls, game), rel=1e-12)


def test_ibr_reusing_each_players_graph_equals_fresh_best_responses():
    """solve_ibr builds each player's best-response graph once and rebases it (BestResponseProblems):
    two rounds of it equal two rounds of best_response built anew each time, bit for bit, though
    between a player's responses every other player moved."""
    game = make_scenario(validate_config(), seed=0).true_game
    sol = solve_ibr(game, max_rounds=2)
    states, controls = dead_reckoning(game)
    fresh = []
    for _ in range(2):
        for i in DEFAULT_ORDER:
            br = best_response(i, game, states, controls)
            assert np.max(trajectory_change(states, br.states)[np.arange(4) != i]) == 0.0
            states, controls = br.states, br.controls
            fresh.append((i, br.cost_before, br.cost, br.iterations, br.change))
    assert [(h.player, h.cost_before, h.cost_after, h.iterations, h.change) for h in sol.history] == fresh
    assert fresh[4][4] > 0.0  # the second round moves again: its graphs were rebased to moved constants
    np.testing.assert_array_equal(sol.states, states)
    np.testing.assert_array_equal(sol.controls, controls)


def test_best_response_problems_build_each_player_once(estimation):
    game, obs = estimation["game"], estimation["measurements"]
    states, controls = dead_reckoning(game)
    lms = estimation["landmarks_guess"]
    problems = BestResponseProblems(game, obs)
    first = problems(1, states, controls, lms)
    moved = states + 0.5
    again = problems(1, moved, controls, lms)
    assert again is first and problems.builds == 1
    np.testing.assert_array_equal(again.base[0], moved)
    assert again.ordering is not None  # COLAMD once, not in every LM run
    # the observer's graph holds the others' states in native factors (its inter-vehicle returns): built each time
    assert problems(0, states, controls, lms) is not problems(0, moved, controls, lms)
    assert problems.builds == 3


@pytest.mark.slow
def test_equilibrium_is_plausible(ibr_solution, scenario):
    game, s = scenario.true_game, ibr_solution.states
    # every requested lane change happens: the final lateral position is near the target
    assert np.any(game.lane_targets[:, -1] != game.lane_targets[:, 0])
    np.testing.assert_allclose(s[:, -1, 1], game.lane_targets[:, -1], atol=1.0)
    assert np.all(np.abs(s[:, :, 2]) < 0.15)
    assert 5.0 < _min_distance(s) < 10.0


@pytest.mark.slow
def test_rollout_of_the_equilibrium_controls_reproduces_the_states(ibr_solution, potential_solution, scenario):
    game = scenario.true_game
    for sol in (ibr_solution, potential_solution):
        replay = dynamics.rollout(game.initial_states, sol.controls, game.speed, game.dt)
        assert np.abs(replay[..., :2] - sol.states[..., :2]).max() < 1e-3


@pytest.mark.slow
def test_ibr_and_joint_potential_reach_the_same_equilibrium(ibr_solution, potential_solution):
    pot = potential_solution
    assert pot.method == "potential" and pot.converged and pot.iterations > 0
    assert pot.potential <= ibr_solution.potential * (1 + 1e-8)
    assert np.abs(pot.states[..., :2] - ibr_solution.states[..., :2]).max() < 5e-3


@pytest.mark.slow
def test_ibr_from_the_joint_minimiser_certifies_it_in_one_round(potential_solution, scenario):
    sol = solve_ibr(scenario.true_game, initial=potential_solution)
    assert sol.converged and sol.rounds == 1
    assert np.abs(sol.states - potential_solution.states)[..., :2].max() < 1e-3


@pytest.mark.slow
def test_interactions_move_the_trajectories(ibr_solution, scenario):
    alone = solve_ibr(scenario.true_game.without_interactions())
    assert alone.converged
    assert np.abs(alone.states[..., :2] - ibr_solution.states[..., :2]).max() > 0.1
    # without interactions nothing keeps the vehicles apart: they get closer
    assert _min_distance(alone.states) < _min_distance(ibr_solution.states)


@pytest.mark.parametrize("seed", range(1, 21))
@pytest.mark.slow
def test_ibr_converges_on_seeded_scenarios(seed):
    game = make_scenario(validate_config(), seed=seed).true_game
    sol = solve_ibr(game, max_rounds=20)
    assert sol.converged and sol.rounds <= 10
    assert np.all(np.diff(sol.potentials) <= 0.0)
    assert _min_distance(sol.states) > 5.0


@pytest.mark.slow
def test_initial_guess_forms_and_validation(scenario, ibr_solution):
    game = scenario.true_game
    arrays = (ibr_solution.states, ibr_solution.controls)
    for initial in (arrays, {"states": arrays[0], "controls": arrays[1]}, ibr_solution):
        sol = solve_ibr(game, initial=initial, max_rounds=2)
        assert sol.converged and sol.rounds == 1
    with pytest.raises(ValueError, match="expected"):
        solve_ibr(game, initial=(arrays[0][:, :-1], arrays[1]))
    with pytest.raises(ValueError, match="permutation"):
        solve_ibr(game, order=[0, 1, 1, 2])


@pytest.mark.slow
def test_non_convergence_returns_the_best_iterate_without_raising(scenario):
    game = scenario.true_game
    sol = solve_ibr(game, max_rounds=1)
    assert not sol.converged and sol.rounds == 1
    assert sol.potential < sol.potentials[0]
    short = solve_potential(game, lm_options=LMOptions(max_iterations=1))
    assert not short.converged and short.potential < short.potentials[0]


@pytest.mark.slow
def test_ibr_stops_on_the_whole_state(ibr_solution, scenario):
    """The stopping test reads positions, headings and controls: each round's record holds
    every part's change, and a control tolerance nothing meets keeps IBR going to its limit."""
    last = [h for h in ibr_solution.history if h.round == ibr_solution.rounds]
    assert all(h.change < 1e-3 and h.heading_change < 1e-4 and h.control_change < 1e-3 for h in last)
    first = [h for h in ibr_solution.history if h.round == 1]
    assert max(h.heading_change for h in first) > 1e-3 and max(h.control_change for h in first) > 1e-3
    strict = solve_ibr(scenario.true_game, initial=ibr_solution, control_tol=1e-300, max_rounds=2)
    assert not strict.converged and strict.rounds == 2
    relaxed = solve_ibr(scenario.true_game, initial=ibr_solution, max_rounds=2)
    assert relaxed.converged and relaxed.rounds == 1
    with pytest.raises(ValueError, match="heading_tol"):
        solve_ibr(scenario.true_game, heading_tol=0.0)
