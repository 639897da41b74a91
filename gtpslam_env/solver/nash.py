"""The unilateral-deviation check of an open-loop Nash equilibrium.

For each player, re-solve its best response with every other player held fixed, from
the candidate itself and from perturbed starts, and compare the best cost found with
the candidate's: at an equilibrium no player can lower its cost by deviating alone.

:func:`solve_nash` uses the check as a solver: a joint minimiser of the potential is a *local*
equilibrium, and where a player's deviation from a perturbed start finds a better trajectory (another
basin: with the speed channel, a driver that keeps its lane and slows down instead of the joint
solve's excursion round a slower car), it adopts that deviation and minimises the potential again from
there. In a potential game a unilateral deviation lowers the potential by exactly what it saves the
player, so each restart lowers the potential and the loop ends.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gtpslam_env import dynamics
from gtpslam_env import game as game_terms
from gtpslam_env.game import Game, Measurements
from gtpslam_env.solver.ibr import GameSolution, best_response, initial_arrays, solve_potential
from gtpslam_env.solver.lm import LMOptions

# Largest relative cost decrease (c − c_deviation) / c a unilateral deviation may achieve
# for the candidate to count as a Nash equilibrium. Converged IBR and joint solutions of
# the default scenario reach about 1e-9; one round short of convergence is far above.
NASH_TOLERANCE = 1e-3

STARTS = ("solution", "perturbed", "dead_reckoning")


@dataclass(frozen=True)
class NashGap:
    """Per player: the candidate's cost, the best unilateral deviation's, the relative drop."""

    gaps: np.ndarray  # (N,) relative drop max(0, (cost − deviation) / cost)
    costs: np.ndarray  # (N,) L^i at the candidate
    deviation_costs: np.ndarray  # (N,) the lowest L^i found by a unilateral deviation
    tolerance: float
    # the best deviation found per player: its states (N, K+1, 3) and controls (the candidate's where
    # none was better); None when not kept
    deviation_states: np.ndarray | None = None
    deviation_controls: np.ndarray | None = None

    @property
    def max_gap(self) -> float:
        """The largest relative drop over the players."""
        return float(np.max(self.gaps)) if self.gaps.size else 0.0

    @property
    def passed(self) -> bool:
        """Whether no player can lower its cost by more than ``tolerance`` (relative)."""
        return self.max_gap <= self.tolerance


def nash_gap(
    solution_or_arrays: Any,
    game: Game,
    landmarks: np.ndarray | None = None,
    measurements: Measurements | None = None,
    *,
    tolerance: float = NASH_TOLERANCE,
    starts: Sequence[str] = ("solution", "perturbed"),
    perturbation: float = 3.0,
    seed: int = 0,
    lm_options: LMOptions | None = None,
) -> NashGap:
    """How much each player could lower its cost by deviating alone from a candidate.

    ``solution_or_arrays``: a :class:`~gtpslam_env.solver.ibr.GameSolution` or
    ``(states, controls[, landmarks])``. For each player ``i`` its best response (others
    fixed) is re-solved from each of ``starts``: ``"solution"`` (the candidate itself),
    ``"perturbed"`` (the candidate's controls plus Gaussian noise of ``perturbation`` ×
    σ_control (with the speed channel, its speeds × σ_speed), rolled out from its ``x_0``),
    ``"dead_reckoning"`` (zero yaw rates; with the speed channel at its current speed). The
    gap of player ``i`` is ``max(0, (L^i − min deviation cost) / L^i)``.
    """
    for s in starts:
        if s not in STARTS:
            raise ValueError(f"unknown start {s!r}: expected one of {STARTS}")
    states, controls, lms = initial_arrays(game, solution_or_arrays, landmarks)
    rng = np.random.default_rng(seed)
    n, k = game.n_players, game.horizon
    costs = np.empty(n)
    best = np.empty(n)
    best_states, best_controls = states.copy(), controls.copy()
    for i in range(n):
        costs[i] = game_terms.player_cost_value(i, states, controls, game, landmarks=lms, measurements=measurements)
        best[i] = costs[i]
        for start in starts:
            s0, u0 = states.copy(), controls.copy()
            if start == "perturbed" and not game.speed_channel:
                u0[i] = controls[i] + rng.normal(0.0, perturbation * game.sigma_control[i], k)
            elif start == "perturbed":  # yaw rates by perturbation × σ_control, speeds by perturbation × σ_speed
                scale = perturbation * np.array([game.sigma_control[i], game.sigma_speed])
                u0[i] = controls[i] + rng.normal(0.0, 1.0, (k, 2)) * scale
            elif start == "dead_reckoning":
                if game.speed_channel:
                    u0[i, :, 0], u0[i, :, 1] = 0.0, game.initial_speed[i]
                else:
                    u0[i] = 0.0
            if start != "solution":
                s0[i] = dynamics.rollout_controls(states[i, 0], u0[i], game.speed[i], game.dt, game.longitudinal)
            br = best_response(i, game, s0, u0, lms, measurements, lm_options=lm_options)
            if br.cost < best[i]:
                best[i] = br.cost
                best_states[i], best_controls[i] = br.states[i], br.controls[i]
    gaps = np.maximum(0.0, (costs - best) / np.maximum(np.abs(costs), 1e-12))
    return NashGap(
        gaps=gaps,
        costs=costs,
        deviation_costs=best,
        tolerance=tolerance,
        deviation_states=best_states,
        deviation_controls=best_controls,
    )


@dataclass(frozen=True)
class NashSolution:
    """What :func:`solve_nash` found: the solution, its Nash check, and the restarts it took."""

    solution: GameSolution
    gap: NashGap
    restarts: tuple[int, ...]  # the player whose deviation each restart adopted
    potentials: tuple[float, ...]  # the potential after the first solve and after each restart


def solve_nash(
    game: Game,
    *,
    initial: Any = None,
    max_restarts: int = 5,
    tolerance: float = NASH_TOLERANCE,
    lm_options: LMOptions | None = None,
    seed: int = 0,
) -> NashSolution:
    """An open-loop Nash equilibrium of the driving game ``game`` that passes :func:`nash_gap`.

    Minimises the potential jointly (:func:`~gtpslam_env.solver.ibr.solve_potential` from ``initial``,
    default dead reckoning), checks it with :func:`nash_gap` (starts ``"solution"`` and ``"perturbed"``,
    ``seed``), and while a player can lower its cost by more than ``tolerance`` alone, adopts the best
    such deviation (of the player with the largest gap) and minimises the potential again from there, at
    most ``max_restarts`` times (see the module docstring). Returns the last solution and its check; the
    caller reads ``gap.passed`` (never raises for a failed check).
    """
    if max_restarts < 0:
        raise ValueError(f"max_restarts must be >= 0, got {max_restarts}")
    solution = solve_potential(game, initial=initial, lm_options=lm_options)
    gap = nash_gap(solution, game, tolerance=tolerance, seed=seed, lm_options=lm_options)
    restarts: list[int] = []
    potentials = [solution.potentials[-1]]
    while not gap.passed and len(restarts) < max_restarts:
        i = int(np.argmax(gap.gaps))
        states, controls = solution.states.copy(), solution.controls.copy()
        states[i], controls[i] = gap.deviation_states[i], gap.deviation_controls[i]
        solution = solve_potential(game, initial=(states, controls), lm_options=lm_options)
        gap = nash_gap(solution, game, tolerance=tolerance, seed=seed, lm_options=lm_options)
        restarts.append(i)
        potentials.append(solution.potentials[-1])
    return NashSolution(solution=solution, gap=gap, restarts=tuple(restarts), potentials=tuple(potentials))
