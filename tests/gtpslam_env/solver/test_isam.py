"""PythonLinearisedISAM2 (gtpslam_env.solver.isam): custom factors linearised from Python, relinearised
only where their variables moved, and a failed update rebuilt from every factor."""

from __future__ import annotations

import gtsam
import numpy as np

from gtpslam_env import dynamics
from gtpslam_env.config import validate_config
from gtpslam_env.scenario import make_scenario
from gtpslam_env.solver.factors import DynamicsTerm, add_control_effort, add_heading, add_lane_tracking
from gtpslam_env.solver.isam import PythonLinearisedISAM2
from gtpslam_env.solver.variables import Layout, control_key, state_key

K = 3


def _grown():
    """One vehicle with a known start, its steps 1..K added one at a time."""
    config = validate_config({"start_lanes": [1], "start_offsets": [0.0], "lane_changes": [], "horizon": K})
    game = make_scenario(config, seed=0).nominal_game
    layout = Layout(players=(0,), free_initial=(False,), horizon=K)
    states = np.zeros((1, K + 1, 3))
    states[:, 0] = game.initial_states
    isam = PythonLinearisedISAM2(layout, states, np.zeros((1, K)), threshold=0.05, skip=1)
    term = DynamicsTerm(0, game, layout, states.copy())
    for k in range(1, K + 1):
        u = 0.01  # a wrong guess of the yaw rate: the estimate moves away from the linearisation point
        x = dynamics.step(isam.states[0, k - 1], u, game.speed, game.dt)
        isam.new_variable(0, k, x, u)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(state_key(0, k), gtsam.Pose2(*map(float, x)))
        values.insert(control_key(0, k - 1), np.array([u]))
        add_control_effort(graph, 0, game, [k - 1])
        add_lane_tracking(graph, 0, game, [k])
        add_heading(graph, 0, game, [k])
        isam.add(graph, values)
        isam.add_custom(("d", k - 1), term, k - 1)
        isam.grown[0] = k
        isam.commit()
        isam.read_estimate()
    return isam, term


def test_each_custom_factor_is_linearised_from_python_once_and_never_called_by_isam2():
    isam, term = _grown()
    assert isam.linearised == K
    assert term.evaluations == K  # one vectorised evaluation per linearisation; none inside ISAM2
    assert np.all(np.isfinite(isam.states)) and abs(isam.controls[0, 0]) < 0.01  # the effort pulls u to 0


def test_only_the_factors_on_moved_variables_are_relinearised():
    isam, _ = _grown()
    isam.mark_moved(1e6)
    assert isam.relinearise == set()
    moved = np.abs(isam.controls[0] - isam.lin_controls[0])
    isam.mark_moved(float(moved.min()) / 2)
    assert isam.relinearise == {("d", k) for k in range(K)}  # each factor's control moved
    np.testing.assert_array_equal(isam.lin_controls, isam.controls)  # linearisation points moved with them


def test_a_broken_isam2_is_rebuilt_from_every_factor():
    isam, _ = _grown()
    before = isam.states.copy()
    isam.broken = True
    isam.linearised = 0
    isam.commit()
    isam.read_estimate()
    assert isam.linearised == K and not isam.broken
    np.testing.assert_allclose(isam.states, before, atol=1e-6)
