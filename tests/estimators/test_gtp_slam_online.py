"""Online GTP-SLAM (ISAM2 grown step by step, certified by IBR): the final estimate against the
batch gtp-slam, the certificate, landmarks first seen late, a vehicle that finishes early, and
a failed update."""

import dataclasses

import numpy as np
import pytest

import agents
import estimators
from estimators import EstimatorError
from estimators.online import OnlineDriver, OnlineStart, StepReturns
from gtpslam_env import dynamics
from gtpslam_env.benchmark import SPARSE_SENSING
from gtpslam_env.config import default_config
from gtpslam_env.metrics import rmse
from gtpslam_env.problem import cut_problem
from gtpslam_env.scenario import make_scenario
from gtpslam_env.solver import solve_ibr
from tests.helpers import check_measured


def _drive(log, **options):
    """Every step's OnlineEstimate and the run's result."""
    problem = log.problem()
    driver = OnlineDriver(estimators.make("gtp-slam-online", **options), OnlineStart.of_problem(problem))
    answers = [driver.update(StepReturns.of_problem(problem, k)) for k in range(problem.horizon + 1)]
    return answers, driver.result(problem)


@pytest.fixture(scope="module")
def episode():
    log = agents.play_episode(config={"noise_std": 0.05}, seed=0)
    answers, run = _drive(log)
    batch = estimators.make("gtp-slam").estimate(log.problem())
    return log, answers, run, batch


@pytest.mark.regression
@pytest.mark.slow
def test_final_estimate_matches_batch(episode):
    """Seed 0, σ 0.05: the online RMSEs within 2 % of the batch's, every state within 2 cm of it,
    the filtered trajectory (each x_k right after step k) within 30 % above the batch smoother.
    Measured (``gtp_slam_online.seed0.online_batch_filtered``): position RMSE online, batch; landmarks
    online, batch; largest state difference; filtered position RMSE."""
    log, _, run, batch = episode
    online, offline = rmse(run.estimate, log), rmse(batch, log)
    assert abs(online["position"] - offline["position"]) < 0.02 * offline["position"]
    assert abs(online["landmark"] - offline["landmark"]) < 0.02 * offline["landmark"]
    largest = float(np.abs(run.estimate.states - batch.states).max())
    assert largest < 0.02
    assert run.estimate.diagnostics.converged and not run.estimate.diagnostics.extra["failed_updates"]
    filtered = rmse(dataclasses.replace(run.estimate, states=run.filtered), log)["position"]
    assert filtered < 1.3 * offline["position"]
    errors = [online["position"], offline["position"], online["landmark"], offline["landmark"], largest, filtered]
    check_measured("gtp_slam_online.seed0.online_batch_filtered", errors)


@pytest.mark.regression
@pytest.mark.slow
def test_custom_factors_are_linearised_from_python(episode):
    """ISAM2 holds no CustomFactor: every callback evaluation is one of the Python-side
    linearisations (none from inside ISAM2, which would copy the Values each call)."""
    _, _, run, _ = episode
    for extra in run.updates:
        assert extra["custom_callbacks"] == extra["custom_linearizations"]
    steady = [u["custom_linearizations"] for u in run.updates if not u["certified"]]
    assert np.median(steady) < 40  # the step's ~6 new ones and the moved recent ones
    check_measured("gtp_slam_online.seed0.median_linearisations_per_step", float(np.median(steady)))


@pytest.mark.regression
@pytest.mark.slow
def test_certified_steps_are_equilibria(episode):
    """At every certified step IBR from ISAM2's estimate did not move it (first round below IBR's
    1 mm tolerance; the largest, measured: ``gtp_slam_online.seed0.largest_first_round_change``), and
    a fresh best-response round from the answered estimate on the problem so far moves no player
    either."""
    log, answers, _, _ = episode
    problem = log.problem()
    certified = answers[-1].extra["certified_steps"]
    assert certified == [50, 100, 150, 166]
    for k in certified:
        extra = answers[k].extra
        assert extra["certified"] and extra["ibr_converged"]
        assert extra["first_round_change"] < 1e-3
        so_far = cut_problem(problem, k)
        game = dataclasses.replace(so_far.game, initial_states=np.array(extra["start_prior_means"]))
        a = answers[k]
        check = solve_ibr(
            game, initial=(a.states, a.controls, a.landmarks), measurements=so_far.measurements, max_rounds=1
        )
        assert check.max_change < 1e-3
    assert not answers[49].extra["certified"] and "ibr_rounds" not in answers[49].extra
    first_round = max(answers[k].extra["first_round_change"] for k in certified)
    check_measured("gtp_slam_online.seed0.largest_first_round_change", first_round)


