"""Factors: native factors equal the game's residuals, Jacobians match numerical derivatives,
primed and unprimed evaluation agree, and each graph's error is the game's objective."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtpslam_env import game as G
from gtpslam_env import sensors
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns
from gtpslam_env.solver import factors
from gtpslam_env.solver.factors import build_problem
from gtpslam_env.solver.variables import (
    STRIDE,
    Layout,
    control_key,
    landmark_key,
    position_key,
    state_key,
    to_pose_tangent,
)
from tests.helpers import analytic_jacobians, numerical_jacobians, random_arrays, random_measurements, small_game


def _values_of(*entries):
    v = gtsam.Values()
    for key, x in entries:
        if isinstance(x, gtsam.Pose2):
            v.insert(key, x)
        else:
            v.insert(key, np.asarray(x, dtype=float))
    return v


def _pose(x):
    return gtsam.Pose2(float(x[0]), float(x[1]), float(x[2]))


@pytest.mark.parametrize(("player", "step"), [(0, 0), (1, 7), (3, 166), (15, (1 << 24) - 1)])
def test_keys_are_gtsam_symbols(player, step):
    # the keys are computed by arithmetic; they must stay GTSAM's symbols (what Symbol() reads back)
    j = player * STRIDE + step
    for key_of, c in ((state_key, "x"), (control_key, "u"), (position_key, "p")):
        key = key_of(player, step)
        assert key == gtsam.symbol(c, j)
        assert gtsam.Symbol(key).chr() == ord(c) and gtsam.Symbol(key).index() == j
    assert landmark_key(step) == gtsam.symbol("l", step)


# --- native factors equal the game's residuals -----------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_native_factor_errors_equal_game_residuals(seed):
    rng = np.random.default_rng(seed)
    game = small_game(seed=seed)
    x = np.array([rng.normal() * 50, rng.normal() * 5, rng.uniform(-3, 3)])
    key = state_key(1, 0)
    v = _values_of((key, _pose(x)))

    # lane tracking: PoseTranslationPrior2D, precision 0 on x
    g = gtsam.NonlinearFactorGraph()
    factors.add_lane_tracking(g, 1, game, [0])
    expected = G.lane_residual(x, game.lane_targets[1, 0], game.sigma_lane[1])
    assert g.at(0).whitenedError(v)[1] == pytest.approx(expected[0], rel=1e-12)
    assert 2 * g.error(v) == pytest.approx(float(expected @ expected), rel=1e-12)

    # heading: PoseRotationPrior2D
    g = gtsam.NonlinearFactorGraph()
    factors.add_heading(g, 1, game, [0])
    expected = G.heading_residual(x, game.sigma_heading[1])
    np.testing.assert_allclose(g.at(0).whitenedError(v), expected, rtol=1e-12)

    # initial prior: translation + rotation priors
    g = gtsam.NonlinearFactorGraph()
    factors.add_initial_prior(g, 1, game)
    expected = G.initial_residual(x, game.initial_states[1], game.initial_std[1])
    got = np.concatenate([g.at(0).whitenedError(v), g.at(1).whitenedError(v)])
    np.testing.assert_allclose(got, expected, rtol=1e-10)

    # control effort: PriorFactorVector
    u = rng.normal()
    g = gtsam.NonlinearFactorGraph()
    factors.add_control_effort(g, 1, game)
    vu = _values_of((gtsam.symbol("u", 1 * (1 << 24) + 0), [u]))
    expected = G.control_residual(u, game.sigma_control[1])
    np.testing.assert_allclose(g.at(0).whitenedError(vu), expected, rtol=1e-12)

    # landmark return: BearingRangeFactor2D, error order [bearing, range]
    lm = x[:2] + rng.normal(size=2) * 30
    z = sensors.range_bearing(x, lm) + rng.normal(size=2) * [0.5, 0.3]
    std = rng.uniform(0.05, 0.5, 2)
    returns = LandmarkReturns(np.array([0]), np.array([1]), np.array([3]), z[None], std[None])
    g = gtsam.NonlinearFactorGraph()
    factors.add_landmark_returns(g, returns)
    v2 = _values_of((key, _pose(x)), (landmark_key(3), lm))
    expected = G.landmark_residual(x, lm, z, std)
    np.testing.assert_allclose(g.at(0).whitenedError(v2)[::-1], expected, rtol=1e-9, atol=1e-12)

    # inter-vehicle return of a fixed target: KnownLandmarkFactorPose2
    states = np.zeros((3, game.horizon + 1, 3))
    states[2, 0] = x + rng.normal(size=3) * 20
    zr = sensors.relative_position(x, states[2, 0]) + rng.normal(size=2)
    rel = RelativeReturns(np.array([0]), np.array([1]), np.array([2]), zr[None], std[None])
    g = gtsam.NonlinearFactorGraph()
    factors.add_relative_returns_fixed_target(g, rel, states)
    expected = G.relative_residual(x, states[2, 0], zr, std)
    np.testing.assert_allclose(g.at(0).whitenedError(v), expected, rtol=1e-9, atol=1e-12)


def test_to_pose_tangent_matches_retraction():
    rng = np.random.default_rng(3)
    x = np.array([3.0, -2.0, 0.7])
    j_world = rng.normal(size=(2, 3))
    delta = rng.normal(size=3) * 1e-6
    moved = _pose(x).retract(delta)
    dx = np.array([moved.x(), moved.y(), moved.theta()]) - x
    np.testing.assert_allclose(j_world @ dx, to_pose_tangent(j_world, x[2]) @ delta, rtol=1e-5)


# --- Jacobians of every factor of every problem -----------------------------------------


def _problems(seed):
    rng = np.random.default_rng(seed)
    game = small_game(seed=seed)
    states, controls, landmarks = random_arrays(game, rng)
    obs = random_measurements(game, states, landmarks, rng)
    # the variables are evaluated away from the base (constants) to catch mix-ups
    moved = (states + rng.normal(size=states.shape) * [0.5, 0.5, 0.05], controls + 0.1, landmarks + 0.5)
    out = []
    for objective in (0, 1, 2, None):
        problem = build_problem(game, objective, states, controls, landmarks, obs)
        out.append((problem, problem.layout.to_values(*moved)))
    return out


@pytest.mark.parametrize("seed", range(2))
@pytest.mark.slow
def test_every_factor_jacobian_matches_numerical_derivative(seed):
    checked_custom = 0
    for problem, values in _problems(seed):
        for m in range(problem.graph.size()):
            factor = problem.graph.at(m)
            checked_custom += isinstance(factor, gtsam.CustomFactor)
            for a, n in zip(analytic_jacobians(factor, values), numerical_jacobians(factor, values), strict=True):
                np.testing.assert_allclose(a, n, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(n).max()))
    assert checked_custom > 50


@pytest.mark.parametrize("seed", range(2))
def test_primed_linearisation_equals_unprimed(seed):
    for problem, values in _problems(seed):
        plain = problem.graph.linearize(values).jacobian()
        problem.prime(*problem.arrays(values))
        primed = problem.graph.linearize(values).jacobian()
        problem.unprime()
        np.testing.assert_allclose(primed[0], plain[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(primed[1], plain[1], rtol=1e-12, atol=1e-12)


def _linearized(problem, values, primed):
    if primed:
        problem.prime(*problem.arrays(values))
    try:
        return problem.graph.linearize(values).jacobian()
    finally:
        problem.unprime()


@pytest.mark.parametrize("seed", range(2))
def test_rebased_problem_linearises_bit_for_bit_as_a_fresh_build(seed):
    """IBR's reuse of a best-response graph (LeastSquaresProblem.rebase): after every other player
    moved, the rebased problem's linearisation (primed, as the Python LM runs it, and unprimed, as
    GTSAM's optimizer does), arrays and cost equal those of a problem built at the new arrays."""
    rng = np.random.default_rng(seed)
    game = small_game(seed=seed)
    states, controls, landmarks = random_arrays(game, rng)
    obs = random_measurements(game, states, landmarks, rng)
    later = (states + rng.normal(size=states.shape) * [0.5, 0.5, 0.05], controls + 0.1, landmarks + 0.5)
    at = (later[0] + rng.normal(size=states.shape) * [0.2, 0.2, 0.02], later[1] - 0.05, later[2] - 0.3)
    rebased = refused = 0
    for measurements, lms in ((None, None), (obs, landmarks)):
        for objective in (0, 1, 2, None):
            problem = build_problem(game, objective, states, controls, lms, measurements)
            new_lms = None if lms is None else later[2]
            if not problem.rebasable:  # the observer's returns of targets held fixed live in native factors
                with pytest.raises(ValueError, match="native factors"):
                    problem.rebase(later[0], later[1], new_lms)
                refused += 1
                continue
            graph = problem.graph
            problem.rebase(later[0], later[1], new_lms)
            assert problem.graph is graph
            fresh = build_problem(game, objective, later[0], later[1], new_lms, measurements)
            values = fresh.layout.to_values(at[0], at[1], None if lms is None else at[2])
            for primed in (True, False):
                a, b = _linearized(problem, values, primed), _linearized(fresh, values, primed)
                np.testing.assert_array_equal(a[0], b[0])
                np.testing.assert_array_equal(a[1], b[1])
            for x, y in zip(problem.arrays(values), fresh.arrays(values), strict=True):
                np.testing.assert_array_equal(x, y)
            assert problem.cost(*problem.arrays(values)) == fresh.cost(*fresh.arrays(values))
            rebased += 1
    assert rebased == 7 and refused == 1  # only the observer's best response with measurements is refused


