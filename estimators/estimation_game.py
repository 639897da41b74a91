"""Helpers shared by the estimators built on the estimation game (gtp-slam, potential)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from estimators.initial import initial_guess
from gtpslam_env.game import Game
from gtpslam_env.log import Problem
from gtpslam_env.solver import GameSolution, LMOptions
from gtpslam_env.solver.starts import (
    NEWTON_LAMBDA_INITIAL,
    START_METHODS,
    StartConditioned,
    newton_start_conditioned,
    solve_start_conditioned,
)

GUESSES = ("auto", "dead-reckoning", "without-interactions")  # the joint solves' initial guess (option ``guess``)
# option ``start_method``: "auto" (the default) or one of the start fits (gtpslam_env.solver.starts.START_METHODS)
START_METHOD_OPTIONS = ("auto", *START_METHODS)


def resolve_start_method(method: str, starts: str, model: str = "actual") -> str:
    """The start fit option ``start_method`` runs: ``"auto"`` is ``"newton"`` (the bilevel
    Gauss–Newton loop, :func:`~gtpslam_env.solver.starts.newton_start_conditioned`) where it is
    supported, ``starts="conditional"`` with ``model="actual"``, and ``"fixed-point"`` otherwise
    (``starts="value"`` or ``"free"``, the plan-deviation model's own start fit); an explicit
    method is returned as given. Raises :class:`ValueError` for an unknown method and for
    ``"newton"`` where it is not supported."""
    if method not in START_METHOD_OPTIONS:
        raise ValueError(f"start_method must be one of {', '.join(START_METHOD_OPTIONS)}, got {method!r}")
    supported = starts == "conditional" and model == "actual"
    if method == "auto":
        return "newton" if supported else "fixed-point"
    if method == "newton" and not supported:
        raise ValueError(
            "start_method='newton' is for starts='conditional' and model='actual', "
            f"got starts={starts!r}, model={model!r}"
        )
    return method


def with_start_method(estimate, method: str):
    """``estimate`` with ``extra["start_method"] = method`` (the plan-deviation model's own start fit
    is reported as ``"fixed-point"``)."""
    diagnostics = replace(estimate.diagnostics, extra={**estimate.diagnostics.extra, "start_method": method})
    return replace(estimate, diagnostics=diagnostics)


@dataclass(frozen=True)
class StartingGuess:
    """The initial guess ``(states, controls, landmarks)`` of the joint solves, with what it cost."""

    kind: str  # the guess used: "dead-reckoning" or "without-interactions"
    values: tuple[np.ndarray, np.ndarray, np.ndarray]
    lm_iterations: int  # 0 for dead reckoning
    wall_time: float  # [s]; 0 for dead reckoning
    converged: bool


def starting_guess(problem: Problem, kind: str, max_iterations: int) -> StartingGuess:
    """The guess the estimation game's joint solves start from (option ``guess``):

    - ``"dead-reckoning"``: :func:`estimators.initial.initial_guess` (each vehicle straight
      ahead from its start, landmarks from their first returns), what every estimator starts
      from;
    - ``"without-interactions"``: the minimiser of the same problem without the interaction
      terms (one joint LM of at most ``max_iterations`` on
      :meth:`~gtpslam_env.game.Game.without_interactions`, starts free, from dead reckoning), so
      the interaction terms are switched on at an estimate the returns placed (a continuation);
    - ``"auto"`` (the default): ``"without-interactions"`` if the game has close-range terms
      (the proximity hinge or the contact barrier: the suite's scenarios), else dead reckoning
      (the paper's game on ``highway``, whose results it leaves unchanged).

    Why: from dead reckoning a faster car runs straight through a slower one ahead of it. The
    first iterates of a solve with the close-range terms push the pair apart to a side picked by
    that geometry, not by the returns, and the stiff terms then hold it there: in ``overtaking``
    and ``ring`` a car ends metres off, on the wrong side of a pass
    (``docs/benchmark/results.md``). A game without interaction terms (``motion-priors``)
    starts from dead reckoning whatever ``kind`` says: the two guesses are the same problem there.
    """
    if kind not in GUESSES:
        raise ValueError(f"guess must be one of {', '.join(GUESSES)}, got {kind!r}")
    game = problem.game
    if kind == "auto":
        kind = "without-interactions" if game.proximity or game.contact else "dead-reckoning"
    if kind == "dead-reckoning" or not game.interactions:
        return StartingGuess("dead-reckoning", initial_guess(problem), 0, 0.0, True)
    from estimators.potential import PotentialSolve  # potential imports this module

    solve = PotentialSolve(starts="free", max_iterations=max_iterations)
    est = solve.estimate(replace(problem, game=game.without_interactions()))
    d = est.diagnostics
    values = (np.asarray(est.states, dtype=float), np.asarray(est.controls, dtype=float), np.asarray(est.landmarks))
    return StartingGuess(kind, values, int(d.lm_iterations), float(d.wall_time), bool(d.converged))


def landmarks_or(solution: GameSolution, guess: np.ndarray) -> np.ndarray:
    """The solution's landmarks, or ``guess`` if the solve had none."""
    return np.array(solution.landmarks if solution.landmarks is not None else guess, dtype=float)


def last_round_cost_drop(solution: GameSolution) -> float:
    """The largest relative cost drop of any player's best response in IBR's last round
    (how far the result was from an equilibrium as IBR itself measured it; NaN without
    IBR). Not :func:`gtpslam_env.solver.nash_gap`, which re-solves each deviation."""
    last = [h for h in solution.history if h.round == solution.rounds]
    drops = [max(0.0, (h.cost_before - h.cost_after) / h.cost_before) for h in last if h.cost_before > 0]
    return float(max(drops)) if drops else float("nan")


def start_diagnostics(game: Game, conditioned: StartConditioned | None) -> dict[str, Any]:
    """``start_iterations``, ``start_moves`` (per iteration, largest start move [prior σ]),
    ``start_stop`` (which stop of the start fit fired:
    :attr:`gtpslam_env.solver.starts.StartConditioned.stop`), ``start_prior_shift`` (per player,
    the largest component of ``(μ' − μ)/σ``; 0 for a known start) and ``start_prior_means``
    (``(N, 3)`` as lists: the start prior means of the game that was solved, ``μ'``) of a
    start-conditioned solve; for ``starts="free"`` zeros, empty lists, ``"not-fitted"`` and the
    unmoved means."""
    if conditioned is None:
        return {
            "start_iterations": 0,
            "start_moves": [],
            "start_stop": "not-fitted",
            "start_prior_shift": [0.0] * game.n_players,
            "start_prior_means": game.initial_states.tolist(),
        }
    std = np.where(game.initial_std > 0, game.initial_std, 1.0)
    shift = np.abs(conditioned.game.initial_states - game.initial_states) / std
    return {
        "start_iterations": int(conditioned.iterations),
        "start_moves": [float(m) for m in conditioned.moves],
        "start_stop": conditioned.stop,
        "start_prior_shift": [float(s) for s in shift.max(axis=1)],
        "start_prior_means": conditioned.game.initial_states.tolist(),
    }


def condition_starts(
    problem: Problem,
    joint,
    guess,
    starts: str,
    tol: float,
    max_iterations: int,
    lm: LMOptions,
    method: str = "fixed-point",
) -> StartConditioned | None:
    """The start-conditioned estimation game (``starts="conditional"`` or ``"value"``) found
    by the joint fixed point of :func:`gtpslam_env.solver.starts.solve_start_conditioned`
    with the joint solve ``joint(game, initial)`` (``method="fixed-point"``), or, for
    ``"conditional"``, by :func:`gtpslam_env.solver.starts.newton_start_conditioned`
    (``method="newton"``, ``tol`` its stopping tolerance, its LM damping starting at
    :data:`~gtpslam_env.solver.starts.NEWTON_LAMBDA_INITIAL`); ``None`` for ``starts="free"``."""
    if method not in START_METHODS:
        raise ValueError(f"start_method must be one of {', '.join(START_METHODS)}, got {method!r}")
    if starts == "free":
        return None
    if method == "newton":
        if starts != "conditional":
            raise ValueError(f"start_method='newton' is for starts='conditional', got starts={starts!r}")
        newton = replace(lm, lambda_initial=NEWTON_LAMBDA_INITIAL)
        return newton_start_conditioned(problem.game, joint, initial=guess, tol=tol, lm_options=newton)
    return solve_start_conditioned(
        problem.game,
        joint,
        initial=guess,
        measurements=problem.measurements,
        push="equilibrium" if starts == "conditional" else "value",
        tol=tol,
        max_iterations=max_iterations,
        lm_options=lm,
    )
