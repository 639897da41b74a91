"""Marginal covariances (gtpslam_env.solver.covariance) and the estimators' covariances option."""

from __future__ import annotations

import math

import gtsam
import numpy as np
import pytest

import agents
import estimators
from estimators.base import Covariances, Estimate, EstimatorError
from estimators.bundle_adjustment import build_bundle_adjustment
from estimators.initial import initial_guess
from gtpslam_env.solver.covariance import (
    linearize_at,
    marginal_covariances,
    pose_covariance_to_world,
    positive_definite,
)
from gtpslam_env.solver.factors import LeastSquaresProblem, build_problem
from gtpslam_env.solver.ibr import solve_potential
from gtpslam_env.solver.lm import levenberg_marquardt
from gtpslam_env.solver.variables import Layout, control_key, landmark_key, position_key, state_key
from tests.helpers import make_measurements, small_game


def single_pose_problem(graph: gtsam.NonlinearFactorGraph, pose: np.ndarray) -> LeastSquaresProblem:
    """A problem whose only variable is one Pose2 ``x_0`` of player 0 at ``pose``."""
    layout = Layout(players=(0,), free_initial=(True,), horizon=0)
    base = (np.asarray(pose, dtype=float).reshape(1, 1, 3), np.zeros((1, 0)), None)
    return LeastSquaresProblem(graph=graph, layout=layout, terms=[], base=base, cost=lambda s, u, l: 0.0)


def test_body_frame_prior_at_quarter_turn_rotates_into_the_world_frame():
    """A Pose2 at θ = π/2 with a prior whose covariance is diag(0.3², 0.1², 0.05²) in the body
    frame: the body x axis is the world y axis, so the world covariance is diag(0.1², 0.3², 0.05²)."""
    pose = np.array([2.0, -1.0, math.pi / 2])
    graph = gtsam.NonlinearFactorGraph()
    body_sigmas = np.array([0.3, 0.1, 0.05])
    model = gtsam.noiseModel.Diagonal.Sigmas(body_sigmas)
    graph.add(gtsam.PriorFactorPose2(state_key(0, 0), gtsam.Pose2(*pose), model))
    cov = marginal_covariances(single_pose_problem(graph, pose))
    assert cov.issue == ""
    np.testing.assert_allclose(cov.states[0, 0], np.diag([0.1**2, 0.3**2, 0.05**2]), atol=1e-12)