def test_rebase_rejects_arrays_of_another_shape():
    rng = np.random.default_rng(0)
    game = small_game()
    states, controls, landmarks = random_arrays(game, rng)
    problem = build_problem(game, 1, states, controls)
    with pytest.raises(ValueError, match="states"):
        problem.rebase(states[:, :-1], controls, None)
    with pytest.raises(ValueError, match="landmarks"):
        problem.rebase(states, controls, landmarks)
    assembled = factors.LeastSquaresProblem(problem.graph, problem.layout, problem.terms, problem.base, problem.cost)
    with pytest.raises(ValueError, match="build it anew"):
        assembled.rebase(states, controls, None)  # not known to hold its constants in custom terms only


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.slow
def test_graph_error_is_the_objective_up_to_constant_terms(seed):
    rng = np.random.default_rng(seed)
    for problem, _ in _problems(seed):
        offsets = []
        for _ in range(2):
            s, u, lms = problem.base
            trial = (s + rng.normal(size=s.shape) * 0.3, u + rng.normal(size=u.shape) * 0.1, lms + 0.2)
            v = problem.layout.to_values(*trial)
            offsets.append(problem.cost(*problem.arrays(v)) - 2.0 * problem.graph.error(v))
        # the offset is the sum of the terms that involve no variable: it must not change
        assert offsets[0] == pytest.approx(offsets[1], rel=1e-9, abs=1e-7)


