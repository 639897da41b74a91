"""Start conditioning: the game as a prior on the trajectories *given* the starts.

Real drivers cannot choose where they start. In the estimation game the uncertain starts
``x_0`` are variables, and the drivers' game terms ``P(z; x_0)`` (lane, heading, effort,
dynamics, the 1/d interactions; ``z`` the rest of the trajectories) push them: the 1/d
terms summed over the horizon move an unseen vehicle's start metres along the road, many
prior σ from where its prior and the measurements put it.

Read the game as a prior on ``z`` given the starts, ``p(z | x_0) ∝ exp(−P(z; x_0)) / Z(x_0)``.
Minimising ``prior(x_0) + meas + P`` jointly drops the normaliser; its Laplace
approximation is ``−log Z(x_0) ≈ −V(x_0)`` with ``V(x_0) = min_z P(z; x_0)``, the value of
the drivers' game from those starts with no measurements (the *prediction*). The
start-conditioned estimate minimises

    J(x_0, z) = prior(x_0) + meas(x_0, z) + P(z; x_0) − V(x_0).

By the envelope theorem ``∇V(x_0) = ∂P/∂x_0`` at the prediction ``z*(x_0)``: exactly the
push, which ``J`` cancels (for an unseen vehicle ``z ≈ z*(x_0)``, so its start stays at
its prior mean; for a linear-Gaussian game ``P − V`` is constant along ``z = z*(x_0)``, so
the starts are set by their prior and the measurements alone).

:func:`solve_start_conditioned` finds a stationary point of ``J`` by a fixed point on the
start estimate ``x̂_0``: (a) solve the prediction from ``x̂_0`` (warm-started) and take
``g = ∂P/∂x_0`` there (:func:`start_gradient`); (b) solve the estimation game with each
uncertain start's prior mean moved to ``μ' = μ + σ² g / 2`` (:func:`shifted_start_priors`;
costs are ``‖(x − μ)/σ‖²``, so the moved prior adds the force ``−g``); (c) repeat from the
new ``x̂_0`` until it moves less than ``tol`` prior σ. At the fixed point the stationarity
conditions are exactly ``J``'s, and the estimate is a Nash equilibrium of a game (the one
with the moved priors), so the IBR certificate applies to it unchanged. The iteration is
Anderson-accelerated (the weakly determined mode, an unseen vehicle's start, otherwise
contracts slowly: by ``H_V / (H_V + 2/σ²)`` per step, ``H_V`` the curvature of ``V``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from gtpslam_env import game as game_terms
from gtpslam_env.game import Game
from gtpslam_env.solver.ibr import GameSolution, solve_potential
from gtpslam_env.solver.lm import LMOptions

GRADIENT_STEP = 1e-5  # [m, rad] central-difference step of start_gradient


def held_starts(game: Game, starts: np.ndarray | None = None) -> Game:
    """The drivers' game with every start held fixed: at ``starts`` ``(N, 3)``, or at the
    known states and prior means of ``game``. No start prior remains."""
    x0 = np.array(game.initial_states if starts is None else starts, dtype=float)
    if x0.shape != game.initial_states.shape:
        raise ValueError(f"starts must be {game.initial_states.shape}, got {x0.shape}")
    return replace(game, initial_states=x0, initial_std=np.zeros_like(game.initial_std))


def predict(game: Game, *, initial: Any = None, lm_options: LMOptions | None = None) -> GameSolution:
    """The prediction: the drivers' game (no measurements) solved with the starts held at
    ``game.initial_states`` (known states and prior means), by the joint potential LM.
    ``initial``: a warm start (see :func:`gtpslam_env.solver.initial_arrays`)."""
    return solve_potential(held_starts(game), initial=initial, lm_options=lm_options)


def start_gradient(game: Game, states: np.ndarray, controls: np.ndarray, players=None) -> np.ndarray:
    """``∂P/∂x_0`` ``(N, 3)``: the gradient of the drivers' game potential (no start priors,
    no measurements) with respect to each player's start, at ``states``/``controls``.

    Central differences (step :data:`GRADIENT_STEP`) of :func:`gtpslam_env.game.potential_residuals`,
    ``2 Jᵀ r``; rows of players not in ``players`` (default: every player) are zero. At a
    prediction ``z*(x_0)`` this is ``∇V(x_0)`` (envelope theorem)."""
    states = np.array(states, dtype=float)
    held = held_starts(game, states[:, 0])
    r0 = game_terms.potential_residuals(states, controls, held)
    out = np.zeros((game.n_players, 3))
    for i in range(game.n_players) if players is None else players:
        for d in range(3):
            plus, minus = states.copy(), states.copy()
            plus[i, 0, d] += GRADIENT_STEP
            minus[i, 0, d] -= GRADIENT_STEP
            jac = game_terms.potential_residuals(plus, controls, held) - game_terms.potential_residuals(
                minus, controls, held
            )
            out[i, d] = float(jac @ r0) / GRADIENT_STEP  # 2 · (Δr / 2h) · r
    return out


def shifted_start_priors(game: Game, gradient: np.ndarray) -> Game:
    """``game`` with each uncertain start's prior mean moved to ``μ + σ² g / 2``.

    The moved prior ``‖(x_0 − μ')/σ‖²`` has gradient ``2(x_0 − μ)/σ² − g``: it adds the
    constant force ``−g`` (``g`` = ``gradient`` ``(N, 3)``). Known starts are unchanged."""
    mean = np.array(game.initial_states, dtype=float) + game.initial_std**2 * np.asarray(gradient) / 2.0
    for i in range(game.n_players):
        if game.fixed_initial(i):
            mean[i] = game.initial_states[i]
    return replace(game, initial_states=mean)


@dataclass(frozen=True)
class StartConditioned:
    """The result of :func:`solve_start_conditioned`.

    ``solution``: the estimate, an equilibrium of ``game`` (the estimation game with the
    moved start priors); ``prediction``: the drivers' game solved from the final start
    estimate; ``iterations``: fixed-point iterations; ``moves``: after each, the largest
    change of the start estimate in prior σ; ``converged``: the last move was below ``tol``.
    """

    solution: GameSolution
    game: Game
    prediction: GameSolution
    iterations: int
    moves: tuple[float, ...]
    converged: bool
    lm_iterations: int
    wall_time: float


Solve = Callable[[Game, Any], GameSolution]


def solve_start_conditioned(
    game: Game,
    solve: Solve,
    *,
    initial: Any,
    tol: float = 0.05,
    max_iterations: int = 8,
    memory: int = 3,
    lm_options: LMOptions | None = None,
) -> StartConditioned:
    """The start-conditioned estimate (see the module docstring).

    ``solve(game, initial)`` solves the estimation game ``game`` (its observations and
    landmarks bound in by the caller) from ``initial`` and returns a :class:`GameSolution`;
    ``initial``: the first guess ``(states, controls, landmarks)``, also the first
    prediction's warm start. Stops when the start estimate moves less than ``tol`` prior σ
    (every component) or after ``max_iterations``; Anderson mixing over the last ``memory``
    iterates (0: the plain fixed point).
    """
    start = time.perf_counter()
    free = [i for i in range(game.n_players) if not game.fixed_initial(i)]
    if not free:  # every start known: nothing pushes, the plain estimation game
        sol = solve(game, initial)
        pred = predict(game, initial=initial, lm_options=lm_options)
        return StartConditioned(sol, game, pred, 1, (0.0,), True, sol.iterations + pred.iterations, sol.wall_time)
    scale = np.where(game.initial_std[free] > 0, game.initial_std[free], 1.0)
    x0 = np.array(game.initial_states, dtype=float)
    pred_initial, est_initial = initial[:2], initial
    xs: list[np.ndarray] = []
    gs: list[np.ndarray] = []
    moves: list[float] = []
    lm_iterations = 0
    converged = False
    for _ in range(max_iterations):
        pred = predict(replace(game, initial_states=x0), initial=pred_initial, lm_options=lm_options)
        pred_initial = (pred.states, pred.controls)
        shifted = shifted_start_priors(game, start_gradient(game, pred.states, pred.controls, free))
        sol = solve(shifted, est_initial)
        est_initial = (sol.states, sol.controls, sol.landmarks)
        lm_iterations += pred.iterations + sol.iterations
        x_in = (x0[free] / scale).ravel()
        x_out = (sol.states[free, 0] / scale).ravel()
        moves.append(float(np.abs(x_out - x_in).max()))
        if moves[-1] < tol:
            converged = True
            break
        xs, gs = (xs + [x_in])[-(memory + 1) :], (gs + [x_out])[-(memory + 1) :]
        x_next = _anderson(xs, gs)
        x0 = x0.copy()
        x0[free] = x_next.reshape(-1, 3) * scale
    return StartConditioned(
        solution=sol,
        game=shifted,
        prediction=pred,
        iterations=len(moves),
        moves=tuple(moves),
        converged=converged,
        lm_iterations=lm_iterations,
        wall_time=time.perf_counter() - start,
    )


def _anderson(xs: list[np.ndarray], gs: list[np.ndarray]) -> np.ndarray:
    """Anderson mixing (type II) of fixed-point iterates ``g_k = T(x_k)``: the plain step
    ``g_k`` with one iterate, else ``g_k − ΔG γ`` with ``γ`` minimising ``‖f_k − ΔF γ‖``."""
    if len(xs) < 2:
        return gs[-1]
    f = [g - x for x, g in zip(xs, gs, strict=True)]
    d_f = np.stack([b - a for a, b in zip(f[:-1], f[1:], strict=True)], axis=1)
    d_g = np.stack([b - a for a, b in zip(gs[:-1], gs[1:], strict=True)], axis=1)
    gamma = np.linalg.lstsq(d_f, f[-1], rcond=None)[0]
    return gs[-1] - d_g @ gamma
