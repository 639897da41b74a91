"""bundle-adjustment-online: the batch BA objective grown step by step in ISAM2. Its final
estimate against the batch BA on the same episode, its estimate at step k against the batch
BA of the problem cut at k, the paths (free ego start, returns of one vehicle several times
at a step, a vehicle that stops being returned, known starts with odometry), landmark keys,
the relinearisation diagnostics, a failed update, and its options."""

from __future__ import annotations

import dataclasses
from functools import cache

import numpy as np
import pytest

import agents
import estimators
from estimators import EstimatorError, OnlineStart, StepReturns
from estimators.bundle_adjustment_online import BundleAdjustmentOnline
from estimators.online import OnlineDriver
from gtpslam_env import dynamics
from gtpslam_env.log import Problem
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns
from gtpslam_env.metrics import rmse
from gtpslam_env.problem import cut_problem
from tests.helpers import check_measured


@cache
def episode(noise: float, horizon: int | None = 60, seed: int = 1, **config):
    return agents.play_episode(config={"noise_std": noise, "horizon": horizon, **config}, seed=seed)


_BATCH: dict[int, tuple] = {}


def batch(problem: Problem):
    """The batch bundle adjustment of ``problem`` (solved once per problem object)."""
    if id(problem) not in _BATCH:
        _BATCH[id(problem)] = (problem, estimators.make("bundle-adjustment").estimate(problem))
    return _BATCH[id(problem)][1]


def online(problem: Problem, **options):
    """Every step's answer and the driver's result."""
    driver = OnlineDriver(BundleAdjustmentOnline(**options), OnlineStart.of_problem(problem))
    answers = [driver.update(StepReturns.of_problem(problem, k)) for k in range(problem.horizon + 1)]
    return answers, driver.result(problem)


def largest_difference(a, b) -> tuple[float, float]:
    """Largest position difference [m] of the trajectories, and of the landmarks."""
    d = np.hypot(*(a.states[..., :2] - b.states[..., :2]).transpose(2, 0, 1))
    return float(d.max()), float(np.hypot(*(a.landmarks - b.landmarks).T).max())


# --- accuracy against the batch bundle adjustment ----------------------------------------------


@pytest.mark.parametrize("noise", [0.05, 0.5])
@pytest.mark.regression
@pytest.mark.slow
def test_final_estimate_matches_batch_bundle_adjustment(noise):
    log = episode(noise, horizon=None, seed=0)  # the default scenario, K = 166
    problem = log.problem()
    _, run = online(problem)
    ours, theirs = rmse(run.estimate, log), rmse(batch(problem), log)
    # Seed 0: the online RMSEs are within 0.1 % of the batch's; 1 % leaves a 10x margin (the issue asks
    # for 10 %).
    for key in ("position", "landmark", "ego_position"):
        assert ours[key] == pytest.approx(theirs[key], rel=0.01), key
    # largest differences, vehicles and landmarks: millimetres, against errors of ~0.5 m
    veh, lm = largest_difference(run.estimate, batch(problem))
    assert veh < 0.03 and lm < 0.03
    errors = [ours["position"], ours["landmark"], ours["ego_position"], veh, lm]
    check_measured(f"bundle_adjustment_online.sigma{noise}.rmse_and_largest_difference", errors)
    assert run.estimate.diagnostics.converged and run.estimate.diagnostics.extra["failed_updates"] == []


@pytest.mark.regression
@pytest.mark.slow
def test_estimate_at_step_k_matches_batch_of_the_problem_cut_at_k():
    problem = episode(0.5).problem()
    answers, _ = online(problem)
    largest = [0.0, 0.0]
    for k in (10, 30, 45):
        cut = cut_problem(problem, k)
        np.testing.assert_array_equal(answers[k].landmark_ids, cut.landmark_ids)
        veh, lm = largest_difference(answers[k], batch(cut))
        # millimetres to centimetres, against errors of ~0.5-0.8 m: ISAM2 takes one relinearisation
        # step per update, so mid-episode it is not converged.
        assert veh < 0.05 and lm < 0.08, (k, veh, lm)
        largest = np.maximum(largest, [veh, lm])
    check_measured("bundle_adjustment_online.cut_at_k.largest_difference", largest.tolist())


