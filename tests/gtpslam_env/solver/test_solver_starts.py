"""Start conditioning: the envelope theorem behind the start gradient, the moved priors,
and that the game cannot push an unseen player's start while a seen one is still fitted."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.linalg

from gtpslam_env import game as G
from gtpslam_env.solver import LMOptions, solve_potential
from gtpslam_env.solver.ibr import PotentialSolver, dead_reckoning
from gtpslam_env.solver.lm import _damping
from gtpslam_env.solver.starts import (
    START_STOPS,
    _Columns,
    _start_last_orderings,
    equilibrium_push,
    held_starts,
    newton_start_conditioned,
    predict,
    shifted_start_priors,
    solve_start_conditioned,
    start_gradient,
    start_sensitivity,
    start_steps_stalled,
    upper_solve_loop,
)
from gtpslam_env.solver.variables import state_key
from tests.helpers import check_measured, make_measurements, small_game

TIGHT = LMOptions(max_iterations=200, relative_tol=1e-14, absolute_tol=1e-14, step_tol=1e-12)


def _crowded_game(horizon: int = 12):
    """Three players close together (1/d matters), player 0's start known, 1 and 2 uncertain."""
    g = small_game(n=3, horizon=horizon, free_initial=(False, True, True), seed=2)
    initial = np.array([[10.0, 4.0, 0.0], [16.0, 4.0, 0.0], [4.0, 4.0, 0.0]])
    return replace(g, initial_states=initial, lane_targets=np.full_like(g.lane_targets, 4.0))


@pytest.mark.slow
def test_start_gradient_is_the_gradient_of_the_prediction_value():
    """Envelope theorem: ∂P/∂x_0 at the prediction equals dV/dx_0, V(x_0) = min_z P(z; x_0),
    measured by re-solving the prediction from perturbed starts."""
    game = _crowded_game()
    pred = predict(game, lm_options=TIGHT)
    g = start_gradient(game, pred.states, pred.controls)
    h = 1e-3
    for i, d in ((1, 0), (2, 0), (1, 1)):
        values = []
        for s in (h, -h):
            x0 = game.initial_states.copy()
            x0[i, d] += s
            sol = predict(replace(game, initial_states=x0), initial=pred, lm_options=TIGHT)
            values.append(G.potential(sol.states, sol.controls, held_starts(game, x0)))
        assert g[i, d] == pytest.approx((values[0] - values[1]) / (2 * h), rel=1e-3, abs=1e-6)
    assert abs(g[1, 0]) > 1.0  # the 1/d push is material here (the player ahead is pushed forward)


def test_moved_prior_adds_the_constant_force_minus_g():
    game = _crowded_game()
    g = np.array([[5.0, -3.0, 1.0], [40.0, -2.0, 30.0], [-7.0, 1.0, -9.0]])
    moved = shifted_start_priors(game, g)
    np.testing.assert_array_equal(moved.initial_states[0], game.initial_states[0])  # a known start stays
    rng = np.random.default_rng(0)
    for i in (1, 2):
        x = game.initial_states[i] + rng.normal(size=3) * 0.1
        sigma = game.initial_std[i]

        def grad(mean, x=x, sigma=sigma):
            return 2 * G.initial_residual(x, mean, sigma) / sigma

        np.testing.assert_allclose(grad(moved.initial_states[i]), grad(game.initial_states[i]) - g[i], rtol=1e-9)


def _one_player_seen(game):
    """Measurements of player 1 only (player 2 never seen), from a truth where player 1
    started 0.8 m ahead of and 0.1 m left of its prior mean."""
    true_x0 = game.initial_states[1] + np.array([0.8, 0.1, 0.0])  # player 1 really started elsewhere
    truth = predict(replace(game, initial_states=np.array([game.initial_states[0], true_x0, game.initial_states[2]])))
    rng = np.random.default_rng(3)
    obs = make_measurements(truth.states, np.array([[30.0, -6.0], [60.0, 14.0]]), rng, sigma=0.05)
    rel = obs.relative_returns
    obs = replace(obs, relative_returns=rel.select(rel.target == 1))
    return obs, true_x0


