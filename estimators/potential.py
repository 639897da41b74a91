"""The ``potential`` estimator: one joint LM on the estimation game's potential.

A minimiser of the potential is a Nash equilibrium of the estimation game (the paper's
Lemma 1); ``gtp-slam`` (default) starts IBR from it. The starts are handled as in
:mod:`estimators.gtp_slam`: ``starts="conditional"`` (default), ``"value"`` or ``"free"``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

from estimators.base import Diagnostics, Estimate, OptionsEstimator, check_problem
from estimators.estimation_game import condition_starts, landmarks_or, start_diagnostics
from estimators.initial import initial_guess
from gtpslam_env.log import Problem
from gtpslam_env.solver import LMOptions, solve_potential


@dataclass(frozen=True)
class PotentialOptions:
    starts: Literal["conditional", "value", "free"] = "conditional"
    max_iterations: int = 100  # per LM solve
    start_tol: float = 0.05  # [prior σ]
    start_iterations: int = 8

    def __post_init__(self) -> None:
        if self.max_iterations < 1 or self.start_iterations < 1 or self.start_tol <= 0:
            raise ValueError(f"max_iterations and start_iterations must be >= 1 and start_tol > 0, got {self}")


class PotentialSolve(OptionsEstimator):
    """One joint LM on the estimation game's potential (its minimiser is a Nash equilibrium).

    Diagnostics: ``potential`` and ``player_costs`` of the solved game (with
    ``starts="conditional"``, the one with moved start priors); ``extra``: ``starts``,
    ``start_iterations``, ``start_moves``, ``start_prior_shift`` (see ``gtp-slam``).
    """

    name = "potential"
    Options = PotentialOptions

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        o = self._options
        start = time.perf_counter()
        guess = initial_guess(problem)
        lm = LMOptions(max_iterations=o.max_iterations)

        def joint(game, initial):
            return solve_potential(
                game, initial=initial[:2], landmarks=initial[2], observations=problem.observations, lm_options=lm
            )

        cond = condition_starts(problem, joint, guess, o.starts, o.start_tol, o.start_iterations, lm)
        if cond is not None:
            sol, iterations, converged = cond.solution, cond.lm_iterations, cond.converged and cond.solution.converged
        else:
            sol = joint(problem.game, guess)
            iterations, converged = sol.iterations, sol.converged
        diagnostics = Diagnostics(
            converged=bool(converged),
            wall_time=time.perf_counter() - start,
            lm_iterations=int(iterations),
            potential=float(sol.potentials[-1]),
            player_costs=tuple(float(c) for c in sol.costs),
            extra={"starts": o.starts, **start_diagnostics(problem.game, cond)},
        )
        return Estimate(sol.states, sol.controls, landmarks_or(sol, guess[2]), diagnostics).check(problem)
