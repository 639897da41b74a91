"""GTP-SLAM and the estimators on the same game: recovery, comparison, sparse sensing and
the starts, equilibrium, cold start, player order."""

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

import agents
import estimators
from estimators import EstimatorError
from gtpslam_env.metrics import rmse
from gtpslam_env.solver import nash_gap
from tests.helpers import check_measured, measured

SEEDS = range(10)
COMPARED = ("gtp-slam", "bundle-adjustment", "prediction")
CONSISTENT = {"known_initial_states": "all", "process_noise_std": [0.0, 0.0, 0.0]}
SPARSE = {"vehicle_sensing_range": 15.0, "vehicle_field_of_view": 2 * math.pi / 3}


def _scores(sigma, config=None, seeds=SEEDS, names=COMPARED):
    out = {name: [] for name in names}
    for seed in seeds:
        log = agents.play_episode(config={**(config or {}), "noise_std": sigma}, seed=seed)
        problem = log.problem()
        for name in names:
            spec, options = estimators.parse_spec(name)
            m = rmse(estimators.make(spec, **options).estimate(problem), log)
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
@pytest.mark.slow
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


@pytest.mark.regression
@pytest.mark.slow
def test_beats_bundle_adjustment_and_the_prediction_at_low_noise(low_noise):
    gtp, ba, pred = (low_noise[n] for n in COMPARED)
    assert pred[0] > 0.8  # the prediction alone is a metre off: the benchmark is not degenerate
    # medians over seeds 0-9 (vehicles, landmarks) of GTP-SLAM, BA and the prediction, as measured
    was = measured("gtp_slam.low_noise.median_rmse", np.array([gtp, ba, pred]))
    assert gtp[0] < 1.15 * was[0][0] and gtp[1] < 1.15 * was[0][1]  # within 15 % of GTP-SLAM's measured medians
    assert gtp[0] < 0.95 * ba[0] and gtp[1] < 0.95 * ba[1]
    assert gtp[0] < 0.3 * pred[0] and gtp[1] < pred[1]


@pytest.mark.regression
@pytest.mark.slow
def test_beats_bundle_adjustment_and_the_prediction_at_high_noise(high_noise):
    gtp, ba, pred = (high_noise[n] for n in COMPARED)
    was = measured("gtp_slam.high_noise.median_rmse", np.array([gtp, ba, pred]))  # as at low noise
    assert gtp[0] < 1.15 * was[0][0] and gtp[1] < 1.15 * was[0][1]  # within 15 % of GTP-SLAM's measured medians
    assert gtp[0] < 0.5 * ba[0] and gtp[1] < 0.8 * ba[1]
    assert gtp[0] < 0.35 * pred[0] and gtp[1] < 0.4 * pred[1]


@pytest.mark.regression
@pytest.mark.slow
def test_sparse_sensing_beats_both_baselines_and_keeps_unseen_starts_at_the_prior():
    """Inter-vehicle returns cut to 15 m and a 2π/3 forward field of view: the two vehicles
    behind the ego (2 and 3) are never seen. Their starts stay at the prior means (the
    game cannot move them), where with free starts the 1/d terms push them metres back."""
    seeds = range(4)
    scores = _scores(0.5, SPARSE, seeds, COMPARED + ("gtp-slam:starts=free",))
    gtp, ba, pred, free = (scores[n][0] for n in COMPARED + ("gtp-slam:starts=free",))
    # medians over seeds 0-3. The margin over the prediction is thin (about 10 %): the unseen vehicles
    # are as uncertain as their prior, and only the seen ones gain from the measurements.
    assert gtp < pred and gtp < 0.7 * ba and gtp < 0.3 * free
    was = measured("gtp_slam.sparse.median_position_rmse", [gtp, ba, pred, free])
    assert gtp < 1.15 * was[0], (gtp, was)  # within 15 % of GTP-SLAM's measured median
    log = agents.play_episode(config={**SPARSE, "noise_std": 0.5}, seed=0)
    problem = log.problem()
    assert not np.isin([2, 3], problem.measurements.relative_returns.target).any()
    mean = problem.game.initial_states
    moved = {}
    for starts in ("conditional", "free"):
        est = estimators.make("gtp-slam", starts=starts).estimate(problem)
        moved[starts] = np.abs(est.states[[2, 3], 0, 0] - mean[[2, 3], 0])
    assert moved["conditional"].max() < 0.3 and moved["free"].min() > 3.0
    # seed 0, vehicles 2 and 3: a tenth of a metre conditional, metres free
    check_measured("gtp_slam.sparse.seed0.unseen_starts_moved", [moved["conditional"].tolist(), moved["free"].tolist()])


@pytest.fixture(scope="module")
def episode():
    return agents.play_episode(config={"noise_std": 0.2}, seed=3)


