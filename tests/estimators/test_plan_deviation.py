"""model="plan-deviation": the game on the drivers' plans, the process noise a deviation from them."""

import dataclasses

import gtsam
import numpy as np
import pytest

import agents
import estimators
from estimators.base import EstimatorError
from estimators.plan_deviation import FLAG_TOL, default_process_std, solve_plan_deviation, told_driver_model
from gtpslam_env.metrics import rmse
from gtpslam_env.problem import check_feedback_law
from gtpslam_env.solver import LMOptions, nash_gap, solve_potential
from gtpslam_env.solver.plan_deviation import (
    TIE_STD,
    DriverModelError,
    FeedbackControlTerm,
    Plan,
    PlanResponseControlTerm,
    build_deviation_problem,
    check_driver_model,
    feedback_flags,
    plan_start_response,
    process_std,
    road_basis,
    secant_start_response,
    trigger_probability,
    with_law_jacobian,
)
from gtpslam_env.solver.starts import held_starts
from tests.helpers import analytic_jacobians, numerical_jacobians, random_arrays, random_measurements, small_game

# --- the factors (fast, exact checks on a small game)


def _plan(game, rng, gains=False, response=False):
    states, controls, landmarks = random_arrays(game, rng)
    n, k = game.n_players, game.horizon
    plan = Plan(
        states + rng.normal(scale=0.3, size=states.shape),
        controls + rng.normal(scale=0.05, size=controls.shape),
        gains=rng.normal(scale=0.2, size=(k, n, 3 * n)) if gains else None,
        response=rng.normal(scale=0.1, size=(2, 3, n, k)) if response else None,
        starts=(1, 2) if response else (),
    )
    return plan, states, controls, landmarks


