"""The game solver: best responses, iterative best response, the joint potential minimiser
and the Nash check, on GTSAM factor graphs driven by a Python Levenberg–Marquardt loop.

    from gtpslam_env.solver import solve_ibr, solve_potential, nash_gap
    eq = solve_ibr(scenario.true_game)              # the ground-truth equilibrium
    assert nash_gap(eq, scenario.true_game).passed  # unilateral-deviation check
"""

from __future__ import annotations

from gtpslam_env.solver.ibr import (
    DEFAULT_ORDER,
    BestResponse,
    BestResponseRecord,
    GameSolution,
    best_response,
    dead_reckoning,
    default_order,
    initial_arrays,
    solve_ibr,
    solve_potential,
    trajectory_change,
)
from gtpslam_env.solver.lm import LMOptions, LMResult
from gtpslam_env.solver.lq import FeedbackGains, LQGame, SingularRiccatiError, feedback_nash_gains, lq_approximation
from gtpslam_env.solver.nash import NASH_TOLERANCE, NashGap, NashSolution, nash_gap, solve_nash

__all__ = [
    "DEFAULT_ORDER",
    "NASH_TOLERANCE",
    "BestResponse",
    "BestResponseRecord",
    "FeedbackGains",
    "GameSolution",
    "LMOptions",
    "LMResult",
    "LQGame",
    "NashGap",
    "NashSolution",
    "SingularRiccatiError",
    "best_response",
    "dead_reckoning",
    "feedback_nash_gains",
    "default_order",
    "initial_arrays",
    "lq_approximation",
    "nash_gap",
    "solve_ibr",
    "solve_nash",
    "solve_potential",
    "trajectory_change",
]
