"""estimators.run: the one way to run an estimator (batch, online or oracle) on a log or a problem."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import agents
import estimators
from estimators import Diagnostics, Estimate, EstimatorError
from estimators.initial import initial_guess
from tests.helpers import restore_registry  # noqa: F401  (autouse: every test leaves the registry as it was)

CONFIG = {"noise_std": 0.2, "horizon": 12, "driver_lane_offset_std": 0.3, "driver_weight_std": 0.2}


@pytest.fixture(scope="module")
def log():
    return agents.play_episode(config=CONFIG, seed=4)


class Told:
    """A batch plugin that records the problem it was given."""

    def estimate(self, problem):
        self.problem = problem
        states, controls, landmarks = initial_guess(problem)
        return Estimate(states, controls, landmarks, Diagnostics(converged=True, wall_time=0.0))


def test_a_batch_estimator_is_given_the_logs_problem(log):
    est = Told()
    run = estimators.run(est, log)
    assert run.kind == "batch" and run.online is None and not run.reads_truth
    assert est.problem.objectives == "nominal"
    np.testing.assert_array_equal(est.problem.game.lane_targets, log.problem().game.lane_targets)
    assert "reads_truth" not in run.estimate.diagnostics.extra
    by_hand = estimators.make("prediction").estimate(log.problem())
    np.testing.assert_array_equal(estimators.run("prediction", log).estimate.states, by_hand.states)


def test_an_oracle_is_given_the_oracle_problem_and_says_so(log):
    run = estimators.run("oracle-objectives", log)
    assert run.reads_truth and run.name == "oracle-objectives" and run.kind == "batch"
    assert run.estimate.diagnostics.extra["reads_truth"] is True
    by_hand = estimators.make("oracle-objectives").estimate(log.oracle_problem())
    np.testing.assert_allclose(run.estimate.states, by_hand.states, atol=1e-9)

    class Reader(Told):
        reads_truth = True

    est = Reader()
    assert estimators.run(est, log).reads_truth and est.problem.objectives == "true"
    np.testing.assert_array_equal(est.problem.game.lane_targets, log.true_game.lane_targets)


def test_a_spec_carries_options_and_an_online_estimator_replays_the_log(log):
    run = estimators.run("bundle-adjustment-online:relinearize_skip=2", log)
    assert run.kind == "online" and run.options["relinearize_skip"] == 2
    assert run.online.estimate is run.estimate and run.online.latencies.shape == (log.steps + 1,)
    assert run.estimate.states.shape == log.states.shape


def test_an_observer_other_than_the_configs(log):
    est = Told()
    estimators.run(est, log, observer=2)
    assert est.problem.observer == 2
    with pytest.raises(EstimatorError, match="observer = 2 is given with a Problem"):
        estimators.run(Told(), log.problem(), observer=2)


def test_a_problem_is_used_as_it_is(log):
    est, problem = Told(), log.problem()
    estimators.run(est, problem)
    assert est.problem is problem


def test_bad_input_and_bad_answers_are_named(log):
    with pytest.raises(EstimatorError, match="takes an EpisodeLog or a Problem, got dict"):
        estimators.run("prediction", {})
    with pytest.raises(EstimatorError, match="unknown estimator 'nope'"):
        estimators.run("nope", log)

    class Short(Told):
        def estimate(self, problem):
            e = super().estimate(problem)
            return dataclasses.replace(e, states=e.states[:, :-1])

    with pytest.raises(EstimatorError, match="estimate.states has shape"):
        estimators.run(Short(), log)

    class NotAnEstimate(Told):
        def estimate(self, problem):
            return {"states": None}

    with pytest.raises(EstimatorError, match="returned a dict, expected an Estimate"):
        estimators.run(NotAnEstimate(), log)
    with pytest.raises(EstimatorError, match="object is no estimator"):
        estimators.run(object(), log)


def test_one_registry_with_a_kind_per_entry():
    assert estimators.names(kind="batch")[:4] == ["gtp-slam", "potential", "bundle-adjustment", "prediction"]
    assert estimators.names(kind="online")[:2] == ["gtp-slam-online", "bundle-adjustment-online"]  # then plugins
    assert set(estimators.names()) == set(estimators.names(kind="batch")) | set(estimators.names(kind="online"))
    estimators.register("told-test", Told)
    assert estimators.kind_of("told-test") == "batch" and "told-test" in estimators.names(kind="batch")
    estimators.register("told-fn", lambda: Told())  # a plain function: its object says what it is
    assert estimators.kind_of("told-fn") == "batch"
    with pytest.raises(EstimatorError, match="kind = 'live' is invalid"):
        estimators.register("x", Told, kind="live")
    with pytest.raises(EstimatorError, match="kind = 'live' is invalid"):
        estimators.names(kind="live")
    with pytest.raises(EstimatorError, match="built-in"):
        estimators.register("gtp-slam-online", Told)
