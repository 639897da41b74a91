"""The Python-driven LM: same optimum as GTSAM's stock LM, monotone, honest about non-convergence."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtpslam_env.config import validate_config
from gtpslam_env.scenario import make_scenario
from gtpslam_env.solver import dead_reckoning, solve_potential
from gtpslam_env.solver.factors import build_problem
from gtpslam_env.solver.lm import (
    LMOptions,
    _damping,
    gtsam_levenberg_marquardt,
    levenberg_marquardt,
    linearize,
    model_decrease,
)
from tests.helpers import make_measurements, random_arrays, small_game


def _problem(objective, seed=0):
    """A short (K = 30) version of the default scenario's estimation game, from dead reckoning."""
    scenario = make_scenario(validate_config({"horizon": 30}), seed=seed)
    rng = np.random.default_rng(seed)
    truth = solve_potential(scenario.true_game).states
    obs = make_measurements(truth, scenario.landmarks, rng)
    states, controls = dead_reckoning(scenario.nominal_game)
    guess = scenario.landmarks + rng.normal(size=scenario.landmarks.shape)
    return build_problem(scenario.nominal_game, objective, states, controls, guess, obs)


@pytest.mark.slow
def test_python_lm_reaches_the_stock_lm_optimum():
    for objective in (0, 1, None):
        ours = levenberg_marquardt(_problem(objective))
        stock = gtsam_levenberg_marquardt(_problem(objective))
        assert ours.converged
        assert ours.cost < ours.initial_cost
        assert ours.cost <= stock.cost * (1 + 1e-8)
        np.testing.assert_allclose(ours.arrays[0], stock.arrays[0], atol=1e-4)
        np.testing.assert_allclose(ours.arrays[2], stock.arrays[2], atol=1e-4)


@pytest.mark.slow
def test_lm_never_increases_the_cost_and_reports_non_convergence():
    problem = _problem(None, seed=1)
    result = levenberg_marquardt(problem, LMOptions(max_iterations=1))
    assert not result.converged
    assert result.iterations == 1
    assert result.cost <= result.initial_cost
    full = levenberg_marquardt(problem)
    assert full.converged and full.cost <= result.cost


def test_lm_without_variables_is_a_no_op():
    game = small_game(n=1, free_initial=(False,), horizon=3)
    rng = np.random.default_rng(0)
    states, controls, _ = random_arrays(game, rng)
    problem = build_problem(game, 0, states, controls)
    result = levenberg_marquardt(problem)
    assert result.converged and result.cost <= result.initial_cost


@pytest.mark.slow
def test_stock_engine_gives_the_same_best_response():
    from gtpslam_env.solver import best_response

    game = make_scenario(validate_config(), seed=0).true_game
    states, controls = dead_reckoning(game)
    ours = best_response(3, game, states, controls)
    stock = best_response(3, game, states, controls, engine="gtsam")
    assert ours.converged and stock.converged
    assert np.abs(ours.states - stock.states)[..., :2].max() < 1e-4
    assert ours.cost <= stock.cost * (1 + 1e-8)
    with pytest.raises(ValueError, match="engine"):
        best_response(3, game, states, controls, engine="scipy")


def _one_lm_step(a: float, b: float, curvature: float, target: float, options):
    """One LM step from x = 0 on ``c(x) = curvature·‖x − (target, 0)‖²`` with the linear model ``A = a·I``,
    ``b = (b, 0)`` (its gradient right when ``a·b = curvature·target``)."""
    from gtpslam_env.solver.lm import LMState, lm_step
    from gtpslam_env.solver.variables import Layout, landmark_key

    key = landmark_key(0)
    layout = Layout(players=(), free_initial=(), horizon=0, landmarks=(0,))
    values = gtsam.Values()
    values.insert(key, np.zeros(2))
    linear = gtsam.GaussianFactorGraph()
    linear.add(key, a * np.eye(2), np.array([b, 0.0]))

    def arrays_of(v):
        return None, None, v.atVector(key)[None]

    def cost(states, controls, landmarks):
        return float(curvature * np.sum((landmarks[0] - np.array([target, 0.0])) ** 2))

    state = LMState(values, arrays_of(values), cost(*arrays_of(values)))
    ordering = gtsam.Ordering()
    ordering.push_back(key)
    lm_step(state, linear, cost, arrays_of, layout, ordering, options)
    return state


def _short_model_step(extend: bool, rule: str = "double"):
    """One LM step on ``c(x) = ‖x − (10, 0)‖²`` from 0 whose linear model overestimates the
    curvature fourfold (``A = 2I``, ``b = (5, 0)``: the gradient is right, the step too short)."""
    return _one_lm_step(2.0, 5.0, 1.0, 10.0, LMOptions(extend_steps=extend, extend_rule=rule))


def test_lm_step_extension_lengthens_a_step_the_model_cut_short():
    plain, extended = _short_model_step(False), _short_model_step(True)
    # λ = 1: δ = Aᵀb / (AᵀA + λ) = 2; the actual decrease (36) is 1.5× the predicted (24)
    np.testing.assert_allclose(plain.arrays[2][0], [2.0, 0.0], atol=1e-12)
    # 2δ and 4δ decrease the cost further, 8δ (x = 16) does not: x = 8, cost 4 instead of 64
    np.testing.assert_allclose(extended.arrays[2][0], [8.0, 0.0], atol=1e-12)
    assert extended.cost == pytest.approx(4.0) and plain.cost == pytest.approx(64.0)


