"""The traffic extensions of the game (proximity and road terms): GTSAM factors equal the game's
residuals, their Jacobians match numerical derivatives, and the LQ approximation includes them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gtpslam_env import game as G
from gtpslam_env.solver.factors import ProximityTerm, RoadTerm, build_problem
from gtpslam_env.solver.lq import lq_approximation
from tests.helpers import analytic_jacobians, numerical_jacobians, random_arrays, small_game


def traffic_game(seed: int) -> G.Game:
    game = small_game(seed=seed)
    n, k1 = game.lane_targets.shape
    return replace(
        game,
        speed=np.array([30.0, 27.0, 33.0]),
        proximity_length=14.0,  # wide enough that the random pairs (10 m apart) are inside
        proximity_width=6.0,
        sigma_proximity=0.2,
        road_low=np.full((n, k1), 1.0),
        road_high=np.full((n, k1), 7.0),
        sigma_road=0.5,
    )


def _problems(seed):
    rng = np.random.default_rng(seed)
    game = traffic_game(seed)
    states, controls, _ = random_arrays(game, rng)
    states[..., 1] = rng.uniform(-2.0, 10.0, states.shape[:2])  # some beyond each road limit
    moved = (states + rng.normal(size=states.shape) * [0.5, 0.5, 0.05], controls + 0.1, None)
    return game, [(build_problem(game, objective, states, controls), moved) for objective in (0, 1, None)], rng


@pytest.mark.parametrize("seed", range(2))
def test_traffic_term_jacobians_match_numerical_derivatives(seed):
    game, problems, _ = _problems(seed)
    seen = {ProximityTerm: 0, RoadTerm: 0}
    for problem, moved in problems:
        values = problem.layout.to_values(*moved)
        for term in problem.terms:
            if type(term) not in seen:
                continue
            for factor in term.factors:
                seen[type(term)] += 1
                for a, n in zip(analytic_jacobians(factor, values), numerical_jacobians(factor, values), strict=True):
                    np.testing.assert_allclose(a, n, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(n).max()))
    assert seen[ProximityTerm] > 5 and seen[RoadTerm] > 5


def test_traffic_terms_are_active_and_the_graph_is_the_objective():
    game, problems, rng = _problems(3)
    problem, moved = problems[-1]  # the potential
    s, u, _ = moved
    prox = G.proximity_residual(s[0], s[1], game.proximity_length, game.proximity_width, game.sigma_proximity)
    road = G.road_residual(s, game.road_low, game.road_high, game.sigma_road)
    assert np.count_nonzero(prox) > 0 and np.count_nonzero(road) > 0  # the checks below see both terms
    offsets = []
    for _ in range(2):
        trial = (s + rng.normal(size=s.shape) * 0.3, u + rng.normal(size=u.shape) * 0.1, None)
        v = problem.layout.to_values(*trial)
        offsets.append(problem.cost(*problem.arrays(v)) - 2.0 * problem.graph.error(v))
    assert offsets[0] == pytest.approx(offsets[1], rel=1e-9, abs=1e-7)


def test_traffic_terms_off_leave_the_papers_game():
    game = small_game(seed=0)
    assert not game.proximity and not game.road
    rng = np.random.default_rng(0)
    states, controls, _ = random_arrays(game, rng)
    assert not any(isinstance(t, (ProximityTerm, RoadTerm)) for t in build_problem(game, None, states, controls).terms)
    on = traffic_game(0)
    assert not on.without_interactions().proximity  # "no interactions" drops proximity too
    assert on.without_interactions().road  # the road is each driver's own term


def test_lq_approximation_includes_the_traffic_terms():
    game = traffic_game(1)
    rng = np.random.default_rng(1)
    states, controls, _ = random_arrays(game, rng)
    states[..., 1] = rng.uniform(-2.0, 10.0, states.shape[:2])
    plain = replace(game, proximity_length=0.0, road_low=None, road_high=None)
    with_terms, without = lq_approximation(game, states, controls), lq_approximation(plain, states, controls)
    assert not np.allclose(with_terms.Q, without.Q)
    # the road term is player i's own: it adds to the y-y block of its own state only
    extra = with_terms.Q - without.Q
    jr = G.road_residual_jacobian(states, game.road_low, game.road_high, game.sigma_road)
    proximity_free = replace(game, proximity_length=0.0)
    road_only = lq_approximation(proximity_free, states, controls).Q - without.Q
    np.testing.assert_allclose(road_only[0, :, 1, 1], jr[0, :, 0, 1] ** 2, rtol=1e-12)
    assert np.abs(extra).max() > 0


def test_window_and_players_slice_the_road_limits():
    game = traffic_game(0)
    sub = game.window(2, 4)
    assert sub.horizon == 2 and sub.road_low.shape == (3, 3)
    np.testing.assert_array_equal(sub.road_high, game.road_high[:, 2:5])
    two = game.players(np.array([0, 2]))
    np.testing.assert_array_equal(two.speed, [30.0, 33.0])
    assert two.road_low.shape == (2, game.horizon + 1)
