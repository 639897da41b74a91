"""The online estimator interface (estimators.online): online runs through estimators.run, the
driver's checks of the returns, the filtered trajectory, the registry's online entries and
third-party online plugins."""

from __future__ import annotations

import dataclasses
import sys
from functools import cache

import numpy as np
import pytest

import agents
import estimators
from estimators import EstimatorError, OnlineEstimate, OnlineInputError, OnlineStart, StepReturns
from estimators.online import OnlineDriver
from gtpslam_env import dynamics
from gtpslam_env.config import validate_config
from gtpslam_env.log import EpisodeLog
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns
from gtpslam_env.problem import cut_problem
from gtpslam_env.recorder import draw_odometry
from gtpslam_env.scenario import make_scenario
from tests.helpers import run_parallel


def run_online(estimator, log):
    """The online run of ``estimator`` (a name or an object) on ``log``, through estimators.run."""
    run = estimators.run(estimator, log)
    assert run.kind == "online" and run.online.estimate is run.estimate
    return run.online


@cache
def episode(noise: float = 0.05, horizon: int = 40, **config) -> EpisodeLog:
    return agents.play_episode(config={"noise_std": noise, "horizon": horizon, **config}, seed=2)


class Smoothing:
    """A third-party online estimator: dead reckoning from the known start, whose every answer
    also moves the whole past by the step (so the filtered row k differs from the final one)."""

    def __init__(self, shift: float = 0.01) -> None:
        self.shift = shift

    def start(self, start: OnlineStart) -> None:
        g = start.game
        self.start_info = start
        self.states = dynamics.rollout(g.initial_states, np.zeros((g.n_players, g.horizon)), g.speed, g.dt)
        self.seen: set[int] = set()
        self.last = None

    def update(self, returns: StepReturns) -> OnlineEstimate:
        k = returns.step
        self.seen.update(int(j) for j in returns.landmarks.landmark)
        states = self.states[:, : k + 1].copy()
        states[..., 1] += self.shift * k  # the whole past moves with each step
        ids = np.array(sorted(self.seen), dtype=np.int64)
        n = self.start_info.n_players
        self.last = OnlineEstimate(k, states, np.zeros((n, k)), ids, np.zeros((len(ids), 2)), extra={"k": k})
        return self.last

    def current(self) -> OnlineEstimate:
        return self.last


# --- online runs -----------------------------------------------------------------------------


@pytest.mark.slow
def test_an_online_run_has_shapes_latencies_and_the_final_estimate():
    log = episode()
    problem = log.problem()
    n, k = problem.n_players, problem.horizon
    run = run_online(Smoothing(), log)
    assert run.estimate.states.shape == (n, k + 1, 3) and run.estimate.controls.shape == (n, k)
    assert run.estimate.landmarks.shape == (problem.n_landmarks, 2)
    assert run.filtered.shape == (n, k + 1, 3) and np.all(np.isfinite(run.filtered))
    assert run.latencies.shape == (k + 1,) and np.all(run.latencies > 0)
    assert run.cpu_latencies.shape == (k + 1,) and np.all(run.cpu_latencies >= 0) and run.start_wall >= 0
    assert [u["k"] for u in run.updates] == list(range(k + 1))
    d = run.estimate.diagnostics
    assert d.converged and d.extra["failed_updates"] == []
    assert d.wall_time == pytest.approx(run.latencies.sum())
    assert d.extra["final_k"] == k


@pytest.mark.slow
def test_filtered_row_k_is_the_estimate_available_at_step_k():
    log = episode()
    problem = log.problem()
    driver = OnlineDriver(Smoothing(), OnlineStart.of_problem(problem))
    answers = [driver.update(StepReturns.of_problem(problem, k)).states.copy() for k in range(problem.horizon + 1)]
    run = driver.result(problem)
    for k, states in enumerate(answers):
        np.testing.assert_array_equal(run.filtered[:, k], states[:, k])
    # The past moved after it was filtered: row k of the final estimate is not row k of the filtered one.
    assert not np.allclose(run.filtered[:, 1:-1], run.estimate.states[:, 1:-1])
    np.testing.assert_array_equal(run.filtered[:, -1], run.estimate.states[:, -1])


