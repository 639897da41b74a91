"""The estimator registry: built-ins, entry-point plugins, and clear errors."""

import dataclasses
import sys

import numpy as np
import pytest

import agents
import estimators
from estimators import Diagnostics, Estimate, EstimatorError
from estimators.initial import initial_guess
from estimators.registry import BUILTINS
from gtpslam_env.config import validate_config
from gtpslam_env.log import EpisodeLog
from gtpslam_env.measurements import empty_landmark_returns, empty_relative_returns
from gtpslam_env.problem import cut_problem
from gtpslam_env.scenario import make_scenario
from tests.helpers import restore_registry  # noqa: F401  (autouse: every test leaves the registry as it was)

EXAMPLE = __import__("pathlib").Path(__file__).parents[2] / "examples" / "dead_reckoning_plugin"


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch):
    """Install the example plugin the way pip does: a dist-info with entry_points.txt on sys.path."""
    dist = tmp_path / "gtpslam_dead_reckoning-0.1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: gtpslam-dead-reckoning\nVersion: 0.1.0\n")
    (dist / "entry_points.txt").write_text(
        "[gtpslam_env.estimators]\ndead-reckoning = dead_reckoning_estimator:DeadReckoning\n"
        "broken = no_such_module_here:Thing\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.syspath_prepend(str(EXAMPLE))
    yield
    sys.modules.pop("dead_reckoning_estimator", None)


@pytest.fixture(scope="module")
def log():
    config = validate_config({"known_initial_states": "all"})
    s = make_scenario(config, seed=0)
    k = s.horizon
    return EpisodeLog.from_episode(
        config=config,
        seed=0,
        states=np.zeros((4, k + 1, 3)),
        controls=np.zeros((4, k)),
        landmarks=s.landmarks,
        landmark_kinds=s.landmark_kinds,
        landmark_returns=empty_landmark_returns(),
        relative_returns=empty_relative_returns(),
        true_game=s.true_game,
        nominal_game=s.nominal_game,
    )


def test_builtins_are_listed_first():
    assert estimators.names()[:4] == ["gtp-slam", "potential", "bundle-adjustment", "prediction"]


@pytest.mark.slow
def test_plugin_is_discovered_through_its_entry_point(installed_plugin, log):
    assert "dead-reckoning" in estimators.names()
    est = estimators.make("dead-reckoning", yaw_rate=0.0)
    assert est.name == "dead-reckoning" and est.options == {"yaw_rate": 0.0}
    problem = log.problem()
    estimate = est.estimate(problem).check(problem)
    np.testing.assert_allclose(estimate.states[:, 0], problem.game.initial_states)
    assert estimate.diagnostics.converged


def test_broken_plugin_reports_its_load_error(installed_plugin):
    with pytest.raises(EstimatorError, match="'broken'.*failed to load"):
        estimators.make("broken")


def test_unknown_name_lists_the_available_ones():
    with pytest.raises(EstimatorError, match=r"unknown estimator 'gtp-slamm'; available: gtp-slam, potential"):
        estimators.make("gtp-slamm")


@pytest.mark.slow
def test_bad_options_are_named(installed_plugin):
    with pytest.raises(EstimatorError, match="no option 'yawrate'; its options are: yaw_rate"):
        estimators.make("dead-reckoning", yawrate=1.0)
    with pytest.raises(EstimatorError, match=r"option yaw_rate='fast' is invalid: expected float"):
        estimators.make("dead-reckoning", yaw_rate="fast")


def test_register_in_process_and_refuse_builtin_names(log):
    class Zero:
        name = "zero"
        options: dict = {}

        def estimate(self, problem):
            raise NotImplementedError

    estimators.register("zero-test", Zero)
    assert "zero-test" in estimators.names()
    est = estimators.make("zero-test")
    assert isinstance(est, Zero) and est.name == "zero"  # its own name is kept
    with pytest.raises(EstimatorError, match="built-in"):
        estimators.register("gtp-slam", Zero)


def test_registrations_do_not_leak_between_tests():
    assert "zero-test" not in estimators.names() and "not-an-estimator" not in estimators.names()


class Straight:
    """A plugin as users write it: just estimate(problem)."""

    def estimate(self, problem):
        states, controls, landmarks = initial_guess(problem)
        return Estimate(states, controls, landmarks, Diagnostics(converged=True, wall_time=0.0))


def test_a_plugin_with_just_estimate_works(log):
    estimators.register("straight", Straight)
    est = estimators.make("straight")
    assert isinstance(est, Straight) and est.name == "straight" and est.options == {}
    problem = log.problem()
    est.estimate(problem).check(problem)


def test_a_plugin_that_takes_no_attributes_is_wrapped(log):
    class Slotted:
        __slots__ = ()

        def estimate(self, problem):
            return Straight().estimate(problem)

    estimators.register("slotted", Slotted)
    est = estimators.make("slotted")
    assert est.name == "slotted" and est.options == {}
    problem = log.problem()
    est.estimate(problem).check(problem)


def test_what_a_plugin_lacks_is_named():
    class NotCallable:
        estimate = 3

    class BadName(Straight):
        name = 7

    estimators.register("not-callable", NotCallable)
    with pytest.raises(EstimatorError, match=r"'not-callable': NotCallable.estimate is not callable \(it is a int\)"):
        estimators.make("not-callable")
    estimators.register("bad-name", BadName)
    with pytest.raises(EstimatorError, match="BadName.name = 7 is not a string"):
        estimators.make("bad-name")
    estimators.register("straight", Straight)
    with pytest.raises(EstimatorError, match="'straight' does not take the options speed"):
        estimators.make("straight", speed=1.0)


def test_factory_returning_a_non_estimator_is_rejected():
    estimators.register("not-an-estimator", lambda: object())
    with pytest.raises(EstimatorError, match=r"'not-an-estimator': object has no callable estimate\(problem\)"):
        estimators.make("not-an-estimator")


def test_parse_spec():
    assert estimators.parse_spec("gtp-slam:init=cold,max_rounds=20") == ("gtp-slam", {"init": "cold", "max_rounds": 20})
    assert estimators.parse_spec("bundle-adjustment") == ("bundle-adjustment", {})
    with pytest.raises(EstimatorError, match="key=value"):
        estimators.parse_spec("gtp-slam:cold")


def test_check_problem_names_bad_odometry(log):
    from estimators.base import check_problem
    from gtpslam_env.measurements import OdometryReturns

    problem = log.problem()
    k = problem.horizon

    def with_odometry(step, observer, value, std):
        od = OdometryReturns(np.array([step]), np.array([observer]), np.array([value]), np.array([std]))
        obs = dataclasses.replace(problem.measurements, odometry=od)
        return dataclasses.replace(problem, measurements=obs)

    check_problem("x", with_odometry(k - 1, 0, 0.1, 0.01))
    with pytest.raises(EstimatorError, match="odometry returns come from a vehicle other than its observer"):
        check_problem("x", with_odometry(0, 1, 0.1, 0.01))
    with pytest.raises(EstimatorError, match=f"control outside 0..{k - 1}"):
        check_problem("x", with_odometry(k, 0, 0.1, 0.01))
    with pytest.raises(EstimatorError, match="non-finite values or non-positive σ"):
        check_problem("x", with_odometry(0, 0, np.nan, 0.01))


@pytest.mark.parametrize("name", [n for n in BUILTINS if not getattr(estimators.factory(n), "reads_truth", False)])
@pytest.mark.slow
def test_every_builtin_estimates_a_problem_of_no_steps(name):
    # an episode cut at step 0 (gtpslam_env.problem.cut_problem): only x_0 and the first returns;
    # batch and online built-ins alike, through estimators.run
    log = agents.play_episode(config={"horizon": 5}, seed=1)
    problem = cut_problem(log.problem(), 0)
    est = estimators.run(name, problem).estimate
    assert est.states.shape == (log.n_vehicles, 1, 3) and est.controls.shape == (log.n_vehicles, 0)
    assert np.all(np.isfinite(est.states))
    np.testing.assert_allclose(est.states[0, 0], log.states[0, 0])  # the ego's known start