def test_world_frame_translation_prior_comes_back_unrotated():
    """A world-frame translation prior diag(0.5², 0.2²) and a heading prior 0.1 on a pose at
    θ = π/3: GTSAM's body-frame marginal is rotated, the world-frame result is the priors."""
    pose = np.array([5.0, 3.0, math.pi / 3])
    graph = gtsam.NonlinearFactorGraph()
    key = state_key(0, 0)
    model = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.5, 0.2]))
    graph.add(gtsam.PoseTranslationPrior2D(key, pose[:2].copy(), model))
    graph.add(gtsam.PoseRotationPrior2D(key, gtsam.Rot2(pose[2]), gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    cov = marginal_covariances(single_pose_problem(graph, pose))
    np.testing.assert_allclose(cov.states[0, 0], np.diag([0.25, 0.04, 0.01]), atol=1e-12)
    body = gtsam.Marginals(graph, single_pose_problem(graph, pose).initial_values()).marginalCovariance(key)
    assert not np.allclose(body, cov.states[0, 0], atol=1e-3)  # the body-frame marginal differs
    np.testing.assert_allclose(pose_covariance_to_world(body, pose[2]), cov.states[0, 0], atol=1e-12)


@pytest.mark.slow
def test_marginals_equal_the_blocks_of_the_dense_inverse():
    """On a small estimation game (3 players, 6 steps, landmarks), every block read from the
    Bayes tree equals the block of the dense inverse of JᵀJ, rotated into the world frame."""
    game = small_game(3, 6)
    sol = solve_potential(game)
    rng = np.random.default_rng(3)
    landmarks = np.array([[20.0, 12.0], [45.0, -6.0], [70.0, 14.0]])
    obs = make_measurements(sol.states, landmarks, rng, sigma=0.2, bearing_sigma=2e-3)
    est = solve_potential(game, initial=sol, landmarks=landmarks, measurements=obs)
    problem = build_problem(game, None, est.states, est.controls, est.landmarks, obs)
    cov = marginal_covariances(problem)
    assert cov.issue == ""

    keys_dims = problem.layout.keys_with_dims()
    ordering = gtsam.Ordering()
    for key, _ in keys_dims:
        ordering.push_back(key)
    problem.prime(*problem.base)
    try:
        linear = problem.graph.linearize(problem.initial_values())
    finally:
        problem.unprime()
    a, _ = linear.jacobian(ordering)
    dense = np.linalg.inv(a.T @ a)
    offsets, at = {}, 0
    for key, dim in keys_dims:
        offsets[key] = slice(at, at + dim)
        at += dim
    for i in range(game.n_players):
        for k in range(problem.layout.first_step(i), game.horizon + 1):
            block = dense[offsets[state_key(i, k)], offsets[state_key(i, k)]]
            expected = pose_covariance_to_world(block, est.states[i, k, 2])
            np.testing.assert_allclose(cov.states[i, k], expected, rtol=1e-7, atol=1e-12)
        if game.fixed_initial(i):
            assert np.all(cov.states[i, 0] == 0.0)  # a known start: zero
    for j in problem.layout.landmarks:
        block = dense[offsets[landmark_key(j)], offsets[landmark_key(j)]]
        np.testing.assert_allclose(cov.landmarks[j], block, rtol=1e-7, atol=1e-12)
    assert control_key(0, 0) in offsets  # controls are variables too, just not reported


def test_a_singular_system_is_reported_not_raised():
    """Lane tracking ignores x: with nothing else on the pose its x is undetermined."""
    pose = np.array([0.0, 4.0, 0.0])
    graph = gtsam.NonlinearFactorGraph()
    model = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 1.0]))
    graph.add(gtsam.PoseTranslationPrior2D(state_key(0, 0), np.array([0.0, 4.0]), model))
    graph.add(gtsam.PoseRotationPrior2D(state_key(0, 0), gtsam.Rot2(0.0), gtsam.noiseModel.Isotropic.Sigma(1, 0.1)))
    cov = marginal_covariances(single_pose_problem(graph, pose))
    assert "singular" in cov.issue
    assert np.all(np.isnan(cov.states[0, 0]))


def test_positive_definite():
    stack = np.array([np.eye(2), [[1.0, 2.0], [2.0, 1.0]], [[np.nan, 0.0], [0.0, 1.0]], np.zeros((2, 2))])
    assert positive_definite(stack).tolist() == [True, False, False, False]


# --- the estimators' option -----------------------------------------------------------


@pytest.fixture(scope="module")
def short_episode():
    return agents.play_episode(config={"noise_std": 0.2, "horizon": 30}, seed=4)


@pytest.mark.slow
def test_default_path_computes_no_covariances(short_episode):
    for name in ("bundle-adjustment", "potential", "gtp-slam"):
        est = estimators.make(name).estimate(short_episode.problem())
        assert est.covariances is None
        assert "covariance_time" not in est.diagnostics.extra