@pytest.mark.regression
@pytest.mark.slow
def test_equilibrium_push_is_the_total_derivative_along_the_equilibrium():
    """dP/dx_0 with the trajectories re-solved (measurements included) from perturbed
    starts, by finite differences, against the Gauss-Newton sensitivity. Gauss-Newton drops
    second-order residual terms: within 3 % or 0.02 (the relative difference is large only on a
    component near 0). The largest relative and absolute differences, measured:
    ``starts.equilibrium_push.largest_fd_difference``."""
    game = _crowded_game()
    obs, _ = _one_player_seen(game)
    landmarks = np.array([[30.0, -6.0], [60.0, 14.0]])
    pred = predict(game)
    sol = solve_potential(game, initial=pred, landmarks=landmarks, measurements=obs, lm_options=TIGHT)
    g = equilibrium_push(game, sol.states, sol.controls, sol.landmarks, obs)
    np.testing.assert_array_equal(g[0], 0.0)  # a known start
    h = 1e-4
    largest = [0.0, 0.0]
    for i, d in ((1, 0), (2, 0), (2, 1)):
        values = []
        for s in (h, -h):
            x0 = sol.states[:, 0].copy()
            x0[i, d] += s
            held = held_starts(game, x0)
            re = solve_potential(held, initial=sol, landmarks=sol.landmarks, measurements=obs, lm_options=TIGHT)
            values.append(G.potential(re.states, re.controls, held))
        fd = (values[0] - values[1]) / (2 * h)
        assert g[i, d] == pytest.approx(fd, rel=0.03, abs=0.02)
        largest = np.maximum(largest, [abs(g[i, d] - fd) / abs(fd), abs(g[i, d] - fd)])
    check_measured("starts.equilibrium_push.largest_fd_difference", largest.tolist())


@pytest.mark.parametrize("push", ["equilibrium", "value"])
@pytest.mark.regression
@pytest.mark.slow
def test_unseen_start_stays_at_its_prior_mean_and_a_seen_one_is_fitted(push):
    """Player 2 is never measured: with free starts the 1/d terms push it away, start
    conditioning keeps it at its prior mean; player 1 is measured and its start follows
    the measurements (the truth here) in both. Measured (``starts.one_player_seen.<push>``):
    player 2's push free and conditioned, player 1's start error free and conditioned [m]."""
    game = _crowded_game()
    obs, true_x0 = _one_player_seen(game)
    landmarks = np.array([[30.0, -6.0], [60.0, 14.0]])

    def joint(g, initial):
        return solve_potential(g, initial=initial[:2], landmarks=initial[2], measurements=obs, lm_options=TIGHT)

    prior_prediction = predict(game)
    guess = (prior_prediction.states, prior_prediction.controls, landmarks)
    free = joint(game, guess)
    cond = solve_start_conditioned(
        game, joint, initial=guess, measurements=obs, push=push, tol=1e-3, max_iterations=20, lm_options=TIGHT
    )
    assert cond.converged and cond.iterations >= 2
    push_free = abs(free.states[2, 0, 0] - game.initial_states[2, 0])
    push_cond = abs(cond.solution.states[2, 0, 0] - game.initial_states[2, 0])
    assert push_free > 2.0 and push_cond < 0.2
    fitted = [abs(sol.states[1, 0, 0] - true_x0[0]) for sol in (free, cond.solution)]
    assert max(fitted) < 0.1  # player 1's start is fitted to the measurements in both
    check_measured(f"starts.one_player_seen.{push}", [push_free, push_cond, *fitted], kind="within")


def test_potential_solver_builds_once_and_solves_as_solve_potential():
    """The joint solves of the fixed point share one graph; each equals solve_potential's."""
    game = _crowded_game()
    obs, _ = _one_player_seen(game)
    landmarks = np.array([[30.0, -6.0], [60.0, 14.0]])
    guess = predict(game)
    solver = PotentialSolver(obs, TIGHT)
    for g in (np.zeros((3, 3)), np.array([[0.0, 0.0, 0.0], [40.0, -2.0, 30.0], [-7.0, 1.0, -9.0]])):
        shifted = shifted_start_priors(game, g)
        ours = solver(shifted, (guess.states, guess.controls, landmarks))
        ref = solve_potential(shifted, initial=guess, landmarks=landmarks, measurements=obs, lm_options=TIGHT)
        # the same minimum; the elimination ordering differs (round-off): measured 1.4e-6 m
        np.testing.assert_allclose(ours.states, ref.states, atol=1e-5)
        np.testing.assert_allclose(ours.landmarks, ref.landmarks, atol=1e-5)
        assert ours.potential == pytest.approx(ref.potential, rel=1e-9)
    assert solver.builds == 1
    solver(replace(game, sigma_interaction=2 * game.sigma_interaction), (guess.states, guess.controls, landmarks))
    assert solver.builds == 2  # another game: built anew