@pytest.mark.regression
@pytest.mark.slow
def test_landmarks_enter_when_first_returned(episode):
    """A landmark enters the estimate at its first return, placed near the truth by it, and
    keeps its key (the final map holds every landmark, within the batch's error of it)."""
    log, answers, run, batch = episode
    problem = log.problem()
    lm = problem.measurements.landmark_returns
    ids = problem.landmark_ids
    first = {int(ids[j]): int(lm.step[lm.landmark == j].min()) for j in range(problem.n_landmarks)}
    assert max(first.values()) > 100  # some are first seen late in the episode
    for k in (0, 30, 90, 140, problem.horizon):
        assert answers[k].landmark_ids.tolist() == sorted(j for j, s in first.items() if s <= k)
    late = max(first, key=first.get)
    k = first[late]
    at_first = answers[k].landmarks[answers[k].landmark_ids.tolist().index(late)]
    placed = float(np.hypot(*(at_first - log.landmarks[late])))
    assert placed < 1.0  # the worst of all landmarks
    check_measured("gtp_slam_online.seed0.latest_landmark_placed_off", placed)
    assert np.abs(run.estimate.landmarks - batch.landmarks).max() < 0.02


@pytest.mark.regression
@pytest.mark.slow
def test_a_finished_vehicle_stops_growing():
    """Vehicle 2 finishes at step 60 (its returns stop): its variables stop at x_60, its later
    states coast on with zero yaw rate until a certification, and the others keep growing."""
    log = agents.play_episode(config={"noise_std": 0.05, "horizon": 90}, seed=1)
    rel = log.relative_returns
    keep = ~((rel.target == 2) & (rel.step > 60))
    finish = np.array(log.finish_steps).copy()
    finish[2] = 60
    crashed = dataclasses.replace(log, relative_returns=rel.select(keep), finish_steps=finish)
    answers, run = _drive(crashed, certify_every=0)
    for k in (61, 75, 89):
        extra = answers[k].extra
        assert extra["grown_steps"] == [k, k, 60, k]
        x = answers[k].states[2]
        tail = dynamics.rollout(x[60], np.zeros(k - 60), log.nominal_game.speed[2], log.dt)
        np.testing.assert_allclose(x[60:], tail, atol=1e-9)
        assert np.all(answers[k].controls[2, 60:] == 0.0)
    batch = estimators.make("gtp-slam").estimate(crashed.problem())
    online, offline = rmse(run.estimate, crashed), rmse(batch, crashed)
    # scored on the steps driven; online is better here (the online start conditioning saw no game
    # terms past the finish): bound 5 % above the batch
    assert online["position"] < 1.05 * offline["position"]
    check_measured("gtp_slam_online.finished_vehicle.online_batch", [online["position"], offline["position"]])