def test_lm_line_search_lands_on_the_minimum_along_the_step():
    plain, searched = _short_model_step(False), _short_model_step(True, "parabola")
    # φ(t) = (10 − 2t)²: φ(0) = 100, φ'(0) = 2gᵀδ = −40, φ(1) = 64, so the parabola is φ itself and
    # its minimiser t = 5 puts x at 10 (cost 0), where doubling stopped at x = 8
    np.testing.assert_allclose(plain.arrays[2][0], [2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(searched.arrays[2][0], [10.0, 0.0], atol=1e-9)
    assert searched.cost == pytest.approx(0.0, abs=1e-12)


@pytest.mark.slow
def test_lm_line_search_reaches_the_same_optimum():
    problem = _problem(None, seed=2)
    doubled = levenberg_marquardt(problem, LMOptions(extend_steps=True))
    searched = levenberg_marquardt(problem, LMOptions(extend_steps=True, extend_rule="parabola"))
    assert doubled.converged and searched.converged
    assert searched.cost == pytest.approx(doubled.cost, rel=1e-7)
    np.testing.assert_allclose(searched.arrays[0], doubled.arrays[0], atol=1e-4)


def _long_model_step(shrink: bool, lam: float = 0.25):
    """One LM step at λ = ``lam`` on ``c(x) = 1.6‖x − (5, 0)‖²`` from 0 whose linear model (``A = I``,
    ``b = (8, 0)``: the gradient is right) underestimates the curvature 1.6-fold, so the step overshoots."""
    return _one_lm_step(1.0, 8.0, 1.6, 5.0, LMOptions(lambda_initial=lam, shrink_steps=shrink))


def test_lm_step_shrinking_lands_on_the_minimum_along_an_overshooting_step():
    plain, shrunk = _long_model_step(False), _long_model_step(True)
    # δ = b / (1 + λ) = 6.4: the cost falls 40 → 3.136, 60 % of the predicted 61.44 (ρ < shrink_ratio 0.75);
    # φ(t) = 1.6 (5 − 6.4 t)² is the parabola through φ(0), φ'(0) = 2gᵀδ = −102.4 and φ(1): t = 0.78125, x = 5
    np.testing.assert_allclose(plain.arrays[2][0], [6.4, 0.0], atol=1e-12)
    np.testing.assert_allclose(shrunk.arrays[2][0], [5.0, 0.0], atol=1e-9)
    assert shrunk.cost == pytest.approx(0.0, abs=1e-12) and plain.cost == pytest.approx(3.136)


def test_lm_step_shrinking_leaves_a_well_predicted_step_alone():
    # λ = 1: δ = b / (1 + λ) = 4, the cost falls 40 → 1.6, 80 % of the predicted 48 (ρ above shrink_ratio 0.75)
    for shrink in (False, True):
        state = _long_model_step(shrink, lam=1.0)
        np.testing.assert_allclose(state.arrays[2][0], [4.0, 0.0], atol=1e-12)
        assert state.cost == pytest.approx(1.6)


@pytest.mark.slow
def test_lm_shrinking_reaches_the_same_optimum_in_fewer_iterations():
    """The prediction's problem of the default scenario (K = 30): the same optimum to 1e-6 of the cost
    and 1e-3 m, in no more linearisations (measured on the full horizon: 10-11 → 7)."""
    from gtpslam_env.solver.starts import held_starts

    game = held_starts(make_scenario(validate_config(), seed=3).nominal_game)
    states, controls = dead_reckoning(game)
    plain = levenberg_marquardt(build_problem(game, None, states, controls))
    shrunk = levenberg_marquardt(build_problem(game, None, states, controls), LMOptions(shrink_steps=True))
    assert plain.converged and shrunk.converged
    assert shrunk.cost == pytest.approx(plain.cost, rel=1e-6)
    assert shrunk.iterations < plain.iterations
    np.testing.assert_allclose(shrunk.arrays[0][..., :2], plain.arrays[0][..., :2], rtol=0, atol=1e-3)


def test_parabola_minimiser():
    from gtpslam_env.solver.lm import parabola_minimiser

    # (t − 3)² = 9 − 6t + t²: slope −6 at 0, value 4 at t = 1
    assert parabola_minimiser(9.0, -6.0, 1.0, 4.0) == pytest.approx(3.0)
    assert parabola_minimiser(9.0, -6.0, 2.0, 1.0) == pytest.approx(3.0)
    # opening downwards or a straight line: no minimum
    assert parabola_minimiser(9.0, -6.0, 1.0, 2.0) == float("inf")
    assert parabola_minimiser(9.0, -6.0, 1.0, 3.0) == float("inf")


def test_lm_options_reject_a_shrink_ratio_outside_zero_one():
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match=f"shrink_ratio.*{bad}"):
            LMOptions(shrink_ratio=bad)


def test_lm_options_reject_an_unknown_extend_rule():
    with pytest.raises(ValueError, match="extend_rule.*'golden'"):
        LMOptions(extend_rule="golden")
    with pytest.raises(ValueError, match="max_extensions"):
        LMOptions(max_extensions=0)


@pytest.mark.parametrize("lam", [1e-9, 1e-3, 1.0, 1e3])
def test_model_decrease_is_the_linearisations_own(lam):
    # the LM's predicted decrease from the gradient equals 2·(error(0) − error(δ)) of the damped step
    problem = _problem(None)
    values = problem.initial_values()
    linear = linearize(problem, values, problem.arrays(values))
    damped = gtsam.GaussianFactorGraph()
    damped.push_back(linear)
    damped.push_back(_damping(problem.layout, lam))
    delta = damped.eliminateSequential(problem.graph.orderingCOLAMD()).optimize()
    expected = 2.0 * (linear.error(values.zeroVectors()) - linear.error(delta))
    got = model_decrease(linear.gradientAtZero().vector(), delta.vector(), lam)
    assert expected > 0
    assert got == pytest.approx(expected, rel=1e-9)