@pytest.mark.regression
@pytest.mark.slow
def test_filtered_trajectory_is_each_steps_own_estimate_and_close_to_the_final():
    log = episode(0.5)
    answers, run = online(log.problem())
    for k in (0, 1, 20, log.steps):
        np.testing.assert_array_equal(run.filtered[:, k], answers[k].states[:, k])
    filtered = rmse(dataclasses.replace(run.estimate, states=run.filtered), log)["position"]
    final = rmse(run.estimate, log)["position"]
    # The filtered estimate has seen no later return; here it is about as good (at seed 0, K = 166,
    # 4 % worse when first measured).
    assert 0.8 * final < filtered < 1.3 * final
    check_measured("bundle_adjustment_online.seed1.filtered_and_final", [filtered, final])


@pytest.mark.parametrize(
    "variant",
    ["free ego start", "a vehicle returned twice at some steps", "a vehicle no longer returned", "known starts"],
)
@pytest.mark.regression
@pytest.mark.slow
def test_every_path_matches_batch(variant):
    problem = episode(0.5).problem()
    obs, rel = problem.measurements, problem.measurements.relative_returns
    if variant == "free ego start":
        std = problem.game.initial_std.copy()
        std[problem.observer] = [0.5, 0.1, 0.01]
        problem = dataclasses.replace(problem, game=dataclasses.replace(problem.game, initial_std=std))
    elif variant == "a vehicle returned twice at some steps":
        dup = rel.select((rel.step % 7 == 3) & (rel.target == 2))
        dup = RelativeReturns(dup.step, dup.observer, dup.target, dup.values + 0.3, 2 * dup.std)
        both = RelativeReturns(*(np.concatenate([getattr(rel, f), getattr(dup, f)]) for f in _FIELDS))
        both = both.select(np.argsort(both.step, kind="stable"))
        problem = dataclasses.replace(problem, measurements=dataclasses.replace(obs, relative_returns=both))
    elif variant == "a vehicle no longer returned":  # as a vehicle that finished (crashed) at step 25
        rel = rel.select(~((rel.target == 2) & (rel.step > 25)))
        problem = dataclasses.replace(problem, measurements=dataclasses.replace(obs, relative_returns=rel))
    else:
        problem = episode(0.5, known_initial_states="all", ego_odometry_std=0.01).problem()
        assert len(problem.measurements.odometry) == problem.horizon
    answers, run = online(problem)
    veh, lm = largest_difference(run.estimate, batch(problem))
    assert veh < 0.03 and lm < 0.05, (veh, lm)  # millimetres
    check_measured(f"bundle_adjustment_online.{variant.replace(' ', '_')}.largest_difference", [veh, lm])
    variables = [a.extra["variables"] for a in answers]
    if variant == "a vehicle returned twice at some steps":
        # Twice-returned positions are ISAM2 variables (Point2); once-returned ones are not.
        assert variables[-1] - variables[-2] == 2 and variables[3] - variables[2] == 3


_FIELDS = ("step", "observer", "target", "values", "std")


# --- landmarks, diagnostics --------------------------------------------------------------------


@pytest.mark.slow
def test_landmarks_enter_at_their_first_return_and_keep_their_keys():
    problem = episode(0.05).problem()
    answers, _ = online(problem)
    lm = problem.measurements.landmark_returns
    ids = problem.landmark_ids[lm.landmark]
    for k in (0, 5, 30, problem.horizon):
        np.testing.assert_array_equal(answers[k].landmark_ids, np.unique(ids[lm.step <= k]))
    # A landmark re-observed stays one variable: the variable count grows only by new landmarks.
    new_landmarks = np.diff([len(a.landmark_ids) for a in answers])
    vehicles = [len(StepReturns.of_problem(problem, k).vehicles) for k in range(1, problem.horizon + 1)]
    grown = np.diff([a.extra["variables"] for a in answers])
    np.testing.assert_array_equal(grown, 2 + new_landmarks)  # x_k, u_{k-1}, new landmarks
    assert all(v == 3 for v in vehicles)  # ... while three vehicles are returned every step


