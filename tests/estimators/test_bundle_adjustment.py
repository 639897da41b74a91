"""The bundle-adjustment baseline on synthetic episodes (no environment): accuracy at low
and high noise, the point factor's Jacobians, cost == 2·graph.error + const, filling of
unobserved steps (that it never reads the ground truth: tests/estimators/test_no_truth.py)."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

import estimators
from estimators.base import EstimatorError
from estimators.bundle_adjustment import (
    BundleAdjustment,
    build_bundle_adjustment,
    fill_positions,
    headings_from_track,
)
from estimators.initial import initial_guess
from gtpslam_env import sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.config import validate_config
from gtpslam_env.log import EpisodeLog
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns
from gtpslam_env.metrics import rmse
from gtpslam_env.noise import SensorNoise, gaussian
from gtpslam_env.scenario import make_scenario
from gtpslam_env.solver import solve_ibr
from gtpslam_env.solver.point_factors import PointRelativeTerm
from gtpslam_env.solver.variables import Layout, position_key, state_key
from tests.helpers import analytic_jacobians, check_measured, numerical_jacobians

# --- synthetic episodes -------------------------------------------------------------------

_TRUTH: dict = {}


def _truth(known: str = "ego"):
    """Scenario and ground truth (the true game's IBR equilibrium; no process noise)."""
    if known not in _TRUTH:
        config = validate_config({"known_initial_states": known})
        scenario = make_scenario(config, seed=3)
        _TRUTH[known] = (config, scenario, solve_ibr(scenario.true_game))
    return _TRUTH[known]


def make_log(sigma: float, noise_seed: int = 1, known: str = "ego") -> EpisodeLog:
    """An episode log with the ego's returns of the landmarks in view and of every other vehicle,
    drawn with the sensor model's own functions (sensors, noise)."""
    config, scenario, eq = _truth(known)
    config = dict(config, noise_std=sigma)
    noise = SensorNoise.from_config(config)
    rng = np.random.default_rng(noise_seed)
    states, ego = eq.states, config["observer"]
    n, k1, _ = states.shape
    rb = sensors.range_bearing(states[ego][:, None, :], scenario.landmarks[None])  # (K+1, L, 2)
    visible = sensors.in_view(rb[..., 0], rb[..., 1], config["sensing_range"], config["field_of_view"])
    steps, idx = np.nonzero(visible)
    std = np.tile(noise.range_bearing_std, (len(steps), 1))
    values = rb[steps, idx] + gaussian(rng, noise.range_bearing_std, (len(steps),))
    values[:, 1] = wrap_angle(values[:, 1])
    lm = LandmarkReturns(steps, np.full_like(steps, ego), idx, values, std)
    others = [j for j in range(n) if j != ego]
    rs, rt = (a.ravel() for a in np.meshgrid(np.arange(k1), others, indexing="ij"))
    z = sensors.relative_position(states[ego, rs], states[rt, rs])
    rstd = np.tile(noise.relative_position_std, (len(rs), 1))
    values = z + gaussian(rng, noise.relative_position_std, (len(rs),))
    rel = RelativeReturns(rs, np.full_like(rs, ego), rt, values, rstd)
    return EpisodeLog.from_episode(
        config=config,
        seed=3,
        states=states,
        controls=eq.controls,
        landmarks=scenario.landmarks,
        landmark_kinds=scenario.landmark_kinds,
        landmark_returns=lm,
        relative_returns=rel,
        true_game=scenario.true_game,
        nominal_game=scenario.nominal_game,
    )


def heading_rmse(estimate, log, players) -> float:
    d = wrap_angle(estimate.states[players, 1:, 2] - log.states[players, 1:, 2])
    return float(np.sqrt(np.mean(d**2)))


@pytest.fixture(scope="module")
def low_noise():
    log = make_log(1e-3)
    return log, BundleAdjustment().estimate(log.problem())


@pytest.fixture(scope="module")
def high_noise():
    log = make_log(0.5)
    return log, BundleAdjustment().estimate(log.problem())


# --- accuracy -----------------------------------------------------------------------------


@pytest.mark.regression
@pytest.mark.slow
def test_near_zero_noise_recovers_positions_landmarks_and_headings(low_noise):
    log, est = low_noise
    m = rmse(est, log)
    assert est.diagnostics.converged
    # Not ~σ = 1 mm: the ego's game priors (lane, heading, effort) pull it off the true,
    # interacting trajectory, and the map and every position follow it (about a centimetre, half of
    # it with noise-free returns); 3 cm leaves room for other seeds.
    assert m["position"] < 0.03 and m["landmark"] < 0.03 and m["landmarks_measured"] > 10
    assert max(m["vehicle_position"]) < 0.03
    heading = heading_rmse(est, log, [1, 2, 3])
    assert heading < 0.005  # derived from the track
    check_measured("bundle_adjustment.low_noise.position_landmark_heading", [m["position"], m["landmark"], heading])


@pytest.mark.regression
@pytest.mark.slow
def test_high_noise_errors_are_of_the_order_of_sigma(high_noise):
    log, est = high_noise
    m = rmse(est, log)
    assert est.diagnostics.converged
    # A non-ego position is the ego's (~0.3 m) plus one return of σ = 0.5 per axis
    # (0.71 m). Metres off would mean a broken solve.
    assert m["ego_position"] < 0.6
    assert all(0.3 < e < 1.2 for e in m["vehicle_position"][1:])
    assert m["landmark"] < 0.6
    headings = [heading_rmse(est, log, [1, 2, 3]), heading_rmse(est, log, [0])]  # others: window w = 3
    assert max(headings) < 0.05
    measured_now = [m["ego_position"], max(m["vehicle_position"][1:]), m["landmark"], *headings]
    check_measured("bundle_adjustment.high_noise.ego_other_landmark_headings", measured_now)


@pytest.mark.slow
def test_estimate_shapes_and_diagnostics(high_noise):
    log, est = high_noise
    n, k = log.n_vehicles, log.steps
    assert est.states.shape == (n, k + 1, 3) and est.controls.shape == (n, k)
    assert est.landmarks.shape == log.landmarks.shape
    assert np.all(np.isfinite(est.states)) and np.all(np.isfinite(est.controls))
    d = est.diagnostics
    assert np.isnan(d.potential) and d.player_costs == () and d.ibr_rounds == 0
    assert 1 <= d.lm_iterations <= 100 and d.wall_time > 0
    assert d.extra["map_cost"] < d.extra["initial_cost"]
    assert d.extra["unobserved_vehicles"] == [] and all(v == [] for v in d.extra["interpolated_steps"].values())
    # non-ego controls are the wrapped heading differences over dt
    g = log.nominal_game
    np.testing.assert_allclose(est.controls[1:], wrap_angle(np.diff(est.states[1:, :, 2], axis=1)) / g.dt)
    np.testing.assert_array_equal(est.states[0, 0], g.initial_states[0])  # the known x_0 is kept


def test_registered_under_its_name():
    est = estimators.make("bundle-adjustment", max_iterations=20)
    assert isinstance(est, BundleAdjustment) and est.options["max_iterations"] == 20
    with pytest.raises(EstimatorError, match="heading_window"):
        estimators.make("bundle-adjustment", heading_window=0)


@pytest.mark.slow
def test_does_not_converge_within_one_iteration_and_returns_its_best_iterate():
    log = make_log(0.05)
    est = BundleAdjustment(max_iterations=1).estimate(log.problem())
    d = est.diagnostics
    assert not d.converged and d.lm_iterations == 1
    assert d.extra["map_cost"] < d.extra["initial_cost"]


# --- steps and vehicles without returns -----------------------------------------------------


@pytest.mark.slow
def test_steps_without_returns_are_filled_and_unseen_vehicles_keep_the_guess():
    log = make_log(0.05)
    rel = log.relative_returns
    gap = (rel.target == 2) & (((rel.step >= 50) & (rel.step < 70)) | (rel.step >= 150) | (rel.step < 5))
    keep = ~gap & (rel.target != 3)
    log = dataclasses.replace(log, relative_returns=rel.select(keep))
    problem = log.problem()
    est = BundleAdjustment().estimate(problem)
    extra = est.diagnostics.extra
    missing = [k for k in range(log.steps + 1) if k < 5 or 50 <= k < 70 or k >= 150]
    assert extra["unobserved_vehicles"] == [3]
    assert extra["interpolated_steps"][2] == missing and extra["interpolated_steps"][1] == []
    guess = initial_guess(problem)
    np.testing.assert_array_equal(est.states[3], guess[0][3])
    np.testing.assert_array_equal(est.controls[3], guess[1][3])
    err = np.hypot(*(est.states[2, :, :2] - log.states[2, :, :2]).T)
    assert err[50:70].max() < 0.5  # a straight stretch, interpolated
    assert err[150:].max() < 1.0 and err[:5].max() < 1.0  # the guess's straight track, joined on
    assert np.all(np.isfinite(est.states))


def test_headings_from_a_track():
    k = np.arange(40)
    theta = 0.3
    straight = np.stack([6.0 * np.cos(theta) * k, 6.0 * np.sin(theta) * k + 2.0], axis=1)
    for w in (1, 2, 3, 25):
        np.testing.assert_allclose(headings_from_track(straight, w), theta)
    # w = 1 is the forward difference: exact for an Euler Dubins track of any heading profile
    th = 0.2 * np.sin(0.1 * k)
    steps = np.stack([6.0 * np.cos(th[:-1]), 6.0 * np.sin(th[:-1])], axis=1)
    track = np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])
    np.testing.assert_allclose(headings_from_track(track, 1)[:-1], th[:-1], atol=1e-12)