@pytest.mark.slow
def test_bundle_adjustment_covariances_are_honest_about_what_it_estimates(short_episode):
    problem = short_episode.problem()
    est = estimators.make("bundle-adjustment", covariances=True).estimate(problem)
    cov = est.covariances
    n, k1 = problem.n_players, problem.horizon + 1
    assert cov.states.shape == (n, k1, 3, 3) and cov.landmarks.shape == (problem.n_landmarks, 2, 2)
    assert est.diagnostics.extra["covariance_issue"] == ""
    assert est.diagnostics.extra["covariance_time"] > 0
    ego = problem.observer
    assert np.all(cov.states[ego, 0] == 0.0)  # the known start
    assert positive_definite(cov.states[ego, 1:]).all()
    assert positive_definite(cov.landmarks).all()
    for j in range(n):
        if j == ego:
            continue
        assert np.all(np.isnan(cov.states[j, :, 2, :]))  # headings derived from the track: no covariance
        filled = est.diagnostics.extra["interpolated_steps"].get(j, [])
        estimated = [k for k in range(k1) if k not in filled]
        assert positive_definite(cov.states[j, estimated, :2, :2]).all()
        assert np.all(np.isnan(cov.states[j, filled]))
    # the option changes nothing else
    plain = estimators.make("bundle-adjustment").estimate(problem)
    np.testing.assert_array_equal(plain.states, est.states)


@pytest.mark.slow
def test_bundle_adjustment_leaf_positions_match_the_bayes_tree(short_episode):
    """The non-ego positions' marginals from their one factor (the leaf formula) equal GTSAM's."""
    problem = short_episode.problem()
    est = estimators.make("bundle-adjustment", covariances=True).estimate(problem)
    ls = build_bundle_adjustment(problem, *initial_guess(problem))
    result = levenberg_marquardt(ls)
    linear, values = linearize_at(ls, result.arrays)
    marginals = gtsam.Marginals(linear, values)
    assert len(ls.layout.positions) > 50
    for i, k in ls.layout.positions:
        expected = marginals.marginalCovariance(position_key(i, k))
        np.testing.assert_allclose(est.covariances.states[i, k, :2, :2], expected, rtol=1e-6, atol=1e-14)


@pytest.mark.slow
def test_game_estimators_share_the_potential_covariance(short_episode):
    """gtp-slam's estimate is the potential minimiser certified by IBR: the same covariance."""
    problem = short_episode.problem()
    pot = estimators.make("potential", covariances=True).estimate(problem)
    gtp = estimators.make("gtp-slam", covariances=True).estimate(problem)
    for est in (pot, gtp):
        assert est.diagnostics.extra["covariance_issue"] == ""
        assert np.all(est.covariances.states[problem.observer, 0] == 0.0)
        others = [i for i in range(problem.n_players) if i != problem.observer]
        assert positive_definite(est.covariances.states[others]).all()  # uncertain starts included
        assert positive_definite(est.covariances.states[problem.observer, 1:]).all()
        assert positive_definite(est.covariances.landmarks).all()
    np.testing.assert_allclose(gtp.covariances.states, pot.covariances.states, rtol=1e-3, atol=1e-12)
    np.testing.assert_allclose(gtp.covariances.landmarks, pot.covariances.landmarks, rtol=1e-3, atol=1e-12)


@pytest.mark.slow
def test_estimate_check_rejects_covariances_of_the_wrong_shape(short_episode):
    problem = short_episode.problem()
    est = estimators.make("bundle-adjustment").estimate(problem)
    n, k1, m = problem.n_players, problem.horizon + 1, problem.n_landmarks
    good = Covariances(np.zeros((n, k1, 3, 3)), np.zeros((m, 2, 2)))
    Estimate(est.states, est.controls, est.landmarks, est.diagnostics, good).check(problem)
    bad = Covariances(np.zeros((n, k1, 2, 2)), np.zeros((m, 2, 2)))
    with pytest.raises(EstimatorError, match=r"covariances.states has shape \(4, 31, 2, 2\)"):
        Estimate(est.states, est.controls, est.landmarks, est.diagnostics, bad).check(problem)
    with pytest.raises(EstimatorError, match="expected a Covariances"):
        Estimate(est.states, est.controls, est.landmarks, est.diagnostics, np.zeros(3)).check(problem)