@pytest.mark.regression
def test_interleaved_fixed_point_reaches_the_nested_one():
    """One LM loop with a push per step reaches the fixed point of full solves between pushes,
    with fewer linearisations."""
    game = _crowded_game()
    obs, _ = _one_player_seen(game)
    landmarks = np.array([[30.0, -6.0], [60.0, 14.0]])
    guess = predict(game)
    initial = (guess.states, guess.controls, landmarks)
    runs = {}
    for interleave in (False, True):
        runs[interleave] = solve_start_conditioned(
            game,
            PotentialSolver(obs, TIGHT),
            initial=initial,
            measurements=obs,
            tol=1e-4,
            max_iterations=30,
            lm_options=TIGHT,
            interleave=interleave,
        )
    nested, interleaved = runs[False], runs[True]
    assert nested.converged and interleaved.converged
    assert interleaved.iterations >= 2  # the pushes were interleaved, not a single solve
    np.testing.assert_allclose(interleaved.solution.states, nested.solution.states, atol=2e-3)
    # the moved prior means: the unseen player's is the least determined (millimetres apart)
    np.testing.assert_allclose(interleaved.game.initial_states, nested.game.initial_states, atol=1e-2)
    apart = np.abs(interleaved.game.initial_states - nested.game.initial_states).max()
    check_measured("starts.interleaved.prior_means_apart", apart)
    # the result is an equilibrium of the game it returns: its push there is the one the priors were moved by
    g = equilibrium_push(game, *initial_arrays_of(interleaved.solution), obs)
    np.testing.assert_allclose(g, interleaved.push, atol=0.05 * np.abs(interleaved.push).max())
    assert interleaved.lm_iterations < nested.lm_iterations


def test_newton_reaches_the_fixed_point_itself_from_any_guess():
    """The bilevel Gauss-Newton loop, from dead reckoning or from the prediction (no seed push,
    no separate first solve), reaches the nested fixed point (full solves between pushes, run to
    1e-6): the same point from both guesses, an equilibrium of the game it returns (the push at the
    result is the one the priors were moved by), the unseen start at its prior mean and the seen
    one fitted, in a tenth of the linearisations. Measured: states 2e-6 apart, the push consistent
    to 2e-10 of its size, 11 against 117 linearisations."""
    game = _crowded_game()
    obs, true_x0 = _one_player_seen(game)
    landmarks = np.array([[30.0, -6.0], [60.0, 14.0]])
    prediction = predict(game)
    nested = solve_start_conditioned(
        game,
        PotentialSolver(obs, TIGHT),
        initial=(prediction.states, prediction.controls, landmarks),
        measurements=obs,
        tol=1e-6,
        max_iterations=40,
        lm_options=TIGHT,
        interleave=False,
    )
    assert nested.converged
    runs = []
    for guess in (dead_reckoning(game), (prediction.states, prediction.controls)):
        run = newton_start_conditioned(
            game, PotentialSolver(obs, TIGHT), initial=(*guess, landmarks), tol=1e-6, lm_options=TIGHT
        )
        assert run.converged and run.moves[-1] < 1e-6 and run.solution.converged and run.stop == "tolerance"
        np.testing.assert_allclose(run.solution.states, nested.solution.states, rtol=0, atol=1e-4)
        np.testing.assert_allclose(run.game.initial_states, nested.game.initial_states, rtol=0, atol=1e-3)
        g = equilibrium_push(game, *initial_arrays_of(run.solution), obs)
        np.testing.assert_allclose(g, run.push, rtol=0, atol=1e-6 * np.abs(run.push).max())
        assert run.lm_iterations * 5 < nested.lm_iterations
        assert abs(run.solution.states[2, 0, 0] - game.initial_states[2, 0]) < 0.05  # unseen: at its prior mean
        assert abs(run.solution.states[1, 0, 0] - true_x0[0]) < 0.05  # seen: fitted to the measurements
        runs.append(run)
    np.testing.assert_allclose(runs[0].solution.states, runs[1].solution.states, rtol=0, atol=1e-5)