@pytest.mark.slow
def test_result_is_a_nash_equilibrium_of_the_estimation_game(episode):
    """The estimate is an equilibrium of the estimation game with the moved start priors
    (``extra["start_prior_means"]``), certified by IBR in one round and by the
    unilateral-deviation check."""
    problem = episode.problem()
    est = estimators.make("gtp-slam").estimate(problem)
    d = est.diagnostics
    assert d.converged and d.ibr_rounds == 1  # it certifies the joint minimiser in one round
    assert abs(d.extra["potential_gap"]) < 1e-6 * d.potential
    assert d.extra["last_round_cost_drop"] < 1e-6
    game = dataclasses.replace(problem.game, initial_states=np.array(d.extra["start_prior_means"]))
    gap = nash_gap(
        (est.states, est.controls, est.landmarks), game, landmarks=est.landmarks, measurements=problem.measurements
    )
    assert gap.passed, gap.gaps
    joint = estimators.make("potential").estimate(problem)
    assert np.abs(joint.states[..., :2] - est.states[..., :2]).max() < 0.01
    assert np.abs(joint.landmarks - est.landmarks).max() < 0.01


@pytest.mark.slow
def test_newton_start_method_is_a_certified_equilibrium_at_the_fixed_point(episode):
    """``start_method="newton"``: IBR certifies its estimate in one round as an equilibrium of the
    game it reports (the unilateral-deviation check too), the start fixed point converged to
    ``newton_tol`` (the last start move below it); within centimetres of ``start_method="fixed-point"``'s
    estimate (which stops within ``start_tol`` of a step, not of the fixed point), in fewer
    linearisations; the default (``"auto"``) runs it.
    Measured at this episode: 9.6 mm apart, 8 against 16 LM iterations."""
    problem = episode.problem()
    est = estimators.make("gtp-slam", start_method="newton").estimate(problem)
    d = est.diagnostics
    assert d.converged and d.ibr_rounds == 1 and d.extra["last_round_cost_drop"] < 1e-6
    assert d.extra["start_moves"][-1] < 1e-3 and list(d.extra["phase_times"]) == ["fixed_point", "certificate"]
    assert d.extra["start_stop"] == "tolerance"
    game = dataclasses.replace(problem.game, initial_states=np.array(d.extra["start_prior_means"]))
    gap = nash_gap(
        (est.states, est.controls, est.landmarks), game, landmarks=est.landmarks, measurements=problem.measurements
    )
    assert gap.passed, gap.gaps
    fixed = estimators.make("gtp-slam", start_method="fixed-point").estimate(problem)
    assert np.abs(fixed.states[..., :2] - est.states[..., :2]).max() < 0.05
    assert d.lm_iterations < fixed.diagnostics.lm_iterations
    # its certificate is the linearised one; IBR's round of solved best responses certifies the same point
    assert d.extra["certificate"] == "linearised" and fixed.diagnostics.extra["certificate"] == "ibr"
    assert (d.extra["start_method"], fixed.diagnostics.extra["start_method"]) == ("newton", "fixed-point")
    default = estimators.make("gtp-slam").estimate(problem)  # the default is the Newton loop, to the bit
    assert default.diagnostics.extra["start_method"] == "newton" and np.array_equal(default.states, est.states)
    ibr = estimators.make("gtp-slam", start_method="newton", certificate="ibr").estimate(problem)
    assert (
        ibr.diagnostics.converged and ibr.diagnostics.ibr_rounds == 1 and ibr.diagnostics.extra["certificate"] == "ibr"
    )
    assert np.abs(ibr.states[..., :2] - est.states[..., :2]).max() < 1e-4
    assert ibr.diagnostics.lm_iterations == d.lm_iterations + 3  # 4 best responses of one iteration against 1


@pytest.mark.slow
def test_newton_stops_at_a_stalled_start_step_and_says_so():
    """The dense road at σ 1, benchmark run 0 (``examples/suite/dense``): the Newton loop's start
    steps flip between two points 0.0024 prior σ apart from its 9th iteration on. It stops there
    (``start_stop="stalled"``, not converged, a finite estimate) instead of at the 120-iteration
    limit. Measured: 11 start iterations, 16 LM iterations in all against 120, RMSE 0.2469 m
    either way (+0.02 mm)."""
    log = _dense_episode(run=0, sigma=1.0)
    est = estimators.run("gtp-slam:start_method=newton", log).estimate
    d = est.diagnostics
    assert d.extra["start_stop"] == "stalled" and not d.converged
    assert d.extra["start_iterations"] < 20 and d.lm_iterations < 60
    assert all(np.isfinite(d.extra["start_moves"])) and np.isfinite(est.states).all()
    assert 0.0015 < d.extra["start_moves"][-1] < 0.01
    assert rmse(est, log)["position"] < 0.26


