"""GTP-SLAM (the paper's Algorithm 1) and the estimators built on the same estimation game.

The estimation game is the driving game of :mod:`gtpslam_env.game` told to the estimator
(nominal objectives, the initial-state knowledge) plus the observer's measurements: the
ego's objective L¹ holds its priors, dynamics, every landmark return, its returns of the
other vehicles and its interactions; a non-ego player's Lⁱ its priors, dynamics, the
ego's return of it and its interactions. All solves use :mod:`gtpslam_env.solver`, the
same IBR and joint LM that find the drivers' equilibrium.

- ``"gtp-slam"``: iterative best response on the estimation game. By default
  (``init="potential"``) IBR starts from the joint minimiser of the game's potential and
  certifies it as a Nash equilibrium (it stops within a round or two). ``init="cold"``
  starts from dead reckoning, as the paper's algorithm is written; at low noise that
  stalls far from the equilibrium (a common rotation of all vehicles and the map is held
  only by the priors, and each best response barely moves it), which its diagnostics show.
- ``"potential"``: the joint LM on the estimation game's potential alone.
- ``"game-prior"``: the estimation game with no measurements: what the priors alone
  predict. Landmarks are placed by inverting their first return from its ego trajectory.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np

from estimators.base import Diagnostics, Estimate, EstimatorError, OptionsEstimator, check_problem
from estimators.initial import initial_guess, landmark_guess
from gtpslam_env import game as game_terms
from gtpslam_env.log import Problem
from gtpslam_env.solver import GameSolution, LMOptions, solve_ibr, solve_potential


def _lm(max_iterations: int) -> LMOptions:
    return LMOptions(max_iterations=max_iterations)


def _last_round_gap(solution: GameSolution) -> float:
    """The largest relative cost drop of any player's best response in IBR's last round:
    how far the result is from an equilibrium, as IBR itself measured it."""
    last = [h for h in solution.history if h.round == solution.rounds]
    drops = [max(0.0, (h.cost_before - h.cost_after) / h.cost_before) for h in last if h.cost_before > 0]
    return float(max(drops)) if drops else float("nan")


@dataclass(frozen=True)
class GTPSLAMOptions:
    init: Literal["potential", "cold"] = "potential"
    order: tuple[int, ...] | None = None  # 0-based player order; None: (1, 2, 3, 0), the paper's 2, 3, 4, 1
    tol: float = 1e-3  # [m] IBR stops when no trajectory moves more than this in a round
    max_rounds: int = 20  # Q
    max_iterations: int = 100  # per LM solve
    report_potential_gap: bool = True  # with init="cold", also solve the joint LM to report the gap

    def __post_init__(self) -> None:
        if self.tol <= 0 or self.max_rounds < 1 or self.max_iterations < 1:
            raise ValueError(f"tol must be > 0 and max_rounds, max_iterations >= 1, got {self}")


class GTPSLAM(OptionsEstimator):
    """GTP-SLAM: iterative best response on the estimation game (see the module docstring).

    Diagnostics ``extra``: ``potential_gap`` (final potential minus the joint minimum's;
    ~0 at the joint minimiser), ``nash_gap`` (largest relative cost drop in IBR's last
    round), ``joint_iterations``, ``init``, ``potentials`` (per IBR round).
    """

    name = "gtp-slam"
    Options = GTPSLAMOptions

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        o = self._options
        if o.order is not None and sorted(o.order) != list(range(problem.n_players)):
            raise EstimatorError(
                f"estimator 'gtp-slam': order={o.order!r} is not a permutation of the players "
                f"0..{problem.n_players - 1}"
            )
        start = time.perf_counter()
        states, controls, landmarks = initial_guess(problem)
        g, obs = problem.game, problem.observations
        lm = _lm(o.max_iterations)
        joint = None
        if o.init == "potential" or o.report_potential_gap:
            joint = solve_potential(g, initial=(states, controls), landmarks=landmarks, observations=obs, lm_options=lm)
        ibr_start = joint if o.init == "potential" else (states, controls, landmarks)
        ibr = solve_ibr(
            g,
            initial=ibr_start,
            order=o.order,
            tol=o.tol,
            max_rounds=o.max_rounds,
            observations=obs,
            lm_options=lm,
        )
        wall = time.perf_counter() - start
        final = ibr.potentials[-1] if ibr.potentials else float("nan")
        joint_min = joint.potentials[-1] if joint is not None and joint.potentials else float("nan")
        diagnostics = Diagnostics(
            converged=bool(ibr.converged and (joint is None or joint.converged or o.init == "cold")),
            wall_time=wall,
            lm_iterations=int(ibr.iterations + (joint.iterations if joint is not None else 0)),
            ibr_rounds=int(ibr.rounds),
            potential=float(final),
            player_costs=tuple(float(c) for c in ibr.costs),
            extra={
                "init": o.init,
                "potential_gap": float(final - joint_min),
                "nash_gap": _last_round_gap(ibr),
                "joint_iterations": int(joint.iterations) if joint is not None else 0,
                "potentials": [float(p) for p in ibr.potentials],
            },
        )
        return Estimate(ibr.states, ibr.controls, _landmarks_or(ibr, landmarks), diagnostics).check(problem)


def _landmarks_or(solution: GameSolution, guess: np.ndarray) -> np.ndarray:
    return np.array(solution.landmarks if solution.landmarks is not None else guess, dtype=float)


@dataclass(frozen=True)
class PotentialOptions:
    max_iterations: int = 100

    def __post_init__(self) -> None:
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")


class PotentialSolve(OptionsEstimator):
    """One joint LM on the estimation game's potential (its minimiser is a Nash equilibrium)."""

    name = "potential"
    Options = PotentialOptions

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        start = time.perf_counter()
        states, controls, landmarks = initial_guess(problem)
        sol = solve_potential(
            problem.game,
            initial=(states, controls),
            landmarks=landmarks,
            observations=problem.observations,
            lm_options=_lm(self._options.max_iterations),
        )
        diagnostics = Diagnostics(
            converged=bool(sol.converged),
            wall_time=time.perf_counter() - start,
            lm_iterations=int(sol.iterations),
            potential=float(sol.potentials[-1]),
            player_costs=tuple(float(c) for c in sol.costs),
        )
        return Estimate(sol.states, sol.controls, _landmarks_or(sol, landmarks), diagnostics).check(problem)