def test_fill_positions_interpolates_inside_and_follows_the_guess_outside():
    est = np.zeros((8, 2))
    est[2], est[5] = [10.0, 1.0], [40.0, 4.0]
    guess = np.stack([np.arange(8.0) * 6.0, np.zeros(8)], axis=1)
    known = np.zeros(8, dtype=bool)
    known[[2, 5]] = True
    out = fill_positions(est, guess, known)
    np.testing.assert_allclose(out[2:6], [[10, 1], [20, 2], [30, 3], [40, 4]])
    np.testing.assert_allclose(out[:2], [[-2, 1], [4, 1]])  # guess shifted by est[2] - guess[2]
    np.testing.assert_allclose(out[6:], [[46, 4], [52, 4]])


# --- initial-state knowledge ------------------------------------------------------------------


@pytest.mark.regression
@pytest.mark.slow
def test_known_initial_states_of_all_vehicles_are_held_fixed():
    log = make_log(0.05, known="all")
    problem = log.problem()
    est = BundleAdjustment().estimate(problem)
    g = problem.game
    assert est.diagnostics.converged
    np.testing.assert_array_equal(est.states[:, 0], g.initial_states)
    position = rmse(est, log)["position"]
    assert position < 0.7  # the prior-bias floor (see the README)
    check_measured("bundle_adjustment.known_starts.position_rmse", position)


