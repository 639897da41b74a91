"""Ego odometry (config ``ego_odometry_std``): the residual, its factor in the solver's and in
bundle adjustment's graphs, and what it buys the estimators."""

import dataclasses

import gtsam
import numpy as np
import pytest

import agents
import estimators
from estimators.bundle_adjustment import build_bundle_adjustment
from estimators.initial import initial_guess
from gtpslam_env import game as G
from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.measurements import OdometryReturns, empty_odometry_returns
from gtpslam_env.metrics import rmse
from gtpslam_env.solver import factors
from gtpslam_env.solver.factors import build_problem
from gtpslam_env.solver.variables import control_key
from tests.helpers import check_measured


def test_residual_by_hand():
    assert G.odometry_residual(0.07, 0.05, 0.01)[0] == pytest.approx(2.0)
    r = G.odometry_residual(np.array([0.0, -0.1]), np.array([0.02, -0.1]), np.array([0.01, 0.5]))
    np.testing.assert_allclose(r[:, 0], [-2.0, 0.0])


def test_config_key():
    assert validate_config()["ego_odometry_std"] is None  # the paper's setting: off
    assert validate_config({"ego_odometry_std": 0.01})["ego_odometry_std"] == 0.01
    with pytest.raises(ConfigError, match=r"ego_odometry_std.*expected None or a number > 0"):
        validate_config({"ego_odometry_std": 0.0})


@pytest.fixture(scope="module")
def episode():
    return agents.play_episode(config={"noise_std": 0.5, "horizon": 30, "ego_odometry_std": 0.005}, seed=1)


@pytest.mark.slow
def test_the_observers_objective_and_the_potential_hold_it(episode):
    problem = episode.problem()
    g, obs = problem.game, problem.measurements
    s, u, lms = initial_guess(problem)
    u = u + 0.01
    od = obs.odometry
    assert len(od) == g.horizon and set(od.observer.tolist()) == {0}
    expected = float(((u[0, od.step] - od.values) / od.std) @ ((u[0, od.step] - od.values) / od.std))
    without = dataclasses.replace(obs, odometry=empty_odometry_returns())
    for cost in (
        lambda o: G.player_cost(0, s, u, g, landmarks=lms, measurements=o),
        lambda o: G.potential(s, u, g, landmarks=lms, measurements=o),
    ):
        assert cost(obs) - cost(without) == pytest.approx(expected, rel=1e-12)
    # another player's objective does not hold the observer's odometry
    assert G.player_cost(1, s, u, g, landmarks=lms, measurements=obs) == pytest.approx(
        G.player_cost(1, s, u, g, landmarks=lms, measurements=without), rel=1e-12
    )


def test_factor_error_is_the_residual():
    returns = OdometryReturns(np.array([0, 3]), np.array([2, 2]), np.array([0.05, -0.02]), np.array([0.01, 0.02]))
    graph = gtsam.NonlinearFactorGraph()
    factors.add_odometry(graph, returns)
    values = gtsam.Values()
    values.insert(control_key(2, 0), np.array([0.07]))
    values.insert(control_key(2, 3), np.array([0.0]))
    np.testing.assert_allclose([graph.at(m).whitenedError(values)[0] for m in range(2)], [2.0, 1.0])


@pytest.mark.slow
def test_graphs_pick_the_odometry_up(episode):
    """The potential graph, the observer's best response and bundle adjustment: each graph's
    error grows by exactly the odometry cost (2·error = Σ r²)."""
    problem = episode.problem()
    g, obs = problem.game, problem.measurements
    s, u, lms = initial_guess(problem)
    u = u + 0.01
    od = obs.odometry
    r = (u[0, od.step] - od.values) / od.std
    without = dataclasses.replace(problem, measurements=dataclasses.replace(obs, odometry=empty_odometry_returns()))
    built = {
        "potential": lambda p: build_problem(g, None, s, u, lms, p.measurements),
        "observer": lambda p: build_problem(g, 0, s, u, lms, p.measurements),
        "bundle adjustment": lambda p: build_bundle_adjustment(p, s, u, lms),
    }
    for name, build in built.items():
        on, off = build(problem), build(without)
        d = 2.0 * (on.graph.error(on.initial_values()) - off.graph.error(off.initial_values()))
        assert d == pytest.approx(float(r @ r), rel=1e-9), name
    other = build_problem(g, 1, s, u, lms, obs)  # player 1's best response: not its odometry
    other_off = build_problem(g, 1, s, u, lms, without.measurements)
    assert other.graph.size() == other_off.graph.size()


@pytest.mark.regression
@pytest.mark.slow
def test_odometry_sharpens_the_ego_heading_at_high_noise():
    """σ = 0.5, seeds 0-5, odometry σ 0.005 rad/s: the median ego heading RMSE with odometry is
    under 0.8 of that without, for gtp-slam and bundle adjustment; the ego position does not move
    measurably (the landmark returns dominate it): its ratio under 1.03. The ratios (with / without:
    heading, position), measured: ``odometry.high_noise.<estimator>.ratios``."""
    names = ("gtp-slam", "bundle-adjustment")
    scores = {(n, on): [] for n in names for on in (False, True)}
    for seed in range(6):
        log = agents.play_episode(config={"noise_std": 0.5, "ego_odometry_std": 0.005}, seed=seed)
        with_odo = log.problem()
        without = dataclasses.replace(
            with_odo, measurements=dataclasses.replace(with_odo.measurements, odometry=empty_odometry_returns())
        )
        for name in names:
            for on, problem in ((False, without), (True, with_odo)):
                m = rmse(estimators.make(name).estimate(problem), log)
                scores[name, on].append((m["ego_heading"], m["ego_position"]))
    for name in names:
        off, on = (np.median(np.array(scores[name, flag]), axis=0) for flag in (False, True))
        assert on[0] < 0.8 * off[0], (name, off, on)
        assert on[1] < 1.03 * off[1], (name, off, on)
        check_measured(f"odometry.high_noise.{name}.ratios", (on / off).tolist(), margin=1.05, kind="within")
