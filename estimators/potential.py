"""The ``potential`` estimator: one joint LM on the estimation game's potential.

A minimiser of the potential is a Nash equilibrium of the estimation game (the paper's
Lemma 1); ``gtp-slam`` (default) starts IBR from it. The starts are handled as in
:mod:`estimators.gtp_slam`: ``starts="conditional"`` (default), ``"value"`` or ``"free"``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

from estimators.base import Covariances, Diagnostics, Estimate, OptionsEstimator, check_problem
from estimators.estimation_game import (
    condition_starts,
    landmarks_or,
    resolve_start_method,
    start_diagnostics,
    starting_guess,
    with_start_method,
)
from estimators.plan_deviation import check_model_options, plan_deviation_estimate
from gtpslam_env.log import Problem
from gtpslam_env.solver import LMOptions
from gtpslam_env.solver.covariance import covariance_diagnostics, potential_covariances
from gtpslam_env.solver.ibr import PotentialSolver


@dataclass(frozen=True)
class PotentialOptions:
    starts: Literal["conditional", "value", "free"] = "conditional"
    guess: Literal["auto", "dead-reckoning", "without-interactions"] = "auto"  # the joint solves' start (see gtp-slam)
    max_iterations: int = 100  # per LM solve
    start_tol: float = 0.05  # [prior σ]
    start_iterations: int = 8
    start_method: Literal["auto", "fixed-point", "newton"] = "auto"  # see gtp-slam
    newton_tol: float = 1e-3  # [prior σ] see gtp-slam
    covariances: bool = False  # also recover the estimate's marginal covariances (costs extra time)
    model: Literal["actual", "plan-deviation"] = "actual"  # the estimation model (see gtp-slam)
    drivers: Literal["open-loop", "feedback"] | None = None  # plan-deviation: the driver model; None: the problem's
    process_std: tuple[float, float, float] | None = None  # plan-deviation: σ_w per step; None: the world's default

    def __post_init__(self) -> None:
        check_model_options(self)
        if self.model == "plan-deviation" and self.guess == "without-interactions":
            raise ValueError(f"guess={self.guess!r} is for model='actual'; the plan-deviation model has its own start")
        if self.max_iterations < 1 or self.start_iterations < 1 or self.start_tol <= 0 or self.newton_tol <= 0:
            raise ValueError(
                f"max_iterations and start_iterations must be >= 1 and start_tol, newton_tol > 0, got {self}"
            )
        resolve_start_method(self.start_method, self.starts, self.model)


class PotentialSolve(OptionsEstimator):
    """One joint LM on the estimation game's potential (its minimiser is a Nash equilibrium).

    Diagnostics: ``potential`` and ``player_costs`` of the solved game (with
    ``starts="conditional"``, the one with moved start priors); ``extra``: ``starts``,
    ``start_method`` (the start fit run), ``start_iterations``, ``start_moves``, ``start_prior_shift``,
    ``phase_times`` (see ``gtp-slam``). Options as ``gtp-slam``'s of the same names: ``starts``,
    ``guess``, ``max_iterations``, ``start_tol``/``start_iterations``/``newton_tol``, ``start_method``
    (``"auto"``, default: the Newton start loop with ``starts="conditional"`` and
    ``model="actual"``, else the fixed point), ``covariances``, ``model``/``drivers``/``process_std``.

    Covariances (option ``covariances=True``; off by default, and then nothing more is
    computed): the inverse Gauss–Newton Hessian of the solved game's potential at the
    estimate, a Laplace approximation of the game-prior posterior (see ``gtp-slam``, whose
    estimate is this one certified by IBR, for what that is and is not), in the world
    frame; a known ``x_0`` is zero. ``extra`` then also holds ``covariance_time`` [s] (not
    in ``wall_time``) and ``covariance_issue`` (``""``, or why it is not positive definite).
    """

    name = "potential"
    Options = PotentialOptions

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        o = self._options
        if o.model == "plan-deviation":
            est = plan_deviation_estimate(problem, o, plan_solver="potential")
            return with_start_method(est, "fixed-point")
        start = time.perf_counter()
        warm = starting_guess(problem, o.guess, o.max_iterations)
        guess = warm.values
        lm = LMOptions(max_iterations=o.max_iterations, extend_steps=True)

        joint = PotentialSolver(problem.measurements, lm)  # the joint solves share one factor graph

        method = resolve_start_method(o.start_method, o.starts, o.model)
        cond = condition_starts(
            problem,
            joint,
            guess,
            o.starts,
            o.start_tol if method == "fixed-point" else o.newton_tol,
            o.start_iterations,
            lm,
            method,
        )
        if cond is not None:
            sol, iterations, converged = cond.solution, cond.lm_iterations, cond.converged and cond.solution.converged
        else:
            sol = joint(problem.game, guess)
            iterations, converged = sol.iterations, sol.converged
        iterations, converged = iterations + warm.lm_iterations, converged and warm.converged
        wall_time = time.perf_counter() - start
        landmarks = landmarks_or(sol, guess[2])
        cov = None
        if o.covariances:
            game = cond.game if cond is not None else problem.game  # the game solved
            cov = potential_covariances(
                game, sol.states, sol.controls, sol.landmarks, problem.measurements, problem.n_landmarks
            )
        diagnostics = Diagnostics(
            converged=bool(converged),
            wall_time=wall_time,
            lm_iterations=int(iterations),
            potential=float(sol.potentials[-1]),
            player_costs=tuple(float(c) for c in sol.costs),
            extra={
                "guess": warm.kind,
                "starts": o.starts,
                "start_method": method,
                # wall seconds per phase (see gtp-slam): the start fixed point's, or the one solve's
                "phase_times": ({"guess": warm.wall_time} if warm.kind != "dead-reckoning" else {})
                | (dict(cond.phase_times) if cond is not None else {"first_solve": sol.wall_time}),
                **start_diagnostics(problem.game, cond),
                **(covariance_diagnostics(cov) if cov is not None else {}),
            },
        )
        covariances = Covariances(cov.states, cov.landmarks) if cov is not None else None
        return Estimate(sol.states, sol.controls, landmarks, diagnostics, covariances).check(problem)