@pytest.mark.slow
def test_an_unknown_ego_start_gets_its_initial_prior():
    log = make_log(0.05)
    problem = log.problem()
    g = problem.game
    std = np.array(g.initial_std)
    std[0] = [1.0, 0.2, 0.01]
    mean = np.array(g.initial_states)
    mean[0] += [0.5, -0.1, 0.005]
    problem = dataclasses.replace(problem, game=dataclasses.replace(g, initial_std=std, initial_states=mean))
    est = BundleAdjustment().estimate(problem)
    assert est.diagnostics.converged
    # Every return is relative (the landmarks are variables too), so only the prior
    # anchors the frame along the road: x_0 sits at the prior mean, the rest moves with it.
    assert est.states[0, 0, 0] == pytest.approx(mean[0, 0], abs=0.01)
    err = est.states[:, 1:, :2] - log.states[:, 1:, :2]
    shifted = err - (est.states[0, 0, :2] - log.states[0, 0, :2])
    assert np.sqrt((shifted**2).sum(-1).mean()) < 0.7


@pytest.mark.slow
def test_returns_of_another_observer_are_refused():
    log = make_log(0.05)
    problem = log.problem()
    rel = problem.measurements.relative_returns
    bad = dataclasses.replace(rel, observer=np.full_like(rel.observer, 1))
    obs = dataclasses.replace(problem.measurements, relative_returns=bad)
    with pytest.raises(EstimatorError, match="observer"):
        BundleAdjustment().estimate(dataclasses.replace(problem, measurements=obs))