@pytest.mark.slow
def test_a_failed_update_keeps_the_last_estimate():
    """An update whose ISAM2 step raises answers the last estimate extended by the prediction,
    flags it, and the next update rebuilds ISAM2 from every factor: the run ends where an
    undisturbed run does."""
    log = agents.play_episode(config={"noise_std": 0.05, "horizon": 40}, seed=2)
    problem = log.problem()
    _, clean = _drive(log)

    class Failing:
        def update(self, *args, **kwargs):
            raise RuntimeError("indeterminant linear system (injected)")

    est = estimators.make("gtp-slam-online")
    driver = OnlineDriver(est, OnlineStart.of_problem(problem))
    for k in range(20):
        before = driver.update(StepReturns.of_problem(problem, k))
    est._isam.isam = Failing()  # the gtsam.ISAM2 inside (gtpslam_env.solver.isam)
    failed = driver.update(StepReturns.of_problem(problem, 20))
    assert not failed.converged and "injected" in failed.extra["failure"]
    np.testing.assert_array_equal(failed.states[:, :20], before.states)
    np.testing.assert_array_equal(failed.landmarks[: len(before.landmarks)], before.landmarks)
    g = problem.game
    predicted = dynamics.step(before.states[:, 19], before.controls[:, 18], g.speed, g.dt)
    np.testing.assert_allclose(failed.states[:, 20], predicted, atol=1e-12)
    for k in range(21, problem.horizon + 1):
        answer = driver.update(StepReturns.of_problem(problem, k))
        assert answer.converged
    run = driver.result(problem)
    assert run.estimate.diagnostics.extra["failed_updates"] == [20]
    assert np.abs(run.estimate.states - clean.estimate.states).max() < 1e-3


@pytest.mark.slow
def test_options_and_order_are_checked():
    with pytest.raises(EstimatorError, match="certify_every"):
        estimators.make("gtp-slam-online", certify_every=-1)
    with pytest.raises(EstimatorError, match="no option"):
        estimators.make("gtp-slam-online", horizon=3)
    est = estimators.make("gtp-slam-online", order=[0, 0, 1, 2])
    log = agents.play_episode(config={"noise_std": 0.05, "horizon": 5}, seed=0)
    with pytest.raises(EstimatorError, match="permutation"):
        est.start(OnlineStart.of_problem(log.problem()))
    with pytest.raises(EstimatorError, match="no step"):
        estimators.make("gtp-slam-online").current()


@pytest.mark.slow
def test_finish_after_follows_the_sensing_config():
    # with a limited vehicle sensing range vehicles leave and re-enter view: going unreturned is not finishing
    config = {"noise_std": 0.1, "horizon": 80, "vehicle_sensing_range": 20.0}
    log = agents.play_episode(config=config, seed=0)  # one driver leaves view and comes back
    scenario = make_scenario(log.config, log.seed)
    assert OnlineStart.of_problem(log.problem(), scenario).vehicles_always_in_view is False
    assert OnlineStart.of_problem(log.problem(), make_scenario(default_config(), 0)).vehicles_always_in_view is True
    auto = estimators.run("gtp-slam-online", log).online
    assert auto.updates[-1]["dropped_returns"] == 0
    # the rule that suits full sensing drops the returns of a vehicle back in view
    once = estimators.run(estimators.make("gtp-slam-online", finish_after=1), log).online
    assert once.updates[-1]["dropped_returns"] > 0
    never = estimators.run(estimators.make("gtp-slam-online", finish_after=None), log).online
    np.testing.assert_array_equal(auto.estimate.states, never.estimate.states)
    with pytest.raises(EstimatorError, match="finish_after"):
        estimators.make("gtp-slam-online", finish_after=0)


@pytest.mark.regression
@pytest.mark.slow
def test_sparse_sensing_final_estimate_matches_batch():
    # vehicles nothing measures: ISAM2's polish does not converge, so the last step falls back to the
    # batch's start fixed point (warm). Seed 0, 60 steps, σ 0.5 (before the fallback online was 1.218 m,
    # 1.56 m off the batch)
    # (the batch whose fixed point the fallback runs: start_method="fixed-point"; the default batch's Newton
    # loop stops elsewhere where vehicles go unseen, by centimetres)
    log = agents.play_episode(config={"noise_std": 0.5, "horizon": 60, **SPARSE_SENSING}, seed=0)
    batch = estimators.make("gtp-slam", start_method="fixed-point").estimate(log.problem())
    run = estimators.run("gtp-slam-online", log).online
    assert run.updates[-1]["start_fallback"] is True
    largest = float(np.abs(run.estimate.states[..., :2] - batch.states[..., :2]).max())
    assert largest < 0.05
    online, offline = rmse(run.estimate, log)["position"], rmse(batch, log)["position"]
    assert abs(online - offline) < 0.02 * offline
    check_measured("gtp_slam_online.sparse_sensing.online_batch_largest_difference", [online, offline, largest])