def test_potential_graph_error_equals_potential_without_constants():
    game = small_game(free_initial=(True, True, True), seed=4)
    rng = np.random.default_rng(4)
    states, controls, landmarks = random_arrays(game, rng)
    obs = random_measurements(game, states, landmarks, rng)
    problem = build_problem(game, None, states, controls, landmarks, obs)
    values = problem.initial_values()
    expected = G.potential(states, controls, game, landmarks=landmarks, measurements=obs)
    assert 2.0 * problem.graph.error(values) == pytest.approx(expected, rel=1e-12)


def test_values_round_trip():
    game = small_game(seed=5)
    rng = np.random.default_rng(5)
    states, controls, landmarks = random_arrays(game, rng)
    layout = Layout(players=(0, 2), free_initial=(False, True, True), horizon=game.horizon, landmarks=(1, 3))
    values = layout.to_values(states, controls, landmarks)
    other = (np.zeros_like(states), np.zeros_like(controls), np.zeros_like(landmarks))
    s, u, lms = layout.from_values(values, *other)
    np.testing.assert_allclose(s[0, 1:], states[0, 1:])
    np.testing.assert_allclose(s[2], states[2])
    assert np.all(s[0, 0] == 0) and np.all(s[1] == 0)
    np.testing.assert_allclose(u[[0, 2]], controls[[0, 2]])
    np.testing.assert_allclose(lms[[1, 3]], landmarks[[1, 3]])
    assert np.all(lms[[0, 2]] == 0)