# --- the least-squares problem ----------------------------------------------------------------


@pytest.mark.parametrize("case", ["default", "known-all", "free-ego-start"])
@pytest.mark.slow
def test_cost_is_twice_the_graph_error_plus_a_constant(case):
    log = make_log(0.2, known="all" if case == "known-all" else "ego")
    problem = log.problem()
    if case == "free-ego-start":
        std = np.array(problem.game.initial_std)
        std[0] = [1.0, 0.2, 0.01]
        problem = dataclasses.replace(problem, game=dataclasses.replace(problem.game, initial_std=std))
    ls = build_bundle_adjustment(problem, *initial_guess(problem))
    rng = np.random.default_rng(0)
    offsets = []
    for scale in (0.0, 0.3, 1.0):
        values = ls.initial_values()
        delta = gtsam.VectorValues()
        for key, dim in ls.layout.keys_with_dims():
            delta.insert(key, rng.normal(size=dim) * scale * (0.01 if dim != 2 else 1.0))
        values = values.retract(delta)
        arrays = ls.arrays(values)
        offsets.append(ls.cost(*arrays) - 2.0 * ls.graph.error(values))
        ls.prime(*arrays)  # the primed (vectorised) evaluation gives the same error
        primed = ls.graph.error(values)
        ls.unprime()
        assert primed == pytest.approx(ls.graph.error(values), rel=1e-9)
    assert np.ptp(offsets) < 1e-6 * ls.cost(*ls.base)


def _pose(x):
    return gtsam.Pose2(float(x[0]), float(x[1]), float(x[2]))


def test_point_relative_factor_jacobians_match_numerical_derivatives():
    rng = np.random.default_rng(5)
    horizon = 4
    states = np.empty((3, horizon + 1, 3))
    states[..., 0] = rng.uniform(0.0, 60.0, (3, horizon + 1))
    states[..., 1] = rng.uniform(-8.0, 8.0, (3, horizon + 1))
    states[..., 2] = rng.uniform(-1.2, 1.2, (3, horizon + 1))
    # player 0 observes with x_0 fixed; player 1's position at step 0 is a constant (known start)
    layout = Layout(
        players=(0,),
        free_initial=(False, True, False),
        horizon=horizon,
        positions=tuple(sorted({(1, k) for k in range(horizon + 1)} | {(2, k) for k in range(1, horizon + 1)})),
    )
    steps = np.repeat(np.arange(horizon + 1), 2)
    targets = np.tile([1, 2], horizon + 1)
    std = rng.uniform(0.05, 0.5, (len(steps), 2))
    z = sensors.relative_position(states[0, steps], states[targets, steps]) + rng.normal(size=std.shape)
    returns = RelativeReturns(steps, np.zeros_like(steps), targets, z, std)
    term = PointRelativeTerm(returns, layout, states)
    assert len(term.factors) == len(steps) - 1  # step 0 of target 2: both ends constant
    values = layout.to_values(states, np.zeros((3, horizon)), None)
    keysets = {tuple(f.keys()) for f in term.factors}
    assert (position_key(1, 0),) in keysets and (state_key(0, 3), position_key(2, 3)) in keysets
    numeric = [numerical_jacobians(f, values) for f in term.factors]  # unprimed: reads the Values
    r = term.ret
    expected = (sensors.relative_position(states[0, r.step], states[r.target, r.step]) - r.values) / r.std
    for primed in (False, True):
        if primed:
            term.prime(states, None, None)
        for m, factor in enumerate(term.factors):
            analytic = analytic_jacobians(factor, values)
            for a, b in zip(analytic, numeric[m], strict=True):
                np.testing.assert_allclose(a, b, atol=1e-6, rtol=1e-6)
            np.testing.assert_allclose(factor.whitenedError(values), expected[m], rtol=1e-12)
        term.unprime()