@pytest.mark.slow
def test_step_returns_of_a_problem_hold_exactly_its_returns():
    problem = episode().problem()
    steps = [StepReturns.of_problem(problem, k) for k in range(problem.horizon + 1)]
    obs = problem.measurements
    assert sum(len(s.landmarks) for s in steps) == len(obs.landmark_returns)
    assert sum(len(s.vehicles) for s in steps) == len(obs.relative_returns)
    seen = np.unique(np.concatenate([s.landmarks.landmark for s in steps]))
    np.testing.assert_array_equal(seen, problem.landmark_ids)  # keyed by the log's ids


@pytest.mark.slow
def test_an_online_run_rejects_a_wrong_answer():
    log = episode()

    class WrongStep(Smoothing):
        def update(self, returns):
            answer = super().update(returns)
            return dataclasses.replace(answer, step=answer.step + 1, states=answer.states)

    with pytest.raises(EstimatorError, match="states has shape"):
        run_online(WrongStep(), log)

    class Lags(Smoothing):
        def update(self, returns):
            previous = self.last
            answer = super().update(returns)
            return answer if previous is None else previous  # the estimate of the step before

    with pytest.raises(EstimatorError, match="answered step 1 with an estimate of step 0"):
        run_online(Lags(), log)

    class Forgets(Smoothing):
        def update(self, returns):
            answer = super().update(returns)
            return dataclasses.replace(answer, landmark_ids=answer.landmark_ids[:0], landmarks=np.zeros((0, 2)))

    with pytest.raises(EstimatorError, match="the problem's are"):
        run_online(Forgets(), log)


# --- bad input ------------------------------------------------------------------------------


@pytest.fixture
def driver():
    problem = episode().problem()
    d = OnlineDriver(Smoothing(), OnlineStart.of_problem(problem))
    for k in range(3):
        d.update(StepReturns.of_problem(problem, k))
    return d, problem


def _with_vehicle_target(returns: StepReturns, target: int) -> StepReturns:
    v = returns.vehicles
    rel = RelativeReturns(v.step, v.observer, np.full_like(v.target, target), v.values, v.std)
    return dataclasses.replace(returns, vehicles=rel)


def test_a_return_of_an_unknown_vehicle_raises_naming_the_step(driver):
    d, problem = driver
    returns = StepReturns.of_problem(problem, 3)
    assert len(returns.vehicles)
    for target in (problem.n_players, -1, problem.observer):
        with pytest.raises(OnlineInputError, match=r"step 3: inter-vehicle returns of unknown vehicle"):
            d.update(_with_vehicle_target(returns, target))
    d.update(returns)  # the rejected returns changed nothing: the right ones are still taken


def test_a_negative_landmark_id_raises_naming_the_step(driver):
    d, problem = driver
    returns = StepReturns.of_problem(problem, 3)
    lm = returns.landmarks
    assert len(lm)
    bad = LandmarkReturns(lm.step, lm.observer, lm.landmark - 1000, lm.values, lm.std)
    with pytest.raises(OnlineInputError, match=r"step 3: landmark returns of negative landmark id"):
        d.update(dataclasses.replace(returns, landmarks=bad))


def test_a_step_out_of_order_raises_naming_it(driver):
    d, problem = driver
    for k in (2, 4, 0):
        with pytest.raises(OnlineInputError, match=rf"returns of step {k} arrived out of order: expected step 3"):
            d.update(StepReturns.of_problem(problem, k))
    returns = StepReturns.of_problem(problem, 3)
    lm = returns.landmarks
    shifted = LandmarkReturns(lm.step + 1, lm.observer, lm.landmark, lm.values, lm.std)
    with pytest.raises(OnlineInputError, match=r"step 3: landmark returns carry step\(s\) \[4\], expected 3"):
        d.update(dataclasses.replace(returns, landmarks=shifted))


def test_a_nan_value_raises_naming_the_step(driver):
    d, problem = driver
    returns = StepReturns.of_problem(problem, 3)
    lm = returns.landmarks
    values = lm.values.copy()
    values[0, 1] = np.nan
    with pytest.raises(OnlineInputError, match=r"step 3: landmark returns hold non-finite values"):
        d.update(
            dataclasses.replace(returns, landmarks=LandmarkReturns(lm.step, lm.observer, lm.landmark, values, lm.std))
        )
    v = returns.vehicles
    vv = v.values.copy()
    vv[0, 0] = np.inf
    with pytest.raises(OnlineInputError, match=r"step 3: inter-vehicle returns hold non-finite values"):
        d.update(dataclasses.replace(returns, vehicles=RelativeReturns(v.step, v.observer, v.target, vv, v.std)))
    with pytest.raises(OnlineInputError, match=r"update\(\) takes StepReturns"):
        d.update(problem)