def test_newton_without_measurements_keeps_every_start_at_its_prior_mean():
    """Nothing measured: the starts' only evidence is their prior, and the game exerts no force on
    them, so each stays at its prior mean (the prediction)."""
    game = _crowded_game()
    run = newton_start_conditioned(game, PotentialSolver(None, TIGHT), initial=(*dead_reckoning(game), None), tol=1e-6)
    assert run.converged
    np.testing.assert_allclose(run.solution.states[:, 0], game.initial_states, atol=1e-4)


def test_newton_with_every_start_known_is_one_solve():
    game = replace(_crowded_game(), initial_std=np.zeros((3, 3)))
    run = newton_start_conditioned(game, PotentialSolver(None, TIGHT), initial=(*dead_reckoning(game), None))
    assert run.converged and run.iterations == 1 and run.stop == "not-fitted"
    np.testing.assert_array_equal(run.push, 0.0)
    np.testing.assert_allclose(run.solution.states, solve_potential(game, lm_options=TIGHT).states, atol=1e-6)


# the start moves of the Newton loop on the dense road at σ 1 (benchmark runs 0, 1 and 3), prior σ, measured
# before the stall rule (and with the LM damping from λ = 1)
STALLED_RUN_0 = [0.2446, 0.4482, 0.0947, 0.0999, 0.0414, 0.0102, 0.0048, 0.001, 0.0021, 0.0024, 0.0024, 0.0024]
CONVERGING_RUN_1 = [0.4864, 0.3106, 0.1367, 0.0975, 0.0653, 0.014, 0.004, 0.0013, 0.0003]
STALLED_RUN_3 = [0.377, 0.1766, 0.1049, 0.1196, 0.0284, 0.0079, 0.0049, 0.0024, 0.0023, 0.0023, 0.0023]


def _first_stall(moves, tol=1e-3):
    return next((k + 1 for k in range(len(moves)) if start_steps_stalled(moves[: k + 1], tol)), None)


def test_stall_rule_fires_on_a_repeated_step_near_the_tolerance_only():
    """The measured dense-road traces: the two that flip at 0.0023-0.0024 prior σ stall at their
    third repeated step (iterations 11 and 11 of 120), the converging one never does; steps that stop
    contracting far from the tolerance (the loop's first iterations) or too few of them do not count."""
    assert _first_stall(STALLED_RUN_0) == 11
    assert _first_stall(STALLED_RUN_3) == 11
    assert _first_stall(CONVERGING_RUN_1) is None
    assert not start_steps_stalled([0.3, 0.45, 0.5, 0.5], 1e-3)  # not contracting, but far from tol
    assert not start_steps_stalled([0.002, 0.002, 0.002], 1e-3)  # fewer steps than the window
    assert start_steps_stalled([0.002, 0.002, 0.002, 0.002], 1e-3)
    assert not start_steps_stalled([0.004, 0.0035, 0.003, 0.0025], 1e-3)  # still contracting by 12-17 % a step
    assert "stalled" in START_STOPS


def test_fixed_point_reports_why_it_stopped():
    game = _crowded_game()
    obs, _ = _one_player_seen(game)
    guess = predict(game)
    initial = (guess.states, guess.controls, np.array([[30.0, -6.0], [60.0, 14.0]]))
    for max_iterations, stop in ((30, "tolerance"), (1, "iterations")):
        run = solve_start_conditioned(
            game,
            PotentialSolver(obs, TIGHT),
            initial=initial,
            measurements=obs,
            tol=1e-4,
            lm_options=TIGHT,
            max_iterations=max_iterations,
        )
        assert run.stop == stop and run.converged == (stop == "tolerance")
    short = replace(TIGHT, max_iterations=2)
    run = newton_start_conditioned(game, PotentialSolver(obs, short), initial=initial, tol=1e-6, lm_options=short)
    assert run.stop == "iterations" and not run.converged and len(run.moves) == 2


def initial_arrays_of(solution):
    return solution.states, solution.controls, solution.landmarks


