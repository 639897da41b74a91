"""oracle-objectives: the one estimator that reads the truth (the drivers' true objectives)."""

import numpy as np
import pytest

import agents
import estimators
from gtpslam_env.benchmark.experiment import Experiment, run_experiment

CONFIG = {"noise_std": 0.2, "horizon": 30, "driver_lane_offset_std": 0.3, "driver_weight_std": 0.2}


@pytest.fixture(scope="module")
def episode():
    return agents.play_episode(config=CONFIG, seed=4)


def test_flagged_as_an_oracle_and_only_one():
    assert estimators.factory("oracle-objectives").reads_truth is True
    readers = [n for n in estimators.registry.BUILTINS if getattr(estimators.factory(n), "reads_truth", False)]
    assert readers == ["oracle-objectives"]


@pytest.mark.slow
def test_oracle_problem_holds_the_true_objectives_and_the_told_knowledge(episode):
    told, oracle = episode.problem(), episode.oracle_problem()
    assert told.objectives == "nominal" and oracle.objectives == "true"
    for name in ("lane_targets", "sigma_lane", "sigma_heading", "sigma_control"):
        np.testing.assert_array_equal(getattr(oracle.game, name), getattr(episode.true_game, name))
        assert not np.array_equal(getattr(told.game, name)[1:], getattr(episode.true_game, name)[1:])
    for name in ("initial_states", "initial_std", "sigma_dynamics"):
        np.testing.assert_array_equal(getattr(oracle.game, name), getattr(told.game, name))
    told_values = told.measurements.relative_returns.values
    np.testing.assert_array_equal(oracle.measurements.relative_returns.values, told_values)
    np.testing.assert_array_equal(oracle.last_sensed_steps, told.last_sensed_steps)


@pytest.mark.slow
def test_refuses_a_problem_without_the_true_objectives(episode):
    with pytest.raises(estimators.EstimatorError, match="oracle"):
        estimators.make("oracle-objectives").estimate(episode.problem())


@pytest.mark.slow
def test_the_benchmark_hands_the_oracle_the_true_objectives():
    exp = Experiment(
        noise_std=0.2,
        run=0,
        seed=4,
        config=CONFIG,
        estimators=(("oracle-objectives", "oracle-objectives", {}), ("gtp-slam", "gtp-slam", {})),
    )
    rows = {r["estimator"]: r for r in run_experiment(exp)["rows"]}
    oracle, told = rows["oracle-objectives"], rows["gtp-slam"]
    assert oracle["status"] != "failed" and told["status"] != "failed", (oracle["error"], told["error"])
    assert oracle["lane_offset_rmse"] == 0.0 and oracle["weight_cosine"] == 0.0
    assert np.isnan(told["lane_offset_rmse"])  # reports no objectives: it was told the nominal ones
    assert told["lane_offset_prior_rmse"] == oracle["lane_offset_prior_rmse"] > 0.0
    assert oracle["position"] != told["position"]


@pytest.mark.slow
def test_the_observer_is_told_its_own_objective_and_the_others_nominal(episode):
    told, ego = episode.problem(), int(episode.config["observer"])
    others = [j for j in range(episode.n_vehicles) if j != ego]
    for name in ("lane_targets", "sigma_lane", "sigma_heading", "sigma_control"):
        np.testing.assert_array_equal(getattr(told.game, name)[ego], getattr(episode.true_game, name)[ego])
        np.testing.assert_array_equal(getattr(told.game, name)[others], getattr(episode.nominal_game, name)[others])
    assert not np.array_equal(told.game.lane_targets[others], episode.true_game.lane_targets[others])
    other = episode.problem(observer=1)  # another observer knows its own objective, not the config observer's
    np.testing.assert_array_equal(other.game.lane_targets[1], episode.true_game.lane_targets[1])
    np.testing.assert_array_equal(other.game.lane_targets[ego], episode.nominal_game.lane_targets[ego])