def test_returns_after_the_last_step_raise():
    problem = episode().problem()
    d = OnlineDriver(Smoothing(), OnlineStart.of_problem(problem))
    for k in range(problem.horizon + 1):
        d.update(StepReturns.of_problem(problem, k))
    late = StepReturns.of_problem(problem, problem.horizon)
    with pytest.raises(OnlineInputError, match=rf"step {problem.horizon + 1}|out of order"):
        d.update(dataclasses.replace(late, step=problem.horizon + 1))


# --- cut problems ---------------------------------------------------------------------------


@pytest.mark.slow
def test_cut_problem_is_the_problem_of_the_log_cut_at_that_step():
    log = episode(ego_odometry_std=0.01)
    k = 17
    lm = log.landmark_returns.select(log.landmark_returns.step <= k)
    rel = log.relative_returns.select(log.relative_returns.step <= k)
    short = EpisodeLog.from_episode(
        config=log.config,
        seed=log.seed,
        states=log.states[:, : k + 1],
        controls=log.controls[:, :k],
        landmarks=log.landmarks,
        landmark_kinds=log.landmark_kinds,
        landmark_returns=lm,
        relative_returns=rel,
        true_game=log.true_game,
        nominal_game=log.nominal_game,
        finish_steps=np.minimum(log.finish_steps, k),
        odometry=draw_odometry(log.config, log.seed, log.controls[:, :k], np.minimum(log.finish_steps, k)),
    )
    expected, cut = short.problem(), cut_problem(log.problem(), k)
    assert cut.n_landmarks == expected.n_landmarks < log.problem().n_landmarks
    for name in ("landmark_ids", "landmark_kinds", "last_sensed_steps"):
        np.testing.assert_array_equal(getattr(cut, name), getattr(expected, name))
    np.testing.assert_array_equal(cut.game.lane_targets, expected.game.lane_targets)
    for part in ("landmark_returns", "relative_returns", "odometry"):
        a, b = getattr(cut.measurements, part), getattr(expected.measurements, part)
        for f in dataclasses.fields(a):
            np.testing.assert_array_equal(getattr(a, f.name), getattr(b, f.name))
    assert len(cut.measurements.odometry) == k
    with pytest.raises(ValueError, match="cannot cut"):
        cut_problem(log.problem(), log.steps + 1)


# --- the registry's online entries and plugins -----------------------------------------------

PLUGIN = '''
import numpy as np
from estimators import OnlineEstimate


class Still:
    """Every vehicle stays at its initial state."""

    def __init__(self, scale=1.0):
        self.scale = scale

    def start(self, start):
        self.game, self.n, self.last = start.game, start.n_players, None
        self.seen = set()

    def update(self, returns):
        k = returns.step
        self.seen.update(int(j) for j in returns.landmarks.landmark)
        states = np.repeat(self.game.initial_states[:, None, :], k + 1, axis=1) * self.scale
        ids = np.array(sorted(self.seen), dtype=np.int64)
        self.last = OnlineEstimate(k, states, np.zeros((self.n, k)), ids, np.zeros((len(ids), 2)))
        return self.last

    def current(self):
        return self.last


class Lacking:
    def start(self, start):
        pass
'''


def _install(tmp_path, monkeypatch, group: str) -> None:
    """Install the online plugins the way pip does: a dist-info with entry_points.txt on sys.path."""
    dist = tmp_path / "gtpslam_still-0.1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: gtpslam-still\nVersion: 0.1.0\n")
    (dist / "entry_points.txt").write_text(
        f"[{group}]\nstill = still_online:Still\nlacking = still_online:Lacking\n"
        "broken-online = no_such_module_here:Thing\n"
    )
    (tmp_path / "still_online.py").write_text(PLUGIN)
    monkeypatch.syspath_prepend(str(tmp_path))


@pytest.fixture
def online_plugins(tmp_path, monkeypatch):
    """Online plugins registered under the one entry-point group, gtpslam_env.estimators."""
    _install(tmp_path, monkeypatch, estimators.ENTRY_POINT_GROUP)
    yield
    sys.modules.pop("still_online", None)