def _crowded_partial_elimination():
    """A crowded game's damped joint system (λ = 1e-3) with players 1 and 2's starts eliminated last:
    ``(damped graph, partial Bayes net, columns, start keys, layout)``."""
    game = _crowded_game()
    obs, _ = _one_player_seen(game)
    landmarks = np.array([[30.0, -6.0], [60.0, 14.0]])
    states, controls = dead_reckoning(game)
    solver = PotentialSolver(obs, TIGHT)
    drivers, measured = solver.parts(game, states, controls, landmarks)
    lin_d, lin_m, problem = solver.linearize_parts(game, states, controls, landmarks)
    starts = [state_key(i, 0) for i in (1, 2)]
    z_order, _ = _start_last_orderings(drivers, measured, starts)
    damped = gtsam.GaussianFactorGraph()
    for part in (lin_d, lin_m, _damping(problem.layout, 1e-3)):
        damped.push_back(part)
    bayes, _ = damped.eliminatePartialSequential(z_order)
    columns = _Columns(problem.layout, lin_m.keys())
    return damped, bayes, columns, starts, problem.layout


def test_start_sensitivity_is_one_back_substitution_per_start_component():
    """The Newton loop's ``W = ∂δ/∂δx_0`` from one triangular solve with every start component's
    right-hand side equals the response of the damped system's exact solution to each unit start step
    (one back-substitution of the partial elimination's Bayes net each), and it solves the damped
    system's other rows: ``H_zz W_z = −H_zx``."""
    damped, bayes, columns, starts, layout = _crowded_partial_elimination()
    x_rows = columns.rows(starts)
    w = start_sensitivity(bayes, columns.size, columns.frontal_entries(layout, bayes), x_rows)

    def given(dx):
        out = gtsam.VectorValues()
        for q, key in enumerate(starts):
            out.insert(key, dx[3 * q : 3 * q + 3])
        return out

    zero = bayes.optimize(given(np.zeros(6))).vector()
    expected = np.stack([bayes.optimize(given(np.eye(6)[c])).vector() - zero for c in range(6)], axis=1)
    assert np.abs(expected).max() > 0.1  # the starts move the trajectories
    np.testing.assert_allclose(w, expected, rtol=0, atol=1e-9 * np.abs(expected).max())
    np.testing.assert_array_equal(w[x_rows], np.eye(6))
    ijs = damped.sparseJacobian_()
    a = np.zeros((int(ijs[0].max()), columns.size + 1))
    np.add.at(a, (ijs[0].astype(int) - 1, ijs[1].astype(int) - 1), ijs[2])
    h = a[:, :-1].T @ a[:, :-1]
    z_rows = np.setdiff1d(np.arange(columns.size), x_rows)
    residual = h[np.ix_(z_rows, np.arange(columns.size))] @ w
    np.testing.assert_allclose(residual, 0.0, atol=1e-8 * np.abs(h).max())


def _upper_triangular(n: int, seed: int) -> scipy.sparse.csr_matrix:
    """A sparse upper-triangular matrix with a well-conditioned diagonal and an entry below it
    (which the solve must not read), as a conditional's ``[R S]`` rows are not."""
    rng = np.random.default_rng(seed)
    dense = np.triu(rng.normal(size=(n, n)) * (rng.random((n, n)) < 0.3), k=1)
    dense[np.arange(n), np.arange(n)] = rng.uniform(1.0, 3.0, size=n) * rng.choice([-1.0, 1.0], size=n)
    return scipy.sparse.csr_matrix(dense)


