"""The IBR certificate from one joint linearisation: each player's Gauss-Newton best-response step
is the one its own best-response graph gives, a joint minimiser passes as IBR's round passes it,
and a point that is not an equilibrium is left to IBR."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from gtpslam_env.solver import LMOptions, solve_ibr, solve_potential
from gtpslam_env.solver.certificate import linearised_certificate, response_steps
from gtpslam_env.solver.factors import build_problem
from gtpslam_env.solver.ibr import PotentialSolver
from gtpslam_env.solver.lm import linearize
from tests.helpers import make_measurements, small_game

TIGHT = LMOptions(max_iterations=200, relative_tol=1e-14, absolute_tol=1e-14, step_tol=1e-12)
LANDMARKS = np.array([[30.0, -6.0], [60.0, 14.0], [20.0, 10.0]])


@pytest.fixture(scope="module")
def setup():
    """Three players, player 0's start known, measured by player 0 (landmarks and relative returns),
    and the joint minimiser of the estimation game."""
    game = small_game(n=3, horizon=12, free_initial=(False, True, True), seed=2)
    truth = solve_potential(game, lm_options=TIGHT)
    obs = make_measurements(truth.states, LANDMARKS, np.random.default_rng(1), sigma=0.1)
    joint = solve_potential(game, initial=truth, landmarks=LANDMARKS + 0.5, measurements=obs, lm_options=TIGHT)
    assert joint.converged
    return game, obs, joint


def _own_step(game, obs, arrays, i):
    """Player i's undamped Gauss-Newton step on its own best-response graph (build_problem), as a
    vector in the certificate's order: poses, controls, landmarks."""
    problem = build_problem(game, i, *arrays, obs)
    values = problem.initial_values()
    delta = linearize(problem, values, problem.arrays(values)).optimize()
    layout = problem.layout
    parts = [delta.at(k) for k in layout.state_keys(i)] + [delta.at(k) for k in layout.control_keys(i)]
    parts += [delta.at(gtsam.symbol("l", j)) for j in layout.landmarks]
    return np.concatenate(parts)


def test_each_step_is_the_players_own_best_response_step(setup):
    """The game is an exact potential game, so the joint graph's rows restricted to a player's
    columns are its best-response system: away from the equilibrium (every trajectory moved),
    each player's step from the joint linearisation equals its own graph's to round-off."""
    game, obs, joint = setup
    rng = np.random.default_rng(4)
    states = joint.states + rng.normal(scale=[0.3, 0.2, 0.01], size=joint.states.shape)
    states[0, 0] = game.initial_states[0]  # a known start stays known
    controls = joint.controls + rng.normal(scale=0.01, size=joint.controls.shape)
    arrays = (states, controls, joint.landmarks + 0.2)
    steps = response_steps(game, *arrays, PotentialSolver(obs))
    assert [s.player for s in steps] == [0, 1, 2]
    assert steps[0].landmarks.shape == (len(LANDMARKS), 2) and steps[1].landmarks.shape == (0, 2)
    assert steps[0].poses.shape == (game.horizon, 3) and steps[1].poses.shape == (game.horizon + 1, 3)
    for s in steps:
        mine = np.concatenate([s.poses.ravel(), s.controls, s.landmarks.ravel()])
        own = _own_step(game, obs, arrays, s.player)
        np.testing.assert_allclose(mine, own, rtol=1e-7, atol=1e-9 * np.abs(own).max())
        assert s.change > 1e-3 and s.decrease > 0.0  # a real step, which the model says pays


def test_a_joint_minimiser_passes_as_ibr_certifies_it(setup):
    """At the joint minimiser every step is far below IBR's tolerances: certified in one round with
    the estimate unchanged, its history's cost drops as small as IBR's round's, its player costs IBR's."""
    game, obs, joint = setup
    cert = linearised_certificate(game, joint, PotentialSolver(obs))
    ibr = solve_ibr(game, initial=joint, measurements=obs, lm_options=TIGHT, max_rounds=1)
    assert cert is not None and cert.converged and cert.rounds == 1 and cert.method == "ibr"
    assert ibr.converged and ibr.rounds == 1
    np.testing.assert_array_equal(cert.states, joint.states)
    np.testing.assert_array_equal(cert.landmarks, joint.landmarks)
    assert [h.player for h in cert.history] == [1, 2, 0]  # the default order
    assert max(h.change for h in cert.history) < 1e-6
    np.testing.assert_allclose(cert.costs, ibr.costs, rtol=1e-9)
    for mine, theirs in zip(cert.history, ibr.history, strict=True):
        assert mine.player == theirs.player
        assert (mine.cost_before - mine.cost_after) / mine.cost_before < 1e-10
        assert (theirs.cost_before - theirs.cost_after) / theirs.cost_before < 1e-10


def test_not_an_equilibrium_is_left_to_ibr(setup):
    """One player moved 5 cm off the minimiser: its best response would move it back by more than
    the tolerance, so there is no certificate (the caller runs IBR, which does not certify in one
    round either)."""
    game, obs, joint = setup
    states = joint.states.copy()
    states[2, 3:, 1] += 0.05
    moved = joint.__class__(**{**joint.__dict__, "states": states})
    assert linearised_certificate(game, moved, PotentialSolver(obs)) is None
    ibr = solve_ibr(game, initial=moved, measurements=obs, lm_options=TIGHT, max_rounds=1)
    assert not ibr.converged
    # a looser tolerance lets the same point pass: the test is IBR's own
    assert linearised_certificate(game, moved, PotentialSolver(obs), tol=0.2, heading_tol=1.0, control_tol=1.0)