@pytest.mark.slow
def test_a_third_party_online_plugin_runs_through_estimators_run(online_plugins):
    assert estimators.names(kind="online")[:2] == ["gtp-slam-online", "bundle-adjustment-online"]
    assert "still" in estimators.names(kind="online") and "still" not in estimators.names(kind="batch")
    assert "lacking" not in estimators.names(kind="online")  # it is no estimator of either kind
    assert estimators.kind_of("still") == "online" and estimators.kind_of("gtp-slam") == "batch"
    est = estimators.make("still", scale=1.0)
    assert est.name == "still" and est.options == {}
    log = episode()
    run = run_online("still", log)
    np.testing.assert_array_equal(run.estimate.states[:, -1], log.problem().game.initial_states)
    assert run.latencies.shape == (log.steps + 1,)


def test_the_old_online_group_is_read_with_a_deprecation_warning(tmp_path, monkeypatch):
    _install(tmp_path, monkeypatch, estimators.DEPRECATED_ONLINE_GROUP)
    try:
        with pytest.warns(DeprecationWarning, match="gtpslam_env.online_estimators.*deprecated"):
            assert "still" in estimators.names(kind="online")
        with pytest.warns(DeprecationWarning):
            run = run_online("still", episode())
        assert run.latencies.shape == (episode().steps + 1,)
    finally:
        sys.modules.pop("still_online", None)


@pytest.mark.slow
def test_online_registry_errors_name_the_problem(online_plugins):
    with pytest.raises(EstimatorError, match=r"unknown estimator 'nope'; available: gtp-slam, .*gtp-slam-online"):
        estimators.make("nope")
    with pytest.raises(EstimatorError, match=r"'still' does not take the options colour"):
        estimators.make("still", colour="red")
    with pytest.raises(EstimatorError, match=r"'lacking': Lacking has no callable update"):
        estimators.make("lacking")
    with pytest.raises(EstimatorError, match=r"'broken-online' \(no_such_module_here:Thing\) failed to load"):
        estimators.make("broken-online")
    with pytest.raises(EstimatorError, match=r"has no option 'colour'"):
        estimators.make("bundle-adjustment-online", colour="red")
    with pytest.raises(EstimatorError, match=r"estimator 'gtp-slam-online' has no option 'colour'"):
        estimators.make("gtp-slam-online:colour=red")


# --- gtpslam speed online -------------------------------------------------------------------


@pytest.mark.slow
def test_speed_online_prints_its_table_and_skips_what_does_not_load(capsys):
    from gtpslam_env.speed.online import main

    argv = ["--horizon", "12", "--repeats", "1", "--estimators", "bundle-adjustment-online", "no-such-online"]
    assert main([*argv, "--accuracy", "--seeds", "1", "--accuracy-noise", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "no-such-online: skipped, it does not load" in out
    assert "bundle-adjustment-online  (batch counterpart: bundle-adjustment)" in out
    assert "per-step update [wall]: median" in out and "per-step update [ cpu]: median" in out
    rows = [line.split() for line in out.splitlines() if line.strip().split(" ")[0] in {"3", "6", "9", "12"}]
    assert [int(r[0]) for r in rows] == [3, 6, 9, 12]  # the batch re-solves at K/4, K/2, 3K/4, K
    assert all(float(r[3]) > 0 for r in rows)  # a figure, not a timed test: see `gtpslam speed online`
    assert "whole episode online (start + every update)" in out
    accuracy = [line for line in out.splitlines() if line.strip().startswith("0.50 bundle-adjustment-online")]
    assert len(accuracy) == 1 and float(accuracy[0].split()[5]) == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("scenario", ["overtaking", "merge", "ring"])
def test_the_online_start_of_a_traffic_road_holds_the_whole_horizons_road_terms(scenario):
    # regression: the lane targets of the whole horizon came with the road limits of the problem's steps only,
    # so an online estimator could not start on a road with traffic terms
    config = validate_config({"scenario": scenario, "horizon": 12, "opponent": "lane-keeping"})
    sc = make_scenario(config, seed=0)
    _, log = run_parallel(config, seed=0)
    start = OnlineStart.of_problem(cut_problem(log.problem(), 0), sc)
    shape = sc.nominal_game.lane_targets.shape
    assert start.game.lane_targets.shape == shape
    for name in ("road_low", "road_high", "road_frames", "control_ref"):
        expected = getattr(sc.nominal_game, name)
        if expected is None:
            assert getattr(start.game, name) is None
        else:
            np.testing.assert_array_equal(getattr(start.game, name), expected)