@pytest.mark.regression
@pytest.mark.slow
def test_relinearisation_diagnostics():
    answers, run = online(episode(0.05).problem())
    for a in answers[1:-1]:
        # A new dynamics step is linearised every update (one CustomFactor), more when ISAM2 relinearises.
        assert a.extra["custom_linearizations"] >= 1 and a.extra["new_factors"] >= 4
    # Incremental: late updates re-eliminate a few variables, not the whole problem (~10 % of them).
    late = answers[-10:-1]
    assert all(a.extra["variables_reeliminated"] < 0.25 * a.extra["variables"] for a in late)
    counts = np.array([a.extra["custom_linearizations"] for a in answers])
    assert np.median(counts) <= 3  # relinearisations are rare at the default thresholds
    most = max(a.extra["variables_reeliminated"] for a in late)
    check_measured("bundle_adjustment_online.late_reeliminated_and_median_linearisations", [most, np.median(counts)])
    assert run.estimate.diagnostics.extra["final_closing_updates"] >= 1
    assert answers[-1].extra["factors"] > answers[10].extra["factors"]


@pytest.mark.parametrize("lag", [None, 2.0])
@pytest.mark.regression
@pytest.mark.slow
def test_a_failed_update_keeps_the_last_estimate_predicts_and_goes_on(lag):
    problem = episode(0.05).problem()
    est = BundleAdjustmentOnline(lag=lag)
    driver = OnlineDriver(est, OnlineStart.of_problem(problem))
    answers = []
    for k in range(problem.horizon + 1):
        returns = StepReturns.of_problem(problem, k)
        if k == 20:  # a return at range 0: its landmark sits on the ego, the linear system is singular
            lm = returns.landmarks
            bad = LandmarkReturns(
                np.r_[lm.step, 20], np.r_[lm.observer, lm.observer[0]], np.r_[lm.landmark, 999],
                np.r_[lm.values, [[0.0, 0.0]]], np.r_[lm.std, lm.std[:1]],
            )  # fmt: skip
            returns = dataclasses.replace(returns, landmarks=bad)
        answers.append(driver.update(returns))
    failed = answers[20]
    assert not failed.converged and "step 20" in failed.extra["failure"]
    assert failed.extra["dropped_returns"] == len(StepReturns.of_problem(problem, 20).landmarks) + 1 + 3
    # The last estimate, kept (non-ego headings near step 20 are re-derived from the track that now ends at 20).
    np.testing.assert_array_equal(failed.states[:, :20, :2], answers[19].states[:, :20, :2])
    np.testing.assert_array_equal(failed.states[0], np.vstack([answers[19].states[0], failed.states[0, 20]]))
    g = problem.game
    predicted = dynamics.step(answers[19].states[0, 19], answers[19].controls[0, 18], g.speed[0], g.dt)
    np.testing.assert_allclose(failed.states[0, 20], predicted)  # ... extended by the prediction
    previous = np.isin(failed.landmark_ids, answers[19].landmark_ids)
    np.testing.assert_array_equal(failed.landmarks[previous], answers[19].landmarks)
    assert np.all(np.isfinite(failed.states))
    assert all(a.converged for a in answers[21:])
    assert est.current() is answers[-1]
    good = online(problem, lag=lag)[1].estimate
    final = answers[-1]
    veh = np.hypot(*(final.states[..., :2] - good.states[..., :2]).transpose(2, 0, 1)).max()
    assert veh < 0.1  # one step's returns lost: the rest of the episode is estimated as before (centimetres)
    check_measured(f"bundle_adjustment_online.failed_update.lag{lag}.largest_difference", float(veh))


