"""The estimator registry: built-ins, entry-point plugins, and clear errors."""

import sys

import numpy as np
import pytest

import estimators
from estimators import EstimatorError
from gtpslam_env.config import validate_config
from gtpslam_env.log import EpisodeLog
from gtpslam_env.measurements import empty_landmark_returns, empty_relative_returns
from gtpslam_env.scenario import make_scenario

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
    assert isinstance(estimators.make("zero-test"), Zero)
    with pytest.raises(EstimatorError, match="built-in"):
        estimators.register("gtp-slam", Zero)


def test_factory_returning_a_non_estimator_is_rejected():
    estimators.register("not-an-estimator", lambda: object())
    with pytest.raises(EstimatorError, match="no estimate"):
        estimators.make("not-an-estimator")


def test_parse_spec():
    assert estimators.parse_spec("gtp-slam:init=cold,max_rounds=20") == ("gtp-slam", {"init": "cold", "max_rounds": 20})
    assert estimators.parse_spec("bundle-adjustment") == ("bundle-adjustment", {})
    with pytest.raises(EstimatorError, match="key=value"):
        estimators.parse_spec("gtp-slam:cold")
