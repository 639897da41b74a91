"""The estimation game's shared helpers: the joint solves' starting guess (option ``guess``) and the
start fit run (option ``start_method``)."""

import dataclasses

import numpy as np
import pytest

import agents
import estimators
from estimators.estimation_game import resolve_start_method, starting_guess
from estimators.initial import initial_guess
from gtpslam_env.metrics import rmse
from gtpslam_env.solver import nash_gap


@pytest.fixture(scope="module")
def episode():
    log = agents.play_episode(config={"noise_std": 0.3, "horizon": 40}, seed=3)
    return log, log.problem()


def test_the_guess_without_interactions_is_their_minimiser(episode):
    _, problem = episode
    warm = starting_guess(problem, "without-interactions", 100)
    assert warm.kind == "without-interactions"
    stripped = dataclasses.replace(problem, game=problem.game.without_interactions())
    reference = estimators.make("potential", starts="free").estimate(stripped)
    np.testing.assert_allclose(warm.values[0], reference.states, atol=1e-12)
    np.testing.assert_allclose(warm.values[2], reference.landmarks, atol=1e-12)
    assert warm.lm_iterations == reference.diagnostics.lm_iterations > 0
    assert warm.converged and warm.wall_time > 0


def test_dead_reckoning_and_a_game_without_interactions_take_the_common_guess(episode):
    """Also ``auto`` on the paper's game (no close-range terms): ``highway`` results are unchanged."""
    _, problem = episode
    assert not (problem.game.proximity or problem.game.contact)
    common = initial_guess(problem)
    stripped = dataclasses.replace(problem, game=problem.game.without_interactions())
    cases = [(problem, "dead-reckoning"), (problem, "auto"), (stripped, "without-interactions"), (stripped, "auto")]
    for prob, kind in cases:
        warm = starting_guess(prob, kind, 100)
        assert warm.kind == "dead-reckoning" and warm.lm_iterations == 0 and warm.wall_time == 0.0
        for x, y in zip(warm.values, common, strict=True):
            np.testing.assert_array_equal(x, y)


def test_motion_priors_ablation_is_unchanged_by_the_option(episode):
    """``motion-priors`` has no interaction terms: the option cannot make it solve twice."""
    _, problem = episode
    a = estimators.make("motion-priors").estimate(problem)
    b = estimators.make("motion-priors", guess="without-interactions").estimate(problem)
    np.testing.assert_array_equal(a.states, b.states)
    assert a.diagnostics.lm_iterations == b.diagnostics.lm_iterations


def test_gtp_slam_counts_the_guess_and_reports_it(episode):
    _, problem = episode
    est = estimators.make("gtp-slam", guess="without-interactions").estimate(problem)
    warm = starting_guess(problem, "without-interactions", 100)
    d = est.diagnostics
    assert d.extra["guess"] == "without-interactions" and d.converged
    assert "guess" in d.extra["phase_times"] and d.lm_iterations > warm.lm_iterations
    assert d.wall_time >= d.extra["phase_times"]["guess"]
    assert estimators.make("gtp-slam").estimate(problem).diagnostics.extra["guess"] == "dead-reckoning"


@pytest.mark.parametrize("name", ["gtp-slam", "potential"])
def test_bad_guess_is_named(name):
    with pytest.raises(estimators.EstimatorError, match="guess='bundle'.*dead-reckoning"):
        estimators.make(name, guess="bundle")
    with pytest.raises(estimators.EstimatorError, match="plan-deviation model has its own start"):
        estimators.make(name, guess="without-interactions", model="plan-deviation")


@pytest.mark.slow
def test_the_guess_keeps_a_pass_on_the_side_the_returns_say():
    """overtaking σ 0.5, run 0 of the benchmark: from dead reckoning the faster car runs through the
    slower one and the solve sends one of them to the wrong side of the pass (metres off); from the
    minimiser without the interaction terms (the default there: the suite's game has close-range
    terms) the pass stays where the returns put it, and the estimate is still an equilibrium of the
    (start-conditioned) game."""
    log = agents.play_episode(config={"scenario": "overtaking", "noise_std": 0.5}, seed=3139112968, drivers="feedback")
    problem = log.problem()
    assert problem.game.contact and problem.game.proximity
    cold = estimators.make("gtp-slam", guess="dead-reckoning").estimate(problem)
    warm = estimators.make("gtp-slam").estimate(problem)
    assert warm.diagnostics.extra["guess"] == "without-interactions"
    ablation = estimators.make("motion-priors").estimate(problem)
    worst = lambda e: float(np.linalg.norm(e.states[..., :2] - log.states[..., :2], axis=-1).max())  # noqa: E731
    assert worst(cold) > 4.0 > 1.5 > worst(warm)
    assert rmse(warm, log)["position"] < rmse(ablation, log)["position"] < rmse(cold, log)["position"]
    game = dataclasses.replace(problem.game, initial_states=np.asarray(warm.diagnostics.extra["start_prior_means"]))
    gap = nash_gap((warm.states, warm.controls, warm.landmarks), game, measurements=problem.measurements)
    assert gap.passed, gap.gaps


def test_auto_start_method_is_newton_where_it_is_supported_else_the_fixed_point():
    assert resolve_start_method("auto", "conditional", "actual") == "newton"
    for starts, model in (("value", "actual"), ("free", "actual"), ("conditional", "plan-deviation")):
        assert resolve_start_method("auto", starts, model) == "fixed-point"
        with pytest.raises(ValueError, match=f"start_method='newton' is for.*starts={starts!r}, model={model!r}"):
            resolve_start_method("newton", starts, model)
    assert resolve_start_method("fixed-point", "conditional", "actual") == "fixed-point"
    with pytest.raises(ValueError, match="start_method must be one of auto, fixed-point, newton, got 'secant'"):
        resolve_start_method("secant", "conditional")


@pytest.mark.parametrize("name", ["gtp-slam", "potential", "motion-priors"])
def test_the_estimate_says_which_start_fit_ran(name, episode):
    """The default runs the Newton loop; ``starts="free"`` stays valid and fits nothing by the fixed
    point; naming the fixed point runs it."""
    _, problem = episode
    default = estimators.make(name).estimate(problem).diagnostics.extra
    free = estimators.make(name, starts="free").estimate(problem).diagnostics.extra
    fixed = estimators.make(name, start_method="fixed-point").estimate(problem).diagnostics.extra
    assert (default["start_method"], free["start_method"], fixed["start_method"]) == (
        "newton",
        "fixed-point",
        "fixed-point",
    )
    assert free["start_stop"] == "not-fitted" and "prediction" in fixed["phase_times"]
    assert "prediction" not in default["phase_times"]


def test_gtp_slam_inverse_passes_the_start_method_on(episode, monkeypatch):
    with pytest.raises(estimators.EstimatorError, match="start_method='newton' is for"):
        estimators.make("gtp-slam-inverse", start_method="newton", model="plan-deviation")
    assert estimators.make("gtp-slam-inverse").options["start_method"] == "auto"
    import estimators.gtp_slam_inverse as inverse

    made = []

    class Stop(Exception):
        pass

    def recording(**options):
        made.append(options)
        raise Stop

    monkeypatch.setattr(inverse, "GTPSLAM", recording)
    with pytest.raises(Stop):
        estimators.make("gtp-slam-inverse", start_method="fixed-point").estimate(episode[1])
    assert made[0]["start_method"] == "fixed-point"
