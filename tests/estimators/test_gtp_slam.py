"""GTP-SLAM and the estimators on the same game: recovery, comparison, equilibrium, cold start."""

import numpy as np
import pytest

import agents
import estimators
from estimators import EstimatorError
from gtpslam_env.metrics import rmse
from gtpslam_env.solver import nash_gap

SEEDS = range(10)
COMPARED = ("gtp-slam", "bundle-adjustment", "game-prior")
CONSISTENT = {"known_initial_states": "all", "process_noise_std": [0.0, 0.0, 0.0]}


def _scores(sigma):
    out = {name: [] for name in COMPARED}
    for seed in SEEDS:
        log = agents.play_episode(config={"noise_std": sigma}, seed=seed)
        problem = log.problem()
        for name in COMPARED:
            m = rmse(estimators.make(name).estimate(problem), log)
            out[name].append((m["position"], m["landmark"]))
    return {name: np.median(np.array(v), axis=0) for name, v in out.items()}


@pytest.fixture(scope="module")
def low_noise():
    return _scores(0.05)


@pytest.fixture(scope="module")
def high_noise():
    return _scores(0.5)


@pytest.mark.parametrize("name", ["gtp-slam", "potential"])
@pytest.mark.parametrize("sensing_range", [None, 100.0])
def test_recovers_the_truth_as_noise_vanishes(name, sensing_range):
    """With the world exactly as told (all initial states known, no process noise, no driver
    variation) the error shrinks in proportion to σ: no bias floor. With every landmark in view
    (the paper's setting) it stays within a few σ; with a 100 m lidar the map is a chain of
    landmarks and the heading drifts along it (SLAM drift), about 20σ at the end of the road."""
    errors = []
    for sigma in (1e-3, 1e-4):
        log = agents.play_episode(config={**CONSISTENT, "noise_std": sigma, "sensing_range": sensing_range}, seed=0)
        m = rmse(estimators.make(name).estimate(log.problem()), log)
        bound = (5 if sensing_range is None else 40) * sigma
        assert m["position"] < bound and m["landmark"] < bound
        errors.append(m["position"])
    assert errors[0] / errors[1] > 5  # linear in σ


def test_beats_bundle_adjustment_and_the_game_prior_at_low_noise(low_noise):
    gtp, ba, prior = (low_noise[n] for n in COMPARED)
    assert prior[0] > 1.0  # the priors alone are metres off: the benchmark is not degenerate
    # measured medians over seeds 0-9: GTP-SLAM ~0.22 m / 0.21 m, BA ~0.27 / 0.26, prior ~9 / 0.4
    assert gtp[0] < 0.9 * ba[0] and gtp[1] < 0.95 * ba[1]
    assert gtp[0] < 0.2 * prior[0] and gtp[1] < prior[1]


def test_beats_bundle_adjustment_and_the_game_prior_at_high_noise(high_noise):
    gtp, ba, prior = (high_noise[n] for n in COMPARED)
    # measured medians over seeds 0-9: GTP-SLAM ~0.29 m / 0.24 m, BA ~0.69 / 0.31, prior ~9 / 0.8
    assert gtp[0] < 0.6 * ba[0] and gtp[1] < 0.9 * ba[1]
    assert gtp[0] < 0.2 * prior[0] and gtp[1] < prior[1]


@pytest.fixture(scope="module")
def episode():
    return agents.play_episode(config={"noise_std": 0.2}, seed=3)


def test_result_is_a_nash_equilibrium_of_the_estimation_game(episode):
    problem = episode.problem()
    est = estimators.make("gtp-slam").estimate(problem)
    d = est.diagnostics
    assert d.converged and d.ibr_rounds <= 2  # it certifies the joint minimiser
    assert abs(d.extra["potential_gap"]) < 1e-6 * d.potential
    gap = nash_gap(
        (est.states, est.controls, est.landmarks),
        problem.game,
        landmarks=est.landmarks,
        observations=problem.observations,
    )
    assert gap.passed, gap.gaps
    joint = estimators.make("potential").estimate(problem)
    assert np.abs(joint.states[..., :2] - est.states[..., :2]).max() < 0.01
    assert np.abs(joint.landmarks - est.landmarks).max() < 0.01


def test_cold_ibr_stalls_at_low_noise_and_says_so():
    """The paper's algorithm as written (dead-reckoning start) at σ = 0.05: IBR uses all its
    rounds, its potential stays far above the joint minimum, and the error is metres."""
    log = agents.play_episode(config={"noise_std": 0.05}, seed=0)
    problem = log.problem()
    cold = estimators.make("gtp-slam", init="cold", max_rounds=10).estimate(problem)
    warm = estimators.make("gtp-slam").estimate(problem)
    assert cold.diagnostics.ibr_rounds == 10 and not cold.diagnostics.converged
    assert cold.diagnostics.extra["potential_gap"] > 100.0
    assert rmse(cold, log)["position"] > 5 * rmse(warm, log)["position"]


def test_non_convergence_is_flagged_not_raised(episode):
    est = estimators.make("potential", max_iterations=1).estimate(episode.problem())
    assert not est.diagnostics.converged
    assert est.states.shape == episode.states.shape and np.all(np.isfinite(est.states))


def test_bad_options_and_inputs():
    with pytest.raises(EstimatorError, match=r"option init='warm' is invalid: expected one of 'potential', 'cold'"):
        estimators.make("gtp-slam", init="warm")
    with pytest.raises(EstimatorError, match="tol must be > 0"):
        estimators.make("gtp-slam", tol=0.0)
    with pytest.raises(EstimatorError, match="takes an EpisodeLog.problem"):
        estimators.make("gtp-slam").estimate({"states": None})


def test_player_order_is_configurable(episode):
    problem = episode.problem()
    est = estimators.make("gtp-slam", order=(0, 1, 2, 3)).estimate(problem)
    ref = estimators.make("gtp-slam").estimate(problem)
    assert np.abs(est.states - ref.states).max() < 0.01
    with pytest.raises(EstimatorError, match=r"order=\(0, 0, 1, 2\) is not a permutation"):
        estimators.make("gtp-slam", order=(0, 0, 1, 2)).estimate(problem)
