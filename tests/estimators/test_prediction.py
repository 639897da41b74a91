"""The prediction baseline: the drivers' game from the prior-mean starts, no measurements."""

import numpy as np
import pytest

import agents
import estimators
from estimators import EstimatorError
from estimators.initial import landmark_guess
from gtpslam_env.metrics import rmse
from gtpslam_env.solver.starts import predict
from tests.helpers import check_measured


@pytest.fixture(scope="module")
def episode():
    return agents.play_episode(config={"noise_std": 0.2}, seed=3)


@pytest.mark.slow
def test_holds_the_starts_at_the_prior_means_and_solves_the_drivers_game(episode):
    problem = episode.problem()
    est = estimators.make("prediction").estimate(problem)
    g = problem.game
    np.testing.assert_array_equal(est.states[:, 0], g.initial_states)  # no start moves
    ref = predict(g)
    assert np.abs(est.states - ref.states).max() < 1e-3
    assert est.diagnostics.converged and est.diagnostics.extra["samples"] == 1
    # landmarks: first returns inverted along the predicted ego track
    np.testing.assert_array_equal(est.landmarks, landmark_guess(problem, est.states[problem.observer]))
    assert "predicted ego track" in est.diagnostics.extra["landmarks_from"]


@pytest.mark.regression
@pytest.mark.slow
def test_is_metres_off_but_not_absurd(episode):
    """The degeneracy guard: the start perturbation alone is 1 m σ along the road, so well under a
    metre would mean a degenerate benchmark (measured on seed 3: ``prediction.seed3.position_rmse``)."""
    m = rmse(estimators.make("prediction").estimate(episode.problem()), episode)
    assert 0.5 < m["position"] < 3.0
    check_measured("prediction.seed3.position_rmse", m["position"], kind="within")


@pytest.mark.slow
def test_sampled_starts_are_seeded_and_averaged(episode):
    problem = episode.problem()
    a = estimators.make("prediction", starts="samples", samples=4, seed=1).estimate(problem)
    b = estimators.make("prediction", starts="samples", samples=4, seed=1).estimate(problem)
    c = estimators.make("prediction", starts="samples", samples=4, seed=2).estimate(problem)
    np.testing.assert_array_equal(a.states, b.states)  # deterministic
    assert np.abs(a.states - c.states).max() > 1e-3  # the draws matter
    assert a.diagnostics.extra["samples"] == 4
    mean = estimators.make("prediction").estimate(problem)
    # the ego's start is known in every draw; the others' averaged starts stay near the means
    np.testing.assert_allclose(a.states[0, 0], mean.states[0, 0])
    assert np.abs(a.states[1:, 0, 0] - mean.states[1:, 0, 0]).max() < 2.0


def test_bad_options():
    with pytest.raises(EstimatorError, match="samples and max_iterations must be >= 1"):
        estimators.make("prediction", samples=0)
    with pytest.raises(EstimatorError, match="one of 'mean', 'samples'"):
        estimators.make("prediction", starts="draws")
    with pytest.raises(EstimatorError, match="lambda_initial must be > 0, got 0.0"):
        estimators.make("prediction", lambda_initial=0.0)
