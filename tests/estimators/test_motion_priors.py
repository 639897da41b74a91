"""motion-priors: GTP-SLAM without the interaction terms, the ablation of the game priors."""

import dataclasses

import numpy as np
import pytest

import agents
import estimators
from gtpslam_env.metrics import rmse
from gtpslam_env.solver import nash_gap


@pytest.fixture(scope="module")
def episode():
    log = agents.play_episode(config={"noise_std": 0.3, "horizon": 60}, seed=3)
    return log, log.problem()


def test_equals_gtp_slam_on_the_game_without_interactions(episode):
    log, problem = episode
    ablation = estimators.make("motion-priors").estimate(problem)
    stripped = dataclasses.replace(problem, game=problem.game.without_interactions())
    reference = estimators.make("gtp-slam").estimate(stripped)
    np.testing.assert_allclose(ablation.states, reference.states, atol=1e-12)
    np.testing.assert_allclose(ablation.landmarks, reference.landmarks, atol=1e-12)
    assert ablation.diagnostics.extra["interactions"] is False
    assert ablation.diagnostics.converged


def test_differs_from_gtp_slam_with_interactions(episode):
    """The interaction terms are really gone: with them the estimate moves."""
    log, problem = episode
    ablation = estimators.make("motion-priors").estimate(problem)
    game = estimators.make("gtp-slam").estimate(problem)
    assert np.abs(ablation.states[..., :2] - game.states[..., :2]).max() > 1e-4
    # and both are fair estimators of the same episode: sub-metre on this easy stretch
    assert rmse(ablation, log)["position"] < 1.0 and rmse(game, log)["position"] < 1.0


def test_is_an_equilibrium_of_the_game_without_interactions(episode):
    _, problem = episode
    est = estimators.make("motion-priors").estimate(problem)
    game = dataclasses.replace(
        problem.game.without_interactions(), initial_states=np.asarray(est.diagnostics.extra["start_prior_means"])
    )
    gap = nash_gap((est.states, est.controls, est.landmarks), game, measurements=problem.measurements)
    assert gap.passed, gap.gaps


def test_takes_gtp_slam_options(episode):
    _, problem = episode
    est = estimators.make("motion-priors", starts="free").estimate(problem)
    assert est.diagnostics.extra["starts"] == "free"
    with pytest.raises(estimators.EstimatorError, match="order"):
        estimators.make("motion-priors", order=(0, 0, 1, 2)).estimate(problem)