def _dense_episode(run: int, sigma: float):
    """Benchmark run ``run`` at σ ``sigma`` of the committed dense results, replayed."""
    folder = Path(__file__).resolve().parents[2] / "examples" / "suite" / "dense"
    spec = json.loads((folder / "spec.json").read_text())["spec"]
    with open(folder / "results.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if float(r["noise_std"]) == sigma and int(r["run"]) == run]
    seed = int(rows[0]["seed"])
    return agents.play_episode(config={**spec["config"], "noise_std": sigma}, seed=seed, drivers=spec["drivers"])


@pytest.mark.slow
def test_cold_ibr_stalls_at_low_noise_and_says_so():
    """The paper's algorithm as written (dead-reckoning start, the starts free) at σ = 0.05:
    IBR uses all its rounds, its potential stays far above the joint minimum, and the error
    is metres."""
    log = agents.play_episode(config={"noise_std": 0.05}, seed=0)
    problem = log.problem()
    cold = estimators.make("gtp-slam", init="cold", starts="free", max_rounds=10).estimate(problem)
    warm = estimators.make("gtp-slam", starts="free").estimate(problem)
    assert cold.diagnostics.ibr_rounds == 10 and not cold.diagnostics.converged
    assert cold.diagnostics.extra["potential_gap"] > 100.0
    assert rmse(cold, log)["position"] > 5 * rmse(warm, log)["position"]


@pytest.mark.slow
def test_non_convergence_is_flagged_not_raised(episode):
    est = estimators.make("potential", max_iterations=1).estimate(episode.problem())
    assert not est.diagnostics.converged
    assert est.states.shape == episode.states.shape and np.all(np.isfinite(est.states))


def test_bad_options_and_inputs():
    with pytest.raises(EstimatorError, match=r"option init='warm' is invalid: expected one of 'potential', 'cold'"):
        estimators.make("gtp-slam", init="warm")
    with pytest.raises(EstimatorError, match=r"expected one of 'conditional', 'value', 'free'"):
        estimators.make("gtp-slam", starts="fixed")
    with pytest.raises(EstimatorError, match="tol must be > 0"):
        estimators.make("gtp-slam", tol=0.0)
    with pytest.raises(EstimatorError, match="start_tol must be > 0"):
        estimators.make("gtp-slam", start_tol=0.0)
    with pytest.raises(EstimatorError, match="newton_tol > 0"):
        estimators.make("potential", start_method="newton", newton_tol=-1.0)
    with pytest.raises(EstimatorError, match=r"expected one of 'auto', 'fixed-point', 'newton'"):
        estimators.make("gtp-slam", start_method="anderson")
    with pytest.raises(EstimatorError, match=r"expected one of 'auto', 'ibr', 'linearised'"):
        estimators.make("gtp-slam", certificate="exact")
    for name, bad in (("gtp-slam", {"starts": "free"}), ("potential", {"model": "plan-deviation"})):
        with pytest.raises(
            EstimatorError, match="start_method='newton' is for starts='conditional' and model='actual'"
        ):
            estimators.make(name, start_method="newton", **bad)
    with pytest.raises(EstimatorError, match="takes an EpisodeLog.problem"):
        estimators.make("gtp-slam").estimate({"states": None})


@pytest.mark.regression
@pytest.mark.slow
def test_player_order_is_configurable_and_observable(episode):
    """From a cold start two rounds of IBR in different orders reach different iterates (each
    best response answers different trajectories); from the joint minimiser both certify the
    same equilibrium."""
    problem = episode.problem()
    paper = estimators.make("gtp-slam", init="cold", starts="free", max_rounds=2, report_potential_gap=False)
    ego_first = estimators.make(
        "gtp-slam", init="cold", starts="free", max_rounds=2, report_potential_gap=False, order=(0, 1, 2, 3)
    )
    a, b = paper.estimate(problem), ego_first.estimate(problem)
    assert a.diagnostics.extra["order"] == [1, 2, 3, 0] and b.diagnostics.extra["order"] == [0, 1, 2, 3]
    diff = np.abs(a.states[..., :2] - b.states[..., :2]).max()
    assert diff > 1.0
    check_measured("gtp_slam.seed3.player_order.largest_difference", float(diff), kind="at least")
    warm = estimators.make("gtp-slam", order=(0, 1, 2, 3)).estimate(problem)
    ref = estimators.make("gtp-slam").estimate(problem)
    assert np.abs(warm.states - ref.states).max() < 0.01
    with pytest.raises(EstimatorError, match=r"order=\(0, 0, 1, 2\) is not a permutation"):
        estimators.make("gtp-slam", order=(0, 0, 1, 2)).estimate(problem)


@pytest.mark.parametrize(
    ("name", "phases"),
    [
        ("gtp-slam:start_method=fixed-point", ["prediction", "first_solve", "fixed_point", "certificate"]),
        ("potential:start_method=fixed-point", ["prediction", "first_solve", "fixed_point"]),
        ("gtp-slam:starts=free", ["first_solve", "certificate"]),
        ("gtp-slam", ["fixed_point", "certificate"]),  # the default: the Newton start loop
        ("potential", ["fixed_point"]),
    ],
)
def test_phase_times_split_the_wall_time(name, phases):
    """``phase_times`` names each phase of the estimate, and they add up to its wall time."""
    log = agents.play_episode(config={"noise_std": 0.2, "horizon": 30}, seed=3)
    spec, options = estimators.parse_spec(name)
    d = estimators.make(spec, **options).estimate(log.problem()).diagnostics
    times = d.extra["phase_times"]
    assert list(times) == phases
    assert all(t > 0 for t in times.values())
    assert 0.8 * d.wall_time < sum(times.values()) <= d.wall_time