@dataclass(frozen=True)
class GamePriorOptions:
    method: Literal["potential", "ibr"] = "potential"
    max_iterations: int = 100


class GamePrior(OptionsEstimator):
    """The estimation game solved with no measurements: what the priors alone predict.

    ``method="potential"`` (default) minimises the game's potential jointly;
    ``"ibr"`` runs iterative best response. Both reach the same equilibrium.
    """

    name = "game-prior"
    Options = GamePriorOptions

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        start = time.perf_counter()
        states, controls, _ = initial_guess(problem)
        solve = solve_potential if self._options.method == "potential" else solve_ibr
        sol = solve(problem.game, initial=(states, controls), lm_options=_lm(self._options.max_iterations))
        landmarks = landmark_guess(problem, sol.states[problem.observer])
        potential = game_terms.potential(
            sol.states, sol.controls, problem.game, landmarks=landmarks, observations=problem.observations
        )
        diagnostics = Diagnostics(
            converged=bool(sol.converged),
            wall_time=time.perf_counter() - start,
            lm_iterations=int(sol.iterations),
            ibr_rounds=int(sol.rounds) if self._options.method == "ibr" else 0,
            potential=float(potential),
            player_costs=tuple(float(c) for c in sol.costs),
        )
        return Estimate(sol.states, sol.controls, landmarks, diagnostics).check(problem)