@pytest.mark.slow
def test_options_are_checked():
    with pytest.raises(EstimatorError, match="relinearize_heading must be a positive number"):
        BundleAdjustmentOnline(relinearize_heading=0.0)
    with pytest.raises(EstimatorError, match="option heading_window='3' is invalid"):
        BundleAdjustmentOnline(heading_window="3")
    with pytest.raises(EstimatorError, match="heading_window, relinearize_skip must be >= 1"):
        BundleAdjustmentOnline(relinearize_skip=0)
    with pytest.raises(EstimatorError, match="current\\(\\) before the first update"):
        est = BundleAdjustmentOnline()
        est.start(OnlineStart.of_problem(episode(0.05).problem()))
        est.current()
    assert BundleAdjustmentOnline().options["lag"] is None


# --- fixed-lag smoothing -----------------------------------------------------------------------


@pytest.mark.parametrize("lag", [1.0, 4.0])
@pytest.mark.regression
@pytest.mark.slow
def test_fixed_lag_smoothing_keeps_a_bounded_window_and_stays_close_to_batch(lag):
    log = episode(0.5)
    problem = log.problem()
    answers, run = online(problem, lag=lag)
    window = np.array([a.extra["window_variables"] for a in answers])
    steps = lag / problem.game.dt + 1
    # x_k and u_k of the last lag/dt + 1 steps, and the landmarks seen in that time
    assert window.max() <= 2 * steps + 15
    check_measured(f"bundle_adjustment_online.lag{lag}.largest_window", int(window.max()), kind="equal")
    assert answers[-1].extra["variables"] > 2 * window.max()  # the marginalised variables left the window
    np.testing.assert_array_equal(run.estimate.landmarks.shape, (problem.n_landmarks, 2))
    ours, theirs = rmse(run.estimate, log), rmse(batch(problem), log)
    # Within a few % of the batch (a landmark re-observed within the lag keeps its key and its information;
    # one seen again later starts afresh from its estimate).
    assert ours["position"] == pytest.approx(theirs["position"], rel=0.1)
    assert ours["landmark"] == pytest.approx(theirs["landmark"], rel=0.1)
    check_measured(f"bundle_adjustment_online.lag{lag}.rmse", [ours["position"], ours["landmark"]])
    assert all(a.converged for a in answers)


def test_fixed_lag_option_is_checked():
    with pytest.raises(EstimatorError, match="lag must be a positive number of seconds or None"):
        BundleAdjustmentOnline(lag=-1.0)


@pytest.mark.regression
@pytest.mark.slow
def test_when_isam2_keeps_failing_every_later_step_is_predicted_and_the_episode_ends():
    log = episode(0.05)
    problem = log.problem()
    est = BundleAdjustmentOnline()
    apply = est._apply

    def failing_from_step_20(step, k):  # ISAM2 failing for good (the rebuild too)
        if k >= 20 or len(est._history) >= 20:
            raise RuntimeError("Indeterminate linear system detected (simulated)")
        return apply(step, k)

    est._apply = failing_from_step_20
    driver = OnlineDriver(est, OnlineStart.of_problem(problem))
    answers = [driver.update(StepReturns.of_problem(problem, k)) for k in range(problem.horizon + 1)]
    assert all(a.converged for a in answers[:20]) and not any(a.converged for a in answers[20:])
    assert "rebuild_failure" in answers[20].extra and "estimation stopped at step 20" in answers[-1].extra["failure"]
    run = driver.result(problem)  # the episode ends with every landmark seen, placed from the predicted poses
    assert run.estimate.diagnostics.extra["failed_updates"] == list(range(20, problem.horizon + 1))
    g = problem.game
    for k in (20, 40, problem.horizon):  # dead reckoning from the last estimate with its last control
        expected = dynamics.step(answers[k - 1].states[0, k - 1], answers[19].controls[0, 18], g.speed[0], g.dt)
        np.testing.assert_allclose(answers[k].states[0, k], expected)
    # Dead reckoning for 40 of 60 steps: finite, metres, not a fit (a tenth of that when estimating).
    position = rmse(run.estimate, log)["position"]
    assert 0.5 < position < 5.0
    check_measured("bundle_adjustment_online.failing_from_step20.position_rmse", position, kind="within")