@pytest.mark.parametrize("kind", ["feedback", "response"])
def test_control_terms_jacobians_match_finite_differences(kind):
    game = small_game()
    rng = np.random.default_rng(4)
    plan, states, controls, landmarks = _plan(game, rng, gains=kind == "feedback", response=kind == "response")
    problem = build_deviation_problem(
        game,
        plan,
        np.array([0.02, 0.02, 1e-3]),
        states,
        controls,
        landmarks,
        random_measurements(game, states, landmarks, rng),
    )
    cls = FeedbackControlTerm if kind == "feedback" else PlanResponseControlTerm
    (term,) = [t for t in problem.terms if isinstance(t, cls)]
    values = problem.initial_values()
    for factor in term.factors[:: max(1, len(term.factors) // 7)]:
        for a, b in zip(analytic_jacobians(factor, values), numerical_jacobians(factor, values), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4 / TIE_STD * 1e-6)
    # primed (vectorised) and unprimed (per factor) evaluations agree
    unprimed = [f.whitenedError(values) for f in term.factors]
    term.prime(*problem.base)
    try:
        primed = [f.whitenedError(values) for f in term.factors]
    finally:
        term.unprime()
    np.testing.assert_allclose(primed, unprimed, rtol=1e-10, atol=1e-8)


def test_deviation_cost_is_the_graph_error_and_the_known_start_is_held():
    game = small_game()
    rng = np.random.default_rng(5)
    plan, states, controls, landmarks = _plan(game, rng)
    problem = build_deviation_problem(game, plan, np.array([0.02, 0.02, 1e-3]), states, controls, landmarks, None)
    values = problem.initial_values()
    assert not values.exists(gtsam.symbol("x", 0))  # player 0's start is known: a constant
    problem.prime(*problem.base)
    try:
        expected = 2.0 * problem.graph.error(values)
    finally:
        problem.unprime()
    assert problem.cost(*problem.base) == pytest.approx(expected, rel=1e-12)


def test_plan_start_response_is_the_equilibrium_s_sensitivity():
    """∂u^p/∂x_0 against re-solving the equilibrium from a moved start (finite differences).

    The response is the Gauss–Newton one: exact for the lane, heading and effort terms, it drops
    the 1/d terms' second-order part, so it is held to 5 % of the largest response of the start."""
    game = small_game(horizon=8)
    held = held_starts(game)
    eq = solve_potential(held, lm_options=LMOptions(relative_tol=1e-14, absolute_tol=1e-16, step_tol=1e-12))
    response = plan_start_response(held, eq.states, eq.controls, (1, 2))
    assert response.states.shape == (2, 3, 3, 9, 3)
    h = np.array([0.05, 0.01, 0.001])
    tight = LMOptions(relative_tol=1e-14, absolute_tol=1e-16, step_tol=1e-12)
    for m, j in enumerate((1, 2)):
        fd = np.empty_like(response.controls[m])
        fd_x = np.empty_like(response.states[m])
        for c in range(3):
            moved = held.initial_states.copy()
            moved[j, c] += h[c]
            plus = solve_potential(held_starts(game, moved), initial=eq, lm_options=tight)
            moved[j, c] -= 2 * h[c]
            minus = solve_potential(held_starts(game, moved), initial=eq, lm_options=tight)
            fd[c] = (plus.controls - minus.controls) / (2 * h[c])
            fd_x[c] = (plus.states - minus.states) / (2 * h[c])
        assert np.abs(fd).max() > 0.1  # a start's heading moves the plan's controls
        np.testing.assert_allclose(response.controls[m], fd, atol=0.05 * np.abs(fd).max())
        np.testing.assert_allclose(response.states[m], fd_x, atol=0.05 * np.abs(fd_x).max())
        np.testing.assert_allclose(response.states[m, :, j, 0], np.eye(3), atol=1e-6)  # the start itself moves


def _secant_setup():
    """A small held-starts game, its tight equilibrium, secant steps and an equilibrium solver that
    records the starts it is asked to solve from."""
    game = small_game(horizon=8)
    held = held_starts(game)
    tight = LMOptions(relative_tol=1e-14, absolute_tol=1e-16, step_tol=1e-12)
    eq = solve_potential(held, lm_options=tight)
    h = np.array([0.01, 0.002, 0.0002])
    solves = []

    def solve(g, warm):
        solves.append(g.initial_states)
        return solve_potential(g, initial=warm, lm_options=tight)

    return game, held, tight, eq, h, solve, solves


def test_secant_start_response_is_the_equilibrium_s_sensitivity_along_the_road_too():
    """The along-road column (along the start's heading) re-solves the equilibrium, so it holds
    where the Gauss–Newton one does not (an along-road start move acts on the others' plans
    through the 1/d terms alone); the across-road and heading columns are the Gauss–Newton ones,
    which hold there. The world-frame columns combine them."""
    game, held, tight, eq, h, solve, solves = _secant_setup()

    secant = secant_start_response(held, eq.states, eq.controls, (1, 2), np.tile(h, (2, 1)), solve)
    assert secant.controls.shape == (2, 3, 3, 8) and secant.states.shape == (2, 3, 3, 9, 3)
    assert len(solves) == 2  # one secant per uncertain start: along the road
    gn = plan_start_response(held, eq.states, eq.controls, (1, 2))

    def fd_along(j, direction, step):
        moved = held.initial_states.copy()
        moved[j] += step * direction
        plus = solve_potential(held_starts(game, moved), initial=eq, lm_options=tight)
        moved[j] -= 2 * step * direction
        minus = solve_potential(held_starts(game, moved), initial=eq, lm_options=tight)
        return (plus.controls - minus.controls) / (2 * step)

    for m, j in enumerate((1, 2)):
        basis = road_basis(held.initial_states[j, 2])
        assert abs(basis[0, 1]) > 0.01  # the road is not the world's x axis: the columns mix
        in_road = np.einsum("dc,c...->d...", basis, secant.controls[m])  # along, across, heading columns
        gn_road = np.einsum("dc,c...->d...", basis, gn.controls[m])
        for d, step in enumerate((0.05, 0.01, 0.001)):
            fd = fd_along(j, basis[d], step)
            tol = 0.01 if d == 0 else 0.05  # the Gauss–Newton columns hold to 5 % (test above)
            np.testing.assert_allclose(in_road[d], fd, atol=tol * np.abs(fd).max() + 1e-9)
        np.testing.assert_allclose(in_road[1:], gn_road[1:], atol=1e-12)
        np.testing.assert_allclose(secant.states[m, :, j, 0], np.eye(3), atol=1e-6)  # the start itself moves
    # warm-started from a response (the last pass's) the secants give the same columns
    again = secant_start_response(held, eq.states, eq.controls, (1, 2), np.tile(h, (2, 1)), solve, previous=secant)
    np.testing.assert_allclose(again.controls, secant.controls, atol=1e-6 * np.abs(secant.controls).max())
    # ... and, with a previous response, the Gauss–Newton columns from the across-road and heading
    # solves alone: the same columns to rounding (the response is linear in the start move)
    for m in range(2):
        basis = road_basis(held.initial_states[(1, 2)[m], 2])
        for resp in (again.controls[m], again.states[m]):
            gn_cols = gn.controls[m] if resp.ndim == 3 else gn.states[m]
            in_road = np.einsum("dc,c...->d...", basis, resp)[1:]
            np.testing.assert_allclose(in_road, np.einsum("dc,c...->d...", basis, gn_cols)[1:], atol=1e-12)


def test_plan_start_response_in_given_directions_is_the_world_columns_combined():
    game = small_game(horizon=8)
    held = held_starts(game)
    eq = solve_potential(held, lm_options=LMOptions(relative_tol=1e-14, absolute_tol=1e-16, step_tol=1e-12))
    world = plan_start_response(held, eq.states, eq.controls, (1, 2))
    directions = np.array([road_basis(held.initial_states[j, 2])[1:] for j in (1, 2)])  # (2, 2, 3)
    road = plan_start_response(held, eq.states, eq.controls, (1, 2), directions)
    assert road.controls.shape == (2, 2, 3, 8) and road.states.shape == (2, 2, 3, 9, 3)
    np.testing.assert_allclose(road.controls, np.einsum("mdc,mc...->md...", directions, world.controls), atol=1e-12)
    np.testing.assert_allclose(road.states, np.einsum("mdc,mc...->md...", directions, world.states), atol=1e-12)


def test_secant_start_response_with_every_column_a_secant():
    """``columns="all"`` (the start fit's safeguard): every world column by a secant, three solves
    per start, each within 1 % of the central finite difference; an unknown ``columns`` names it."""
    game, held, tight, eq, h, solve, solves = _secant_setup()

    full = secant_start_response(held, eq.states, eq.controls, (1, 2), np.tile(h, (2, 1)), solve, columns="all")
    assert len(solves) == 6
    for m, j in enumerate((1, 2)):
        for c, step in enumerate((0.05, 0.01, 0.001)):
            moved = held.initial_states.copy()
            moved[j, c] += step
            plus = solve_potential(held_starts(game, moved), initial=eq, lm_options=tight)
            moved[j, c] -= 2 * step
            minus = solve_potential(held_starts(game, moved), initial=eq, lm_options=tight)
            fd = (plus.controls - minus.controls) / (2 * step)
            np.testing.assert_allclose(full.controls[m, c], fd, atol=0.01 * np.abs(fd).max() + 1e-9)
    with pytest.raises(ValueError, match="columns must be one of along, all, got 'some'"):
        secant_start_response(held, eq.states, eq.controls, (1, 2), np.tile(h, (2, 1)), solve, columns="some")


def test_process_std_is_floored_at_the_planning_dynamics():
    game = small_game()
    np.testing.assert_allclose(process_std(game, [0.5, 0.0, 1e-4]), [0.5, 0.04, 0.005])
    with pytest.raises(ValueError, match="three finite numbers"):
        process_std(game, [0.1, np.nan, 0.1])


# --- bad input


def test_unknown_drivers_kind_is_an_error_naming_it():
    with pytest.raises(DriverModelError, match="'replay'"):
        check_driver_model("replay")
    with pytest.raises(EstimatorError, match="'replay'"):
        estimators.make("gtp-slam", model="plan-deviation", drivers="replay")
    with pytest.raises(EstimatorError, match="'plan'"):
        estimators.make("potential", model="plan")
    with pytest.raises(EstimatorError, match="process_std"):
        estimators.make("gtp-slam", model="plan-deviation", process_std=(0.1, -1.0, 0.0))


# --- on episodes


@pytest.fixture(scope="module")
def open_loop():
    log = agents.play_episode(config={"noise_std": 0.3, "horizon": 60}, seed=3, drivers="open-loop")
    return log, log.problem()


@pytest.fixture(scope="module")
def feedback():
    log = agents.play_episode(config={"noise_std": 0.3, "horizon": 60}, seed=3, drivers="feedback")
    return log, log.problem()


def test_the_episode_tells_the_driver_model(open_loop, feedback):
    assert open_loop[1].drivers == "open-loop" and feedback[1].drivers == "feedback"
    np.testing.assert_array_equal(open_loop[1].process_noise_std, open_loop[0].config["process_noise_std"])


def test_the_estimate_assumes_the_problem_s_driver_model_unless_told_otherwise(open_loop):
    _, problem = open_loop
    assert told_driver_model(problem, None, None)[0] == "open-loop"
    told = dataclasses.replace(problem, drivers="feedback", process_noise_std=np.array([0.05, 0.04, 2e-4]))
    kind, std = told_driver_model(told, None, None)
    assert kind == "feedback"
    np.testing.assert_array_equal(std, [0.05, 0.04, 2e-4])
    kind, std = told_driver_model(told, "open-loop", (0.01, 0.01, 1e-4))  # an option overrides the problem
    assert kind == "open-loop"
    np.testing.assert_array_equal(std, [0.01, 0.01, 1e-4])
    untold = dataclasses.replace(problem, drivers=None, process_noise_std=None)
    kind, std = told_driver_model(untold, None, None)
    assert kind == "open-loop"
    np.testing.assert_array_equal(std, default_process_std())
    # a kind the model cannot represent, told by the problem, is an error that names it
    with pytest.raises(EstimatorError, match="problem's drivers.*'rl-policy'"):
        estimators.make("gtp-slam", model="plan-deviation").estimate(dataclasses.replace(problem, drivers="rl-policy"))
    # ... and the default model does not read it
    estimators.make("motion-priors").estimate(dataclasses.replace(problem, drivers="rl-policy"))


def test_unknown_drivers_kind_in_the_solver_names_it(open_loop):
    with pytest.raises(EstimatorError, match="'closed-loop'"):
        solve_plan_deviation(open_loop[1], drivers="closed-loop")


@pytest.mark.slow
def test_open_loop_plans_are_a_nash_equilibrium_from_the_estimated_starts(open_loop):
    log, problem = open_loop
    result = solve_plan_deviation(problem, drivers="open-loop", plan_solver="certified")
    assert result.converged
    # the plans: an open-loop Nash equilibrium of the told game (no measurement in it) ...
    gap = nash_gap(result.plan_solution, result.plan_game)
    assert gap.passed, gap.gaps
    assert result.plan_solution.method == "ibr" and result.plan_solution.converged  # the IBR certificate
    # ... from the actual starts' estimate (open-loop drivers plan from where they start)
    np.testing.assert_allclose(result.plan.states[:, 0], result.plan_game.initial_states)
    std = np.where(problem.game.initial_std > 0, problem.game.initial_std, 1.0)
    assert np.abs((result.states[:, 0] - result.plan.states[:, 0]) / std).max() < 0.05
    # the actual trajectories follow the plan's controls and depart from it by the process noise only
    np.testing.assert_allclose(result.controls, result.plan.controls, atol=1e-3)
    assert 0.01 < result.deviation_rms < 2.0
    assert rmse(estimators.make("gtp-slam", model="plan-deviation").estimate(problem), log)["position"] < 0.5


@pytest.mark.slow
def test_feedback_plans_start_at_the_nominal_starts_and_the_feedback_acts(feedback):
    log, problem = feedback
    result = solve_plan_deviation(problem, drivers="feedback")
    assert result.converged and result.start_moves == ()
    # the plans start at the nominal starts (the world's feedback drivers plan from them): the
    # others' prior means, and for the observer not its known actual start
    np.testing.assert_allclose(result.plan_game.initial_states, problem.nominal_starts)
    others = np.arange(problem.n_players) != problem.observer
    np.testing.assert_allclose(problem.nominal_starts[others], problem.game.initial_states[others])
    assert np.abs(problem.nominal_starts[problem.observer] - problem.game.initial_states[problem.observer]).max() > 0
    np.testing.assert_allclose(result.states[problem.observer, 0], problem.game.initial_states[problem.observer])
    assert nash_gap(result.plan_solution, result.plan_game).passed
    n, k = problem.n_players, problem.horizon
    assert result.plan.gains.shape == (k, n, 3 * n)
    # the applied controls are the feedback strategy's: u = u^p − P (x − x^p) where the law is linear
    # (no pair near the re-linearisation trigger, no clip) ...
    dev = result.states[:, :k] - result.plan.states[:, :k]
    expected = result.plan.controls - np.einsum("kic,kc->ik", result.plan.gains, dev.transpose(1, 0, 2).reshape(k, -1))
    flags = result.plan.flags
    linear = (flags.relinearise == 0) & ~flags.clipped.any(axis=1)
    assert linear.any() and not linear.all()
    np.testing.assert_allclose(result.controls[:, linear], expected[:, linear], atol=1e-3)
    # ... elsewhere the mixture of the linear and the re-linearised law (the world's own), within its tie
    x = result.states[:, :k].transpose(1, 0, 2)
    active = np.ones((k, n), dtype=bool)
    relinearised = result.plan.law.law_controls(np.arange(k), x, active, np.ones(k, dtype=bool)).T
    mean = expected + flags.relinearise * (relinearised - expected)
    assert np.all(np.abs(result.controls - mean)[:, ~linear] < 5.0 * flags.sigma.T[:, ~linear] + 1e-4)
    assert (
        rmse(estimators.make("potential", model="plan-deviation", drivers="feedback").estimate(problem), log)[
            "position"
        ]
        < 0.5
    )


@pytest.mark.slow
def test_estimators_take_the_model_option_with_covariances(open_loop):
    log, problem = open_loop
    for spec in (
        "gtp-slam:model=plan-deviation",
        "potential:model=plan-deviation",
        "motion-priors:model=plan-deviation",
    ):
        name, options = estimators.registry.parse_spec(spec)
        est = estimators.make(name, covariances=True, **options).estimate(problem)
        extra = est.diagnostics.extra
        assert extra["model"] == "plan-deviation" and extra["drivers"] == "open-loop"
        assert est.diagnostics.converged and np.isfinite(est.diagnostics.potential)
        assert extra["covariance_issue"] == ""
        cov = est.covariances.states
        np.testing.assert_array_equal(cov[problem.observer, 0], 0.0)  # the known start
        assert np.all(np.linalg.eigvalsh(cov[:, 1:]) > 0)
        assert np.all(np.linalg.eigvalsh(est.covariances.landmarks) > 0)
    assert extra["interactions"] is False  # motion-priors: the ablation on the same split
    ablation = estimators.make("motion-priors", model="plan-deviation").estimate(problem)
    stripped = dataclasses.replace(problem, game=problem.game.without_interactions())
    same = estimators.make("gtp-slam", model="plan-deviation").estimate(stripped)
    np.testing.assert_allclose(ablation.states, same.states, atol=1e-12)


@pytest.mark.slow
def test_non_convergence_is_diagnosed_not_a_nan(open_loop):
    _, problem = open_loop
    est = estimators.make("potential", model="plan-deviation", max_iterations=1, start_iterations=1).estimate(problem)
    assert not est.diagnostics.converged
    assert np.all(np.isfinite(est.states)) and np.all(np.isfinite(est.landmarks))
    assert est.diagnostics.extra["plan_converged"] is False or est.diagnostics.extra["deviation_converged"] is False


@pytest.mark.slow
def test_the_default_model_is_unchanged(open_loop):
    _, problem = open_loop
    default = estimators.make("gtp-slam").estimate(problem)
    actual = estimators.make("gtp-slam", model="actual").estimate(problem)
    np.testing.assert_array_equal(default.states, actual.states)
    assert "model" not in default.diagnostics.extra


@pytest.mark.slow
def test_the_inverse_runs_on_the_plan_deviation_model(open_loop):
    log, problem = open_loop
    est = estimators.make("gtp-slam-inverse", model="plan-deviation").estimate(problem)
    assert est.diagnostics.extra["model"] == "plan-deviation"
    assert est.diagnostics.extra["objective_error"] == ""
    # told its first solve "free-lanes", the plans keep their lanes and the process noise has to
    # make every lane change: the default for this model is the nominal first solve
    assert rmse(est, log)["position"] < 0.5


@pytest.mark.slow
def test_the_start_fit_says_which_stop_fired(open_loop, monkeypatch):
    """Converged only at a step below ``start_tol``: a fit cut off while ``J`` still falls along
    its step is not converged; a step that does not lower ``J`` is retried with every column a
    secant, and if that one does not either, the fit stops unconverged (``no-descent``)."""
    import estimators.plan_deviation as pd

    _, problem = open_loop
    done = solve_plan_deviation(problem, start_iterations=1)
    assert len(done.start_moves) >= 2  # J fell along the first step: it was accepted ...
    assert done.start_moves[0] > 0.05
    cut = solve_plan_deviation(problem, start_iterations=0)
    assert (cut.start_stop, cut.converged) == ("iterations", False)  # ... so stopping before it is not converged
    assert cut.start_moves == done.start_moves[:1]
    full = solve_plan_deviation(problem)
    assert full.converged and full.start_stop == "tolerance" and full.start_moves[-1] < 0.05
    extra = pd.plan_deviation_extra(full, "open-loop")
    assert extra["start_stop"] == "tolerance" and extra["start_secant_passes"] == list(full.secant_passes)
    monkeypatch.setattr(pd, "LINE_SEARCH_STEPS", 0)  # no trial step lowers J
    stuck = solve_plan_deviation(problem)
    assert (stuck.start_stop, stuck.converged, stuck.secant_passes) == ("no-descent", False, (1,))
    assert len(stuck.start_moves) == 2 and np.all(np.isfinite(stuck.states))


# --- feedback drivers as the world drives them: the clip and the re-linearisation


def _small_law(**told):
    """A feedback law of a small game that re-linearises whenever a pair is closer than planned."""
    from estimators.plan_deviation import feedback_law

    held = held_starts(small_game())
    return feedback_law(held, solve_potential(held), {"relinearise_ratio": 1.0, "relinearise_distance": 1e3, **told})


def test_the_feedback_law_term_is_the_world_s_law_and_its_jacobians_match_finite_differences():
    law = _small_law(relinearise_horizon=3)
    game, plan_sol = law.game, law.solution
    rng = np.random.default_rng(7)
    states = plan_sol.states + rng.normal(scale=[0.8, 0.8, 0.02], size=plan_sol.states.shape)
    states[:, 0] = game.initial_states
    n, k = game.n_players, game.horizon
    cov = np.broadcast_to(0.5**2 * np.eye(2), (n, k + 1, 2, 2))
    flags = feedback_flags(law, states, cov)
    p = flags.relinearise
    assert np.any((p > 0.01) & (p < 0.99)), p  # some uncertain steps: the mixture is exercised
    assert np.all(flags.sigma >= TIE_STD) and np.any(flags.sigma > 1.5 * TIE_STD)  # widened where uncertain
    # without covariances the trigger is the drivers' own test on the states
    x = states[:, :k].transpose(1, 0, 2)
    world = law.closer_than_planned(np.arange(k), x, np.ones((k, n), dtype=bool))
    np.testing.assert_array_equal(trigger_probability(law, states), world.astype(float))
    # the term's residual at the flags' states is (u − mixture mean) / σ, the mean that of the two laws
    plan = Plan(plan_sol.states, plan_sol.controls, law.gains.P, law=law, flags=flags)
    controls = plan_sol.controls + rng.normal(scale=1e-4, size=plan_sol.controls.shape)
    problem = build_deviation_problem(game, plan, np.array([0.02, 0.02, 1e-3]), states, controls, None, None)
    (term,) = [t for t in problem.terms if isinstance(t, FeedbackControlTerm)]
    active = np.ones((k, n), dtype=bool)
    linear = law.law_controls(np.arange(k), x, active, np.zeros(k, dtype=bool))
    relinearised = law.law_controls(np.arange(k), x, active, np.ones(k, dtype=bool))
    mean = linear + p[:, None] * (relinearised - linear)
    mean = np.where(flags.clipped != 0, flags.clipped * law.max_yaw_rate, mean)
    term.prime(states, controls, None)
    try:
        residuals = np.array([f.whitenedError(problem.initial_values()) for f in term.factors]).reshape(n, k)
    finally:
        term.unprime()
    np.testing.assert_allclose(residuals, (controls - mean.T) / flags.sigma.T, rtol=1e-9, atol=1e-6)
    values = problem.initial_values()
    for factor in term.factors:
        for a, b in zip(analytic_jacobians(factor, values), numerical_jacobians(factor, values), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4 * np.abs(b).max())


def test_the_re_linearised_law_is_computed_once_per_point_and_the_same_as_without_the_cache(monkeypatch):
    import gtpslam_env.solver.plan_deviation as pd

    law = _small_law(relinearise_horizon=3)
    game, plan_sol = law.game, law.solution
    rng = np.random.default_rng(11)
    states = plan_sol.states + rng.normal(scale=[0.8, 0.8, 0.02], size=plan_sol.states.shape)
    states[:, 0] = game.initial_states
    n, k = game.n_players, game.horizon
    cov = np.broadcast_to(0.5**2 * np.eye(2), (n, k + 1, 2, 2))
    flags = feedback_flags(law, states, cov)
    some = np.flatnonzero(flags.relinearise > 0)
    assert some.size
    x = states[:, :k].transpose(1, 0, 2)
    calls = []
    real = pd.relinearised_law
    monkeypatch.setattr(pd, "relinearised_law", lambda *a, **kw: calls.append(a[1]) or real(*a, **kw))
    # the flags' own states: seeded by feedback_flags, no window solved again; the value is the law's
    np.testing.assert_allclose(flags.law_at(law, some, x[some]), real(law, some, x[some]), rtol=0, atol=1e-12)
    assert calls == []
    moved = x[some] + 1e-3
    first = flags.law_at(law, some, moved)
    first[:] = np.nan  # the caller's copy: the cache is not changed through it
    np.testing.assert_array_equal(flags.law_at(law, some, moved), real(law, some, moved))
    assert len(calls) == 1
    # the deviation problem's cost and linearisation with the cache equal a problem with a cold cache
    plan = Plan(plan_sol.states, plan_sol.controls, law.gains.P, law=law, flags=flags)
    controls = plan_sol.controls + rng.normal(scale=1e-4, size=plan_sol.controls.shape)
    sigma_w = np.array([0.02, 0.02, 1e-3])
    warm_problem = build_deviation_problem(game, plan, sigma_w, states, controls, None, None)

    def cold_cost(at):
        cold = dataclasses.replace(plan, flags=dataclasses.replace(flags, law_cache={}))
        return build_deviation_problem(game, cold, sigma_w, states, controls, None, None).cost(at, controls, None)

    for at in (states, states, states + 1e-3, states + 1e-3):  # each point's second time from the cache
        assert warm_problem.cost(at, controls, None) == cold_cost(at)
    assert len(flags.law_cache) <= pd.LAW_CACHE_SIZE


def test_the_re_linearised_law_s_forward_jacobian_is_the_central_one_to_its_accuracy():
    from gtpslam_env.solver.plan_deviation import relinearised_law

    law = _small_law(relinearise_horizon=3)
    rng = np.random.default_rng(5)
    k = law.horizon
    states = law.solution.states + rng.normal(scale=[0.5, 0.5, 0.02], size=law.solution.states.shape)
    steps = np.arange(0, k, 2)
    x = states[:, :k].transpose(1, 0, 2)[steps]
    u_c, central = relinearised_law(law, steps, x, jacobian=True, differences="central")
    u_f, forward = relinearised_law(law, steps, x, jacobian=True, differences="forward")
    np.testing.assert_array_equal(u_f, u_c)  # the same law at the states
    np.testing.assert_array_equal(u_f, relinearised_law(law, steps, x))
    assert np.abs(central).max() > 0.05  # the Jacobian is not trivially small
    np.testing.assert_allclose(forward, central, rtol=0, atol=1e-6 * np.abs(central).max())
    with pytest.raises(ValueError, match="differences must be 'forward' or 'central', got 'backward'"):
        relinearised_law(law, steps, x, jacobian=True, differences="backward")
    # the flags without the Jacobian, then with it, are the flags with it
    cov = np.broadcast_to(0.5**2 * np.eye(2), states.shape[:2] + (2, 2))
    whole = feedback_flags(law, states, cov)
    bare = feedback_flags(law, states, cov, jacobian=False)
    assert bare.jacobian is None and np.any(whole.relinearise > 0)
    later = with_law_jacobian(law, bare, states)
    for name in ("relinearise", "clipped", "sigma", "jacobian"):
        np.testing.assert_array_equal(getattr(later, name), getattr(whole, name))
    assert later.law_cache is bare.law_cache


def test_the_plans_are_kept_by_the_game_s_content_and_handed_out_as_copies():
    from estimators.plan_deviation import clear_plan_cache, game_content_key, plan_cache

    game = held_starts(small_game())
    key = game_content_key(game, "first plans", (1, None))
    assert key == game_content_key(dataclasses.replace(game), "first plans", (1, None))
    lanes = game.lane_targets.copy()
    lanes[0, -1] += 1e-12
    for other in (
        dataclasses.replace(game, lane_targets=lanes),  # one array element
        dataclasses.replace(game, sigma_interaction=game.sigma_interaction * (1 + 1e-15)),  # a scalar
        dataclasses.replace(game, sigma_dynamics=np.array(game.sigma_dynamics, dtype=np.float32)),  # a dtype
    ):
        assert game_content_key(other, "first plans", (1, None)) != key
    assert game_content_key(game, "first plans", (2, None)) != key  # the solver's settings
    clear_plan_cache()
    calls = []

    def solve():
        calls.append(1)
        return solve_potential(game)

    first = plan_cache(key, solve)
    first.states[:] = np.nan  # the caller's copy
    second = plan_cache(key, solve)
    assert len(calls) == 1 and np.all(np.isfinite(second.states))
    np.testing.assert_array_equal(second.states, solve_potential(game).states)
    clear_plan_cache()
    plan_cache(key, solve)
    assert len(calls) == 2


def test_the_told_feedback_law_reaches_the_model_and_bad_values_are_named():
    import inspect

    from agents.feedback import FeedbackNash

    law = _small_law(relinearise_horizon=4, max_yaw_rate=0.3)
    assert (law.relinearise_ratio, law.relinearise_horizon, law.max_yaw_rate) == (1.0, 4, 0.3)
    # a parameter not told is the drivers' own default (not a copy of it)
    default = inspect.signature(FeedbackNash).parameters["relinearise_iterations"].default
    assert law.relinearise_iterations == default
    with pytest.raises(EstimatorError, match="relinearise_ratio"):
        _small_law(relinearise_ratio=2.0)
    with pytest.raises(ValueError, match="'relinearise_raito'"):
        check_feedback_law({"relinearise_raito": 0.8})
    with pytest.raises(ValueError, match="relinearise_distance must be a finite number"):
        check_feedback_law({"relinearise_distance": float("nan")})
    assert check_feedback_law(None) is None


@pytest.fixture(scope="module")
def feedback_estimate(feedback):
    log, problem = feedback
    return solve_plan_deviation(problem, drivers="feedback", plan_solver="certified", covariances=True)


def _world_strategies(log):
    from agents.feedback import feedback_strategies
    from gtpslam_env.config import validate_config
    from gtpslam_env.scenario import make_scenario

    return feedback_strategies(make_scenario(validate_config(log.config), log.seed))


@pytest.mark.slow
def test_the_model_s_trigger_is_the_world_s_on_an_episode_that_re_linearises(feedback, feedback_estimate):
    log, problem = feedback
    world = _world_strategies(log)
    k, n = log.steps, log.n_vehicles
    truth = log.states[:, :k].transpose(1, 0, 2)
    fired = world.closer_than_planned(np.arange(k), truth, np.ones((k, n), dtype=bool))
    assert fired.any() and not fired.all()  # the episode re-linearises at some steps, not all
    law = feedback_estimate.plan.law
    # the plans are the drivers' own solve (IBR from the nominal starts): the world's equilibrium
    np.testing.assert_allclose(feedback_estimate.plan.states, world.solution.states, rtol=0, atol=1e-9)
    assert feedback_estimate.plan_solution.method == "ibr"
    # the model's law, built from the told problem, tests the world's trigger: on the true states the same steps
    np.testing.assert_array_equal(trigger_probability(law, log.states) > 0.5, fired)
    # on the estimate, each step's flag is the world's or uncertain (its tie widened)
    flags = feedback_estimate.plan.flags
    assert feedback_estimate.converged and feedback_estimate.flags_settled and feedback_estimate.flag_passes >= 2
    assert len(feedback_estimate.flag_moves) == feedback_estimate.flag_passes - 1
    assert feedback_estimate.flag_moves[-1] < FLAG_TOL
    differ = np.flatnonzero((flags.relinearise > 0.5) != fired)
    assert set(differ.tolist()) <= set(flags.uncertain_steps), (differ, flags.uncertain_steps)
    assert set(np.flatnonzero(fired).tolist()) <= set(np.flatnonzero(flags.relinearise > 0.0).tolist())


@pytest.mark.slow
def test_the_logged_controls_are_inside_the_loosened_tie(feedback, feedback_estimate):
    log, problem = feedback
    result = feedback_estimate
    k = log.steps
    plan = result.plan

    def tie_residuals(p):
        dp = build_deviation_problem(
            result.plan_game, p, np.array([0.02, 0.02, 1e-4]), log.states, log.controls, None, None
        )
        (term,) = [t for t in dp.terms if isinstance(t, FeedbackControlTerm)]
        term.prime(log.states, log.controls, None)
        try:
            return np.array([f.whitenedError(dp.initial_values())[0] for f in term.factors])
        finally:
            term.unprime()

    # the world's applied controls against the model's law on the true states: within a few σ of the tie
    # (σ widened where the estimate leaves the step's flag uncertain, TIE_STD where the law is exact) ...
    told = tie_residuals(plan)
    assert np.abs(told).max() < 5.0, np.abs(told).max()
    # ... while the linear law alone (no clip, no re-linearisation) misses them by hundreds of σ
    linear = tie_residuals(dataclasses.replace(plan, law=None, flags=None))
    assert np.abs(linear).max() > 100.0
    assert rmse(estimators.make("gtp-slam", model="plan-deviation").estimate(problem), log)["position"] < 0.5
    assert result.covariances is not None and np.all(np.isfinite(result.covariances.states[1:, 1:]))
    assert k == result.plan.flags.relinearise.size


@pytest.mark.slow
def test_the_open_loop_path_does_not_read_the_feedback_law(open_loop):
    _, problem = open_loop
    a = solve_plan_deviation(problem, drivers="open-loop")
    b = solve_plan_deviation(
        dataclasses.replace(problem, feedback_law={"relinearise_ratio": 1.0, "relinearise_distance": 1e3}),
        drivers="open-loop",
    )
    for x, y in ((a.states, b.states), (a.controls, b.controls), (a.landmarks, b.landmarks)):
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12)
    assert a.plan.law is None and a.plan.flags is None and a.flag_passes == 0


def test_a_log_without_the_feedback_law_reads_with_the_defaults(tmp_path, feedback):
    import json

    from gtpslam_env.datasets.problem_io import read_problem, write_problem
    from gtpslam_env.log import EpisodeLog
    from gtpslam_env.log_io import LogFormatError

    log, problem = feedback
    assert log.feedback_law == {
        "max_yaw_rate": 0.5,
        "relinearise_ratio": 0.85,
        "relinearise_distance": 8.0,
        "relinearise_horizon": 20,
        "relinearise_iterations": 1,
    }  # as the world's drivers drove
    assert problem.feedback_law == log.feedback_law
    assert EpisodeLog.load(log.save(tmp_path / "new.npz")).feedback_law == log.feedback_law
    assert read_problem(write_problem(problem, tmp_path / "p.npz", log.config)).feedback_law == log.feedback_law
    # a log recorded before the law was: only the config's clip is told, the rest are the drivers' defaults
    old = dataclasses.replace(log, feedback_law=None)
    loaded = EpisodeLog.load(old.save(tmp_path / "old.npz"))
    assert loaded.feedback_law is None
    assert loaded.problem().feedback_law == {"max_yaw_rate": log.config["max_yaw_rate"]}
    from estimators.plan_deviation import feedback_law

    held = held_starts(problem.game, problem.nominal_starts)
    law = feedback_law(held, solve_potential(held), loaded.problem().feedback_law)
    assert (law.relinearise_ratio, law.relinearise_distance, law.relinearise_horizon) == (0.85, 8.0, 20)
    # a malformed law in a file is named
    path = tmp_path / "bad.npz"
    with np.load(tmp_path / "new.npz") as data:
        arrays = {name: data[name] for name in data.files}
    header = json.loads(str(arrays["header"]))
    header["feedback_law"] = {"relinearise_ratio": "high"}
    arrays["header"] = np.array(json.dumps(header))
    np.savez(path, **arrays)
    with pytest.raises(LogFormatError, match="relinearise_ratio"):
        EpisodeLog.load(path)


@pytest.mark.slow
def test_a_second_estimate_from_the_kept_plans_is_the_first(feedback, feedback_estimate):
    from estimators.plan_deviation import clear_plan_cache

    _, problem = feedback
    clear_plan_cache()
    cold = solve_plan_deviation(problem, drivers="feedback", plan_solver="certified", covariances=True)
    warm = solve_plan_deviation(problem, drivers="feedback", plan_solver="certified", covariances=True)
    for name in ("states", "controls", "landmarks"):
        np.testing.assert_array_equal(getattr(cold, name), getattr(warm, name))
    np.testing.assert_array_equal(cold.covariances.states, warm.covariances.states)
    np.testing.assert_array_equal(cold.states, feedback_estimate.states)
    assert (cold.lm_iterations, cold.ibr_rounds) == (warm.lm_iterations, warm.ibr_rounds)
