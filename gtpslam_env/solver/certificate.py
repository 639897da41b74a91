"""The IBR certificate of a joint minimiser from its one linearisation.

GTP-SLAM certifies the joint potential minimiser ``x̂`` as a Nash equilibrium by one IBR round
from it (:func:`gtpslam_env.solver.solve_ibr`): each player's best response moves it less than
IBR's tolerances. Each best response builds its own factor graph and runs its own LM, which at a
minimiser stops after one linearisation.

The game is an exact potential game: ``L^i = p + c^i(x_{−i})`` (:mod:`gtpslam_env.game`), so
player ``i``'s best-response problem at ``x̂`` has the Gauss–Newton system of the joint graph's
rows restricted to player ``i``'s columns (its states, controls and, for the landmark observer,
the landmarks it observes; the others' variables held). :func:`response_steps` takes that
system for every player from one linearisation of the joint graph (each player's Gauss–Newton
best-response step, the one its own graph gives, to round-off), and
:func:`linearised_certificate` tests the steps against IBR's tolerances as one IBR round tests
its best responses. When every step passes, ``x̂`` is certified (one round, converged) and
returned unchanged; otherwise the caller runs IBR. The steps are Jacobi (every player's from
``x̂``) where IBR's are Gauss–Seidel (each from the earlier players' moves): they differ to second
order in steps that are below the tolerance.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse.linalg

from gtpslam_env import game as game_terms
from gtpslam_env.game import Game
from gtpslam_env.solver.factors import observed_landmarks
from gtpslam_env.solver.ibr import BestResponseRecord, GameSolution, PotentialSolver, default_order
from gtpslam_env.solver.lm import linearize, sparse_jacobian
from gtpslam_env.solver.variables import control_key, landmark_key


@dataclass(frozen=True)
class ResponseStep:
    """Player ``player``'s Gauss–Newton best-response step from one point (tangent units: a pose's
    ``(δx, δy)`` in its body frame, ``δθ``; controls; landmarks in the world frame), the largest
    changes it makes (as :class:`~gtpslam_env.solver.ibr.BestResponseRecord` measures a best
    response's) and the decrease of the player's objective its Gauss–Newton model predicts."""

    player: int
    poses: np.ndarray  # (number of state variables, 3)
    controls: np.ndarray  # (K,)
    landmarks: np.ndarray  # (landmarks it observes, 2)
    decrease: float

    @property
    def change(self) -> float:
        """[m] the largest position change."""
        return float(np.hypot(self.poses[:, 0], self.poses[:, 1]).max(initial=0.0))

    @property
    def heading_change(self) -> float:
        return float(np.abs(self.poses[:, 2]).max(initial=0.0))

    @property
    def control_change(self) -> float:
        return float(np.abs(self.controls).max(initial=0.0))

    @property
    def landmark_change(self) -> float:
        return float(np.hypot(self.landmarks[:, 0], self.landmarks[:, 1]).max(initial=0.0))


def response_steps(
    game: Game,
    states: np.ndarray,
    controls: np.ndarray,
    landmarks: np.ndarray | None,
    solver: PotentialSolver,
    players: Sequence[int] | None = None,
) -> list[ResponseStep] | None:
    """Every player's (or ``players``') Gauss–Newton best-response step at ``states``/``controls``/
    ``landmarks`` in ``game`` with ``solver``'s measurements, from one linearisation of the joint
    graph (``solver``'s, reused); ``None`` if a player's system is singular."""
    players = range(game.n_players) if players is None else players
    problem = solver.problem(game, states, controls, landmarks)
    linear = linearize(problem, problem.initial_values(), problem.base)  # the base arrays: these, in full
    offsets, at = {}, 0
    for key, dim in sorted(problem.layout.keys_with_dims()):  # sparseJacobian_'s columns: sorted keys
        offsets[key] = at
        at += dim
    a, b = sparse_jacobian(linear, at)
    a = a.tocsc()
    steps = []
    for i in players:
        s_keys = problem.layout.state_keys(i)
        keys = [(k, 3) for k in s_keys] + [(control_key(i, k), 1) for k in range(game.horizon)]
        if landmarks is not None:
            observed = observed_landmarks(solver.measurements, i)
            keys += [(landmark_key(j), 2) for j in observed if landmark_key(j) in offsets]
        cols = np.concatenate([np.arange(offsets[k], offsets[k] + d) for k, d in keys])
        a_i = a[:, cols]
        rhs = a_i.T @ b
        try:
            step = scipy.sparse.linalg.spsolve((a_i.T @ a_i).tocsc(), rhs)
        except RuntimeError:  # singular
            return None
        if not np.all(np.isfinite(step)):
            return None
        n_s, k = 3 * len(s_keys), game.horizon
        # the model's decrease ‖b‖² − ‖A_i δ − b‖² at its minimiser δ is bᵀA_i δ
        decrease = float(rhs @ step)
        steps.append(
            ResponseStep(i, step[:n_s].reshape(-1, 3), step[n_s : n_s + k], step[n_s + k :].reshape(-1, 2), decrease)
        )
    return steps


def linearised_certificate(
    game: Game,
    solution: GameSolution,
    solver: PotentialSolver,
    *,
    order: Sequence[int] | None = None,
    tol: float = 1e-3,
    heading_tol: float = 1e-4,
    control_tol: float = 1e-3,
) -> GameSolution | None:
    """One IBR round's test of ``solution`` (a joint minimiser of ``game`` with ``solver``'s
    measurements) from one linearisation of the joint graph (see the module docstring).

    Per player (in ``order``, default :func:`~gtpslam_env.solver.ibr.default_order`) its Gauss–Newton
    best-response step from ``solution`` (:func:`response_steps`); the test is
    :func:`~gtpslam_env.solver.solve_ibr`'s: every position and landmark moves less than ``tol`` [m],
    every heading less than ``heading_tol`` [rad], every control less than ``control_tol`` [rad/s].
    Passed: ``solution``'s arrays as an IBR solution (``method="ibr"``, one round, converged, one
    linearisation; its history holds each player's step: the changes, the objective before and the
    model's objective after it, ``iterations`` 0). Not passed, or a player's system singular:
    ``None`` (run IBR)."""
    start = time.perf_counter()
    order = default_order(game.n_players) if order is None else tuple(int(i) for i in order)
    states, controls, lms = solution.states, solution.controls, solution.landmarks
    steps = response_steps(game, states, controls, lms, solver, order)
    if steps is None:
        return None
    history = []
    for s in steps:
        within = s.change < tol and s.landmark_change < tol
        if not (within and s.heading_change < heading_tol and s.control_change < control_tol):
            return None
        cost = game_terms.player_cost_value(
            s.player, states, controls, game, landmarks=lms, measurements=solver.measurements
        )
        history.append(
            BestResponseRecord(
                1,
                s.player,
                cost,
                cost - s.decrease,
                solution.potential,
                s.change,
                0,
                True,
                s.heading_change,
                s.control_change,
                s.landmark_change,
            )
        )
    costs = np.array([h.cost_before for h in sorted(history, key=lambda h: h.player)])
    return GameSolution(
        states=states,
        controls=controls,
        landmarks=lms,
        method="ibr",
        converged=True,
        rounds=1,
        potentials=(solution.potential, solution.potential),
        costs=costs,
        iterations=1,
        wall_time=time.perf_counter() - start,
        max_change=max(h.change for h in history),
        history=tuple(history),
    )
