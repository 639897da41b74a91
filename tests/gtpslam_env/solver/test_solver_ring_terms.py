"""The game on a curved road (road frames): native factors equal the game's residuals, custom
terms' Jacobians match numerical derivatives, the graph is the objective, and the LQ
approximation's gradients are the stage costs' (every term in its frame)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtpslam_env import game as G
from gtpslam_env.solver import factors
from gtpslam_env.solver.factors import ProximityTerm, RoadTerm, build_problem
from gtpslam_env.solver.lq import lq_approximation
from gtpslam_env.solver.variables import control_key, state_key
from tests.helpers import analytic_jacobians, curved_game, numerical_jacobians, random_arrays


@pytest.mark.parametrize("seed", range(4))
def test_native_factors_in_road_frames_equal_the_game_residuals(seed):
    game = curved_game(seed)
    rng = np.random.default_rng(seed)
    for k in range(game.horizon):
        x = np.array([rng.normal() * 50, rng.normal() * 5, rng.uniform(-3, 3)])
        v = gtsam.Values()
        v.insert(state_key(1, k), gtsam.Pose2(*x))
        frame = game.road_frames[1, k]
        g = gtsam.NonlinearFactorGraph()
        factors.add_lane_tracking(g, 1, game, [k])
        expected = G.lane_residual(x, game.lane_targets[1, k], game.sigma_lane[1], frame)
        assert 2 * g.error(v) == pytest.approx(float(expected @ expected), rel=1e-10, abs=1e-12)
        g = gtsam.NonlinearFactorGraph()
        factors.add_heading(g, 1, game, [k])
        np.testing.assert_allclose(g.at(0).whitenedError(v), G.heading_residual(x, game.sigma_heading[1], frame))
        u = rng.normal()
        vu = gtsam.Values()
        vu.insert(control_key(1, k), np.array([u]))
        g = gtsam.NonlinearFactorGraph()
        factors.add_control_effort(g, 1, game, [k])
        expected = G.control_residual(u, game.sigma_control[1], game.control_ref[1, k])
        np.testing.assert_allclose(g.at(0).whitenedError(vu), expected, rtol=1e-12)


def _problems(seed):
    rng = np.random.default_rng(seed)
    game = curved_game(seed)
    states, controls, _ = random_arrays(game, rng)
    states[..., 1] = rng.uniform(-2.0, 10.0, states.shape[:2])  # some beyond each road limit
    moved = (states + rng.normal(size=states.shape) * [0.5, 0.5, 0.05], controls + 0.1, None)
    return game, [(build_problem(game, objective, states, controls), moved) for objective in (0, 1, None)], rng


@pytest.mark.parametrize("seed", range(2))
def test_curved_custom_terms_match_numerical_derivatives(seed):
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


def test_the_curved_graph_is_the_objective():
    game, problems, rng = _problems(3)
    for problem, moved in problems:
        s, u, _ = moved
        offsets = []
        for _ in range(2):
            trial = (s + rng.normal(size=s.shape) * 0.3, u + rng.normal(size=u.shape) * 0.1, None)
            v = problem.layout.to_values(*trial)
            offsets.append(problem.cost(*problem.arrays(v)) - 2.0 * problem.graph.error(v))
        assert offsets[0] == pytest.approx(offsets[1], rel=1e-9, abs=1e-7)
    # primed (vectorised) and unprimed (per-factor) evaluations agree, the frames included
    problem, (s, u, _) = problems[-1]
    v = problem.layout.to_values(s, u, None)
    unprimed = problem.graph.error(v)
    problem.prime(*problem.arrays(v))
    assert problem.graph.error(v) == pytest.approx(unprimed, rel=1e-12)
    problem.unprime()


def test_the_ellipse_turns_with_the_road():
    """Two cars 8 m apart along a road heading 90°: inside the 10 m × 4 m ellipse only if it turns."""
    a, b = np.array([[0.0, 8.0, np.pi / 2]]), np.array([[0.0, 0.0, np.pi / 2]])
    frames = np.array([[0.0, 0.0, np.pi / 2]])
    assert G.proximity_residual(a, b, 10.0, 4.0, 1.0)[0, 0] == 0.0
    angle = G.pair_angle(frames, frames)
    assert G.proximity_residual(a, b, 10.0, 4.0, 1.0, angle)[0, 0] == pytest.approx(0.2)
    # the mean heading of two frames across the ±π seam is the seam, not 0
    assert abs(G.pair_angle(np.array([0, 0, np.pi - 0.1]), np.array([0, 0, -np.pi + 0.1]))) == pytest.approx(np.pi)


def test_lq_gradients_are_the_stage_costs_in_road_frames():
    game, _, rng = _problems(1)
    states, controls, _ = random_arrays(game, rng)
    states[:, :, :2] = game.road_frames[:, :, :2] + rng.normal(size=states.shape[:2] + (2,)) * 3.0
    lq = lq_approximation(game, states, controls)
    n = game.n_players
    for k in (1, 3, game.horizon):

        def half_cost(flat, k=k):
            s = flat.reshape(n, 3)
            return 0.5 * G.stage_costs_at(
                s, controls[:, k - 1], game.lane_targets[:, k], game.sigma_lane, game.sigma_heading,
                game.sigma_control, game.sigma_interaction, road=G.stage_road(game, k),
                proximity=G.stage_proximity(game), **G.stage_frames(game, k),
            )  # fmt: skip

        x0 = states[:, k].reshape(-1)
        grad = np.zeros((n, 3 * n))
        for c in range(3 * n):
            e = np.zeros(3 * n)
            e[c] = 1e-6
            grad[:, c] = (half_cost(x0 + e) - half_cost(x0 - e)) / 2e-6
        np.testing.assert_allclose(lq.q[:, k], grad, rtol=1e-5, atol=1e-6)
    r_expected = (controls - game.control_ref) / game.sigma_control[:, None] ** 2
    np.testing.assert_allclose(lq.r, r_expected, rtol=1e-6)