def test_upper_solve_loop_equals_scipys_triangular_solve():
    """The back-substitution behind the compiled sensitivity solve equals
    ``scipy.sparse.linalg.spsolve_triangular`` (the reference) for every right-hand side at once,
    and solves ``R X = B``."""
    r = _upper_triangular(40, seed=3)
    rhs = np.random.default_rng(4).normal(size=(40, 7))
    x = upper_solve_loop(r.indptr, r.indices, r.data, rhs)
    expected = scipy.sparse.linalg.spsolve_triangular(r.tocsc(), rhs, lower=False)
    np.testing.assert_allclose(x, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(r @ x, rhs, atol=1e-10)
    lower = r.toarray()
    lower[5, 2] = 100.0  # below the diagonal: not read
    below = scipy.sparse.csr_matrix(lower)
    np.testing.assert_array_equal(upper_solve_loop(below.indptr, below.indices, below.data, rhs), x)


def test_start_sensitivity_compiled_equals_the_scipy_path(monkeypatch):
    """``start_sensitivity`` with the compiled back-substitution (the ``fast`` extra) and with SciPy's
    triangular solve (numba absent or ``GTPSLAM_JIT=0``) give the same ``W`` to round-off."""
    from gtpslam_env.solver import starts as starts_module

    if starts_module.UPPER_SOLVE_KERNEL is None:
        pytest.skip("numba is not installed (the `fast` extra) or GTPSLAM_JIT=0")
    _, bayes, columns, starts, layout = _crowded_partial_elimination()
    args = (bayes, columns.size, columns.frontal_entries(layout, bayes), columns.rows(starts))
    compiled = start_sensitivity(*args)
    monkeypatch.setattr(starts_module, "UPPER_SOLVE_KERNEL", None)
    reference = start_sensitivity(*args)
    assert np.abs(reference).max() > 0.1
    np.testing.assert_allclose(compiled, reference, rtol=0, atol=1e-12 * np.abs(reference).max())


def test_newton_resolves_the_step_extension_as_the_joint_lm_does(monkeypatch):
    """``extend_rule="auto"`` in the Newton loop: the line search where the joint problem has a
    compressed pair term (close-range terms, several variable players), doubling where it has none
    (the default world's kind of game); an explicit rule is kept."""
    from gtpslam_env.solver import lm, starts

    seen: list[str] = []
    real = starts.try_step

    def recording(state, delta, gradient, lam, cost, arrays_of, opts):
        seen.append(opts.extend_rule)
        return real(state, delta, gradient, lam, cost, arrays_of, opts)

    monkeypatch.setattr(starts, "try_step", recording)
    plain = _crowded_game()
    close = replace(
        small_game(n=4, horizon=12, free_initial=(False, True, True, True), seed=3),
        initial_states=np.array([[10.0, 4.0, 0.0], [16.0, 5.0, 0.0], [4.0, 3.0, 0.0], [12.0, 0.5, 0.0]]),
        proximity_length=14.0,
        proximity_width=6.0,
        sigma_proximity=0.2,
    )
    landmarks = np.array([[30.0, -6.0], [60.0, 14.0]])
    for game, rule, expected in ((plain, "auto", "double"), (close, "auto", "parabola"), (close, "double", "double")):
        obs = make_measurements(predict(game).states, landmarks, np.random.default_rng(3), sigma=0.05)
        solver = PotentialSolver(obs, TIGHT)
        problem = solver.problem(game, *dead_reckoning(game), landmarks)
        assert lm.extend_rule_for(problem) == ("parabola" if game is close else "double")
        opts = LMOptions(extend_steps=True, extend_rule=rule)
        seen.clear()
        run = newton_start_conditioned(game, solver, initial=(*dead_reckoning(game), landmarks), lm_options=opts)
        assert run.converged and seen and set(seen) == {expected}


def test_newton_stops_at_a_small_step_before_the_lm_decrease_test(monkeypatch):
    """The loop stops once a step below ``tol`` changed nothing by more than ``NEWTON_STEP_TOL``, without
    waiting for the LM's relative-decrease test: converged, at the point the longer loop reaches to about
    the square of that step, in fewer iterations (a 30-step default-world episode, as gtp-slam runs it:
    measured 3 against 4 iterations, the states 1.5e-6 m apart)."""
    import agents
    from estimators.initial import initial_guess
    from gtpslam_env.solver import starts

    problem = agents.play_episode(config={"horizon": 30, "noise_std": 0.3}, seed=0).problem()
    opts = LMOptions(extend_steps=True, lambda_initial=starts.NEWTON_LAMBDA_INITIAL)

    def run():
        solver = PotentialSolver(problem.measurements, opts)
        return newton_start_conditioned(problem.game, solver, initial=initial_guess(problem), lm_options=opts)

    short = run()
    monkeypatch.setattr(starts, "NEWTON_STEP_TOL", 0.0)  # the LM's own test only, as before
    long = run()
    for r in (short, long):
        assert r.converged and r.stop == "tolerance" and r.solution.converged
    assert short.iterations < long.iterations
    np.testing.assert_allclose(short.solution.states, long.solution.states, rtol=0, atol=1e-5)
    # the moved start prior means μ' = μ + σ² g / 2 carry the push's last change times σ²: 1.2e-4 m here
    np.testing.assert_allclose(short.game.initial_states, long.game.initial_states, rtol=0, atol=1e-3)
