"""gtp-slam-inverse: the objectives it infers, their range check, and its registration."""

import numpy as np
import pytest

import agents
import estimators
import estimators.gtp_slam_inverse as inverse
from gtpslam_env.benchmark.experiment import true_objectives
from tests.helpers import check_measured

# the truth has nominal weights (driver_weight_std 0) and planted lane offsets (σ 0.3 m); low noise
CONFIG = {"noise_std": 0.05, "horizon": 80, "driver_lane_offset_std": 0.3}


@pytest.fixture(scope="module")
def episode():
    return agents.play_episode(config=CONFIG, seed=1)


@pytest.fixture(scope="module")
def inferred(episode):
    return estimators.make("gtp-slam-inverse").estimate(episode.problem())


def _others(log):
    return [j for j in range(log.n_vehicles) if j != int(log.config["observer"])]


def test_registered_builtin():
    assert "gtp-slam-inverse" in estimators.names()
    assert not getattr(estimators.factory("gtp-slam-inverse"), "reads_truth", False)


@pytest.mark.regression
@pytest.mark.slow
def test_weights_do_not_collapse(episode, inferred):
    # tolerance 0.3 = 1.5 prior σ (seeds 2 and 3 reached 0.23 and 0.13 when first measured)
    objectives = inferred.diagnostics.extra["objectives"]
    logs = np.array([objectives[j]["log_weights"] for j in _others(episode)])
    assert np.all(np.abs(logs) < 0.3), logs
    check_measured("gtp_slam_inverse.seed1.largest_log_weight", float(np.abs(logs).max()))
    assert inferred.diagnostics.converged
    # one fit (iterations=1, the default) moved θ: nothing tested its convergence
    assert inferred.diagnostics.extra["objective_converged"] is None


@pytest.mark.slow
def test_the_first_solve_frees_exactly_the_inferred_drivers_lanes(episode):
    game = episode.problem().game
    free = inverse.first_solve_game(game, [1, 3], "free-lanes")
    assert np.all(free.sigma_lane[[1, 3]] == inverse.FREE_STD)
    np.testing.assert_array_equal(free.sigma_lane[[0, 2]], game.sigma_lane[[0, 2]])
    for name in ("lane_targets", "sigma_heading", "sigma_control", "initial_states", "initial_std"):
        np.testing.assert_array_equal(getattr(free, name), getattr(game, name))
    assert inverse.first_solve_game(game, [1, 3], "nominal") is game


@pytest.mark.regression
@pytest.mark.slow
def test_recovers_planted_lane_offsets_better_than_the_prior(episode, inferred):
    offsets, _ = true_objectives(episode)
    others = _others(episode)
    estimated = np.array([inferred.diagnostics.extra["objectives"][j]["lane_offset"] for j in others])
    error = np.sqrt(np.mean((estimated - offsets[others]) ** 2))
    prior = np.sqrt(np.mean(offsets[others] ** 2))  # the nominal offsets' error
    # margin 2x (seeds 2 and 3: 0.048 vs 0.22 and 0.055 vs 0.17 m when first measured)
    assert error < 0.5 * prior, (error, prior)
    check_measured("gtp_slam_inverse.seed1.lane_offset_rmse", error)
    ego = inferred.diagnostics.extra["objectives"][int(episode.config["observer"])]
    assert ego == {"lane_offset": 0.0, "log_weights": [0.0, 0.0, 0.0], "estimated": False}


@pytest.mark.slow
def test_an_out_of_range_weight_is_a_diagnosed_non_convergence(episode, monkeypatch):
    def zero_weight(i, game, theta, *args, **kwargs):  # σ_lane → ∞: a lane weight of 0
        t = np.array(theta[i], dtype=float)
        t[1] = np.inf
        return inverse.ObjectiveFit(t, float("nan"), 1, (np.zeros(0), np.zeros(0)))

    monkeypatch.setattr(inverse, "fit_objective", zero_weight)
    est = estimators.make("gtp-slam-inverse").estimate(episode.problem())
    d = est.diagnostics
    assert d.converged is False
    assert "valid range" in d.extra["objective_error"] and "log_sigma_lane" in d.extra["objective_error"]
    assert not d.extra["objective_converged"]
    for field in ("states", "controls", "landmarks"):
        assert np.all(np.isfinite(getattr(est, field)))
    # it kept the last valid (nominal) objectives
    assert all(o["lane_offset"] == 0.0 and o["log_weights"] == [0.0, 0.0, 0.0] for o in d.extra["objectives"])


def test_bad_options_are_rejected():
    with pytest.raises(estimators.EstimatorError, match="lane_offset_prior_std"):
        estimators.make("gtp-slam-inverse", lane_offset_prior_std=0.0)
    with pytest.raises(estimators.EstimatorError, match="plan_dynamics_std"):
        estimators.make("gtp-slam-inverse", plan_dynamics_std=[1e-4, -1.0, 1e-5])
    with pytest.raises(estimators.EstimatorError, match="first_solve"):
        estimators.make("gtp-slam-inverse", first_solve="lanes")


def test_the_planning_dynamics_is_the_option_else_the_problem_s_else_the_default():
    from dataclasses import replace

    from gtpslam_env.config import default_config
    from tests.helpers import tiny_log

    problem = tiny_log().problem()
    np.testing.assert_array_equal(inverse.planning_dynamics_std(problem, None), problem.planning_dynamics_std)
    told = replace(problem, planning_dynamics_std=np.array([1e-3, 2e-3, 1e-4]))
    np.testing.assert_array_equal(inverse.planning_dynamics_std(told, None), [1e-3, 2e-3, 1e-4])
    np.testing.assert_array_equal(inverse.planning_dynamics_std(told, (5e-4, 5e-4, 5e-5)), [5e-4, 5e-4, 5e-5])
    untold = replace(problem, planning_dynamics_std=None)
    np.testing.assert_array_equal(inverse.planning_dynamics_std(untold, None), default_config()["sigma_dynamics"])


@pytest.mark.slow
def test_the_plan_deviation_inverse_plans_with_the_problem_s_planning_dynamics(episode, monkeypatch):
    """Every game the drivers plan in (step (a)'s plans and the objective fits') has the dynamics σ
    the problem tells, not the config default."""
    from dataclasses import replace

    import estimators.plan_deviation as plan_deviation

    told = np.array([6e-4, 6e-4, 6e-5])  # twice the config default
    seen = []
    planning_game, plan_game = plan_deviation.planning_game, inverse.plan_game
    monkeypatch.setattr(plan_deviation, "planning_game", lambda g, s: seen.append(np.array(s)) or planning_game(g, s))
    monkeypatch.setattr(inverse, "plan_game", lambda g, t, x0, s: seen.append(np.array(s)) or plan_game(g, t, x0, s))
    problem = replace(episode.problem(), planning_dynamics_std=told)
    est = estimators.make("gtp-slam-inverse", model="plan-deviation").estimate(problem)
    assert est.diagnostics.extra["model"] == "plan-deviation" and est.diagnostics.extra["plan_fits"] > 0
    assert len(seen) >= 3  # step (a), the joint plan and the fits, and the final solve
    for s in seen:
        np.testing.assert_array_equal(s, told)
