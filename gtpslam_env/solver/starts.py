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

(``push="value"`` below.) By the envelope theorem ``∇V(x_0) = ∂P/∂x_0`` at the prediction ``z*(x_0)``: exactly the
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

Measured, that cancellation is exact only where the estimate's configuration matches the
prediction's: where they differ (an unseen vehicle next to a measured one that is not
where the prediction put it) the game's forces at the estimate and at the prediction
differ, and with the game's stiff weights the difference still moves starts by metres.
The default (``push="equilibrium"``, :func:`equilibrium_push`) therefore cancels the
game's force along the path the estimate itself follows: the start is a *parameter* of
the players' best responses, fitted to its prior and the measurements through the
equilibrium's response ``dz/dx_0`` (the equilibrium's sensitivity to its starts, from the
Gauss–Newton Hessian). Its stationarity condition is ``∇prior + d meas/dx_0 = 0``, with
``d/dx_0`` the total derivative along the equilibrium; in the linear-Gaussian case the
start is then set by its prior and the measurements alone.

That condition makes the ``"equilibrium"`` fixed point the stationary point of the bilevel
objective ``prior(x_0) + meas(x_0, z*(x_0))``. :func:`newton_start_conditioned` finds it by
Gauss–Newton on that objective, in one LM loop from the guess (the sensitivity ``dz*/dx_0``
from a partial elimination with the starts last), to the fixed point itself rather than to a
step below ``tol`` (the estimators' ``start_method="newton"``; about half the linearisations).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Any

import gtsam
import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from gtpslam_env import game as game_terms
from gtpslam_env import jit
from gtpslam_env.angles import wrap_angle
from gtpslam_env.game import Game, Measurements
from gtpslam_env.solver.factors import LeastSquaresProblem, build_problem
from gtpslam_env.solver.ibr import GameSolution, PotentialSolver, initial_arrays, solve_potential, start_prior_graph
from gtpslam_env.solver.lm import (
    LMOptions,
    LMState,
    damped_system,
    extend_rule_for,
    lm_step,
    sparse_jacobian,
    try_step,
)
from gtpslam_env.solver.variables import Layout, control_key, state_key

SEED_PREDICTION_ITERATIONS = 4  # LM iterations of the prediction that seeds the fixed point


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


def start_gradient(
    game: Game,
    states: np.ndarray,
    controls: np.ndarray,
    players=None,
    *,
    solver: PotentialSolver | None = None,
    landmarks: np.ndarray | None = None,
) -> np.ndarray:
    """``∂P/∂x_0`` ``(N, 3)``: the gradient of the drivers' game potential (no start priors,
    no measurements) with respect to each player's start, at ``states``/``controls``.

    ``2 Jᵀr`` of the drivers' terms linearised there (their analytic Jacobians, those of
    :func:`gtpslam_env.game.potential_residuals`), turned from GTSAM's body-frame tangent
    into the world frame; rows of players not in ``players`` (default: every player) are
    zero. At a prediction ``z*(x_0)`` this is ``∇V(x_0)`` (envelope theorem). ``solver``:
    a :class:`~gtpslam_env.solver.ibr.PotentialSolver` of ``game`` (with ``landmarks``, the
    guess its graphs are keyed on) whose drivers' graph to reuse when every player in
    ``players`` has an uncertain start; default: a graph built here."""
    states = np.array(states, dtype=float)
    n = game.n_players
    players = list(range(n)) if players is None else list(players)
    if solver is not None and all(not game.fixed_initial(i) for i in players):
        drivers, _ = solver.parts(game, states, controls, landmarks)
    else:  # every start a variable (the graph holds no start prior, so the σ's do not matter)
        free = replace(game, initial_states=states[:, 0], initial_std=np.ones_like(game.initial_std))
        drivers = build_problem(free, None, states, controls, None, None, start_priors=False)
    values = drivers.layout.to_values(states, controls, None)
    drivers.prime(states, controls, None)
    try:
        grad = drivers.graph.linearize(values).gradientAtZero()  # Jᵀr in the tangent = ½∇P
    finally:
        drivers.unprime()
    out = np.zeros((n, 3))
    for i in players:
        t = grad.at(state_key(i, 0))
        c, s = np.cos(states[i, 0, 2]), np.sin(states[i, 0, 2])
        out[i] = 2.0 * np.array([c * t[0] - s * t[1], s * t[0] + c * t[1], t[2]])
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


def equilibrium_push(
    game: Game,
    states: np.ndarray,
    controls: np.ndarray,
    landmarks: np.ndarray | None = None,
    measurements: Measurements | None = None,
    *,
    solver: PotentialSolver | None = None,
) -> np.ndarray:
    """``dP/dx_0`` ``(N, 3)`` along the estimation game's equilibrium path: the total
    derivative of the drivers' game potential ``P`` (no start priors, no measurements) with
    respect to each uncertain start when the trajectories ``z`` follow the equilibrium of
    the estimation game (measurements included) from those starts.

    ``dP/dx_0 = ∂P/∂x_0 − H_{x z} H_{z z}⁻¹ ∂P/∂z`` with ``H`` the Gauss–Newton Hessian of the
    estimation game's potential at ``states``/``controls``/``landmarks`` (an equilibrium: the
    sensitivity ``dz/dx_0 = −H_{z z}⁻¹ H_{z x}`` of the equilibrium to the starts), solved by
    GTSAM's sparse elimination. Rows of known starts are zero. ``solver``: a
    :class:`~gtpslam_env.solver.ibr.PotentialSolver` of the estimation game (with
    ``measurements``) whose graphs to reuse; default: built here.

    Moving each start prior mean by ``σ² g / 2`` with this ``g`` makes the start's
    stationarity condition ``∇prior + d meas/dx_0 = 0``: the start is fitted to its prior and
    to the measurements through the equilibrium's response, and the game's own terms exert no
    force on it (an unseen vehicle's start stays at its prior mean).
    """
    n = game.n_players
    free = [i for i in range(n) if not game.fixed_initial(i)]
    out = np.zeros((n, 3))
    if not free:
        return out
    states = np.asarray(states, dtype=float)
    solver = solver if solver is not None else PotentialSolver(measurements)
    # the start priors are left out: they touch only x_0, which δx_0 = 0 below holds, so they change nothing
    drivers, measured, problem = solver.linearize_parts(game, states, controls, landmarks)
    return _push_from_linear(game, states, free, drivers, measured, problem.layout, problem.ordering)


_EPS = 1e-6


@lru_cache(maxsize=64)
def _linear_term_groups(
    layout: Layout, starts: tuple[int, ...]
) -> list[tuple[list, np.ndarray, gtsam.noiseModel.Base]]:
    """The keys of the drivers' gradient grouped as ``(x_k, u_k)`` per player (``x_0`` of
    ``starts`` left out): per group the arguments ``key, A, key, A, …`` of a Jacobian factor
    ``ε δ`` on them, the group's entries in ``VectorValues.vector()`` (key order) of a
    gradient over every state and control of ``layout``, and the factor's unit noise model."""
    dims = {key: dim for key, dim in layout.keys_with_dims() if gtsam.Symbol(key).chr() in (ord("x"), ord("u"))}
    offsets, at = {}, 0
    for key in sorted(dims):
        offsets[key] = at
        at += dims[key]
    groups = []
    for i in layout.players:
        for k in range(layout.horizon + 1):
            keys = [key for key in (state_key(i, k), control_key(i, k)) if key in dims and key not in starts]
            if keys:
                rows = np.concatenate([np.arange(offsets[key], offsets[key] + dims[key]) for key in keys])
                eye = np.eye(len(rows)) * _EPS
                blocks, col = [], 0
                for key in keys:
                    blocks += [key, np.ascontiguousarray(eye[:, col : col + dims[key]])]
                    col += dims[key]
                groups.append((blocks, rows, gtsam.noiseModel.Unit.Create(len(rows))))
    return groups


def _push_from_linear(
    game: Game,
    states: np.ndarray,
    free: list[int],
    drivers: gtsam.GaussianFactorGraph,
    measured: gtsam.GaussianFactorGraph,
    layout,
    ordering: gtsam.Ordering | None = None,
) -> np.ndarray:
    """:func:`equilibrium_push` from the drivers' terms and the measurements linearised at ``states``
    (``ordering``: an elimination ordering of their variables, e.g. the joint problem's; default COLAMD)."""
    out = np.zeros((game.n_players, 3))
    linear = gtsam.GaussianFactorGraph()
    linear.push_back(drivers)
    linear.push_back(measured)
    grad_p = drivers.gradientAtZero()  # Jᵀr = ½∇P
    starts = [state_key(i, 0) for i in free]
    system = gtsam.GaussianFactorGraph()
    system.push_back(linear)
    for key in starts:  # δx_0 = 0: solve in z alone
        system.add(key, np.eye(3) * 1e8, np.zeros(3))
    # ½‖ε δ − g/ε‖² = −gᵀδ + O(ε²): the linear term of H_zz λ = ∂P/∂z, one factor per (x_k, u_k) of a player
    # (they share a dynamics factor already, so the pairs add no fill-in)
    grad = grad_p.vector()
    for blocks, rows, model in _linear_term_groups(layout, tuple(starts)):
        # the constructor and push_back: half the cost of GaussianFactorGraph.add's overload resolution
        system.push_back(gtsam.JacobianFactor(*blocks, grad[rows] / _EPS, model))
    # sequentially, in the joint problem's ordering if given: as in lm_step, faster than the multifrontal
    # optimize() (which also recomputes COLAMD), the same λ to round-off
    delta = system.eliminateSequential(ordering).optimize() if ordering is not None else system.optimize()
    zeros = gtsam.VectorValues()
    for key in starts:
        zeros.insert(key, np.zeros(3))
    lam = delta.update(zeros)  # λ: δ with δx_0 exactly 0
    h_lam = linear.gradient(lam)  # Aᵀ(Aλ − b)
    h_zero = linear.gradientAtZero()  # −Aᵀb
    for i, key in zip(free, starts, strict=True):
        tangent = grad_p.at(key) - (h_lam.at(key) - h_zero.at(key))
        c, s = np.cos(states[i, 0, 2]), np.sin(states[i, 0, 2])
        out[i] = 2.0 * np.array([c * tangent[0] - s * tangent[1], s * tangent[0] + c * tangent[1], tangent[2]])
    return out


@dataclass(frozen=True)
class StartConditioned:
    """The result of :func:`solve_start_conditioned`.

    ``solution``: the estimate, an equilibrium of ``game`` (the estimation game with the
    moved start priors); ``push``: the ``g`` ``(N, 3)`` the priors were moved by;
    ``iterations``: estimation solves (interleaved: the first solve plus one per push);
    ``moves``: after each, the largest change of the start estimate in prior σ (interleaved:
    the first solve's, then each pushed LM step's); ``converged``: the last move was below
    ``tol`` (and, interleaved, the LM converged after it). ``phase_times``: wall seconds of
    its phases, ``"prediction"`` (the seed prediction and its gradient), ``"first_solve"``
    and ``"fixed_point"`` (the pushes and the solves or LM steps after the first solve).
    ``stop``: which stop fired (:data:`START_STOPS`): ``"tolerance"`` (converged),
    ``"iterations"`` (the push or LM iteration limit), ``"stalled"`` (:func:`newton_start_conditioned`'s
    start steps stopped contracting near the tolerance, see :func:`start_steps_stalled`),
    ``"no-descent"`` (no step decreased the cost, λ above its maximum) or ``"not-fitted"``
    (every start known).
    """

    solution: GameSolution
    game: Game
    push: np.ndarray
    iterations: int
    moves: tuple[float, ...]
    converged: bool
    lm_iterations: int
    wall_time: float
    phase_times: dict[str, float] = field(default_factory=dict)
    stop: str = "tolerance"


Solve = Callable[[Game, Any], GameSolution]
PUSHES = ("equilibrium", "value")


def solve_start_conditioned(
    game: Game,
    solve: Solve,
    *,
    initial: Any,
    measurements: Measurements | None = None,
    push: str = "equilibrium",
    tol: float = 0.05,
    max_iterations: int = 8,
    memory: int = 3,
    lm_options: LMOptions | None = None,
    interleave: bool = True,
) -> StartConditioned:
    """The start-conditioned estimate (see the module docstring).

    ``solve(game, initial)`` solves the estimation game ``game`` (with ``measurements``,
    which the caller binds in) from ``initial`` ``(states, controls, landmarks)`` and
    returns a :class:`GameSolution`. ``push``: which ``g`` moves the start priors:

    - ``"equilibrium"`` (default): :func:`equilibrium_push` at the current estimate, so the
      game exerts no force on the starts (each start fitted to its prior and the
      measurements through the equilibrium's response);
    - ``"value"``: ``∇V(x̂_0)`` from the prediction from the current start estimate
      (:func:`start_gradient` at :func:`predict`), the Laplace-normalised game prior ``J``.

    Both begin from ``∇V`` at the prior means (one prediction, at most
    :data:`SEED_PREDICTION_ITERATIONS` LM iterations: it only seeds the fixed point). The iterate (the push for
    ``"equilibrium"``, the start estimate for ``"value"``) is Anderson-mixed over the last
    ``memory`` iterations; stops when the start estimate moves less than ``tol`` prior σ
    (every component) or after ``max_iterations`` estimation solves. When ``solve`` is a
    :class:`~gtpslam_env.solver.ibr.PotentialSolver`, the pushes reuse its graphs.

    With ``push="equilibrium"``, ``solve`` a PotentialSolver and ``interleave`` (default),
    the solves after the first are not run to convergence one by one: one LM loop
    (:func:`interleaved_fixed_point`) takes one step per push, each push evaluated on the
    step's own linearisation, until the start estimate moves less than ``tol`` prior σ in
    a step; then the push is held and the LM runs to convergence. The stationarity
    conditions at the end are the same (the solution minimises the returned game, moved
    by the push at a point within ``tol`` of it), at about a third of the linearisations.
    ``interleave=False`` runs every solve to convergence (the fixed point as first built).
    """
    if push not in PUSHES:
        raise ValueError(f"push must be one of {PUSHES}, got {push!r}")
    start = time.perf_counter()
    free = [i for i in range(game.n_players) if not game.fixed_initial(i)]
    if not free:  # every start known: nothing to condition
        sol = solve(game, initial)
        return StartConditioned(
            sol, game, np.zeros((game.n_players, 3)), 1, (0.0,), True, sol.iterations, 0.0, stop="not-fitted"
        )
    scale = np.where(game.initial_std[free] > 0, game.initial_std[free], 1.0)
    seed_options = replace(lm_options or LMOptions(), max_iterations=SEED_PREDICTION_ITERATIONS)
    pred = predict(game, initial=initial[:2], lm_options=seed_options)  # it only seeds the first push
    lm_iterations = pred.iterations
    g = start_gradient(
        game, pred.states, pred.controls, free, solver=_solver_of(solve, measurements), landmarks=initial[2]
    )
    phases = {"prediction": time.perf_counter() - start, "first_solve": 0.0, "fixed_point": 0.0}
    x0 = np.array(game.initial_states, dtype=float)
    pred_initial, est_initial = (pred.states, pred.controls), initial
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    moves: list[float] = []
    converged = False
    for _ in range(max_iterations):
        shifted = shifted_start_priors(game, g)
        solve_start = time.perf_counter()
        sol = solve(shifted, est_initial)
        phases["first_solve" if not moves else "fixed_point"] += time.perf_counter() - solve_start
        est_initial = (sol.states, sol.controls, sol.landmarks)
        lm_iterations += sol.iterations
        x_in = (x0[free] / scale).ravel()
        x_out = (sol.states[free, 0] / scale).ravel()
        moves.append(float(np.abs(x_out - x_in).max()))
        if moves[-1] < tol:
            converged = True
            break
        if push == "equilibrium" and interleave and isinstance(solve, PotentialSolver):
            return interleaved_fixed_point(
                game,
                solve,
                sol,
                g,
                tol=tol,
                max_pushes=max_iterations - len(moves),
                memory=memory,
                lm_options=lm_options,
                moves=moves,
                lm_iterations=lm_iterations,
                start=start,
                phase_times=phases,
            )
        if push == "equilibrium":
            x0 = np.array(sol.states[:, 0], dtype=float)
            g_new = equilibrium_push(
                game, sol.states, sol.controls, sol.landmarks, measurements, solver=_solver_of(solve, measurements)
            )
            xs, ys = (xs + [g[free].ravel()])[-(memory + 1) :], (ys + [g_new[free].ravel()])[-(memory + 1) :]
            g = g.copy()
            g[free] = anderson_step(xs, ys).reshape(-1, 3)
        else:
            xs, ys = (xs + [x_in])[-(memory + 1) :], (ys + [x_out])[-(memory + 1) :]
            x0 = x0.copy()
            x0[free] = anderson_step(xs, ys).reshape(-1, 3) * scale
            pred = predict(replace(game, initial_states=x0), initial=pred_initial, lm_options=lm_options)
            pred_initial = (pred.states, pred.controls)
            lm_iterations += pred.iterations
            g = start_gradient(game, pred.states, pred.controls, free)
    phases["fixed_point"] = time.perf_counter() - start - phases["prediction"] - phases["first_solve"]
    stop = "tolerance" if converged else "iterations"
    return _conditioned(game, shifted, sol, moves, converged, lm_iterations, start, phases, stop)


def interleaved_fixed_point(
    game: Game,
    solver: PotentialSolver,
    solution: GameSolution,
    push: np.ndarray,
    *,
    tol: float,
    max_pushes: int,
    memory: int = 3,
    lm_options: LMOptions | None = None,
    moves: list[float] | None = None,
    lm_iterations: int = 0,
    start: float | None = None,
    phase_times: dict[str, float] | None = None,
) -> StartConditioned:
    """The start fixed point continued from ``solution``, a converged solve of
    ``shifted_start_priors(game, push)``, as one LM loop (see :func:`solve_start_conditioned`).

    Each iteration linearises the drivers' terms and the measurements once at the current
    iterate, takes the push there (:func:`equilibrium_push`'s formula on that linearisation),
    Anderson-mixes it with the earlier ones (``memory``), moves the start priors by it and
    takes one LM step on that game. When a step moves the start estimate less than ``tol``
    prior σ (or after ``max_pushes`` pushes) the push is held and the LM steps on to
    convergence. ``moves``: earlier moves to extend (the first solve's); ``phase_times``: the
    earlier phases' (``"fixed_point"`` is set to the time from ``start`` not in them).
    """
    start = time.perf_counter() if start is None else start
    opts = lm_options or LMOptions()
    free = [i for i in range(game.n_players) if not game.fixed_initial(i)]
    scale = np.where(game.initial_std[free] > 0, game.initial_std[free], 1.0)
    arrays = (solution.states, solution.controls, solution.landmarks)
    drivers, measured = solver.parts(game, *arrays)
    problem = solver.problem(shifted_start_priors(game, push), *arrays)
    ordering = problem.ordering if problem.ordering is not None else problem.graph.orderingCOLAMD()
    values = problem.initial_values()
    state = LMState(values, problem.arrays(values), 0.0)
    moves = list(moves or [])
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    g = np.array(push, dtype=float)
    shifted = shifted_start_priors(game, g)
    pushes, held, iterations = 0, max_pushes <= 0, 0
    while iterations < opts.max_iterations and not (state.gave_up or (held and state.converged)):
        lin_d, lin_m = _linearize_parts(problem, drivers, measured, state)
        iterations += 1
        if not held:
            g_new = _push_from_linear(game, state.arrays[0], free, lin_d, lin_m, problem.layout, ordering)
            xs, ys = (xs + [g[free].ravel()])[-(memory + 1) :], (ys + [g_new[free].ravel()])[-(memory + 1) :]
            g = g.copy()
            g[free] = anderson_step(xs, ys).reshape(-1, 3)
            shifted = shifted_start_priors(game, g)
            pushes += 1
        linear = gtsam.GaussianFactorGraph()
        linear.push_back(lin_d)
        linear.push_back(lin_m)
        linear.push_back(start_prior_graph(shifted).linearize(state.values))
        cost = solver.cost_of(shifted)
        state.cost = cost(*state.arrays)
        state.converged = False
        x_in = state.arrays[0][free, 0] / scale
        lm_step(state, linear, cost, problem.arrays, problem.layout, ordering, opts)
        if not held:
            moves.append(float(np.abs(state.arrays[0][free, 0] / scale - x_in).max()))
            held = moves[-1] < tol or pushes >= max_pushes
    sol = _joint_solution(
        state,
        shifted,
        solver,
        solution.potentials[0],
        solution.iterations + iterations,
        solution.wall_time + time.perf_counter() - start,
    )
    converged = bool(moves and moves[-1] < tol and state.converged)
    phases = dict(phase_times or {})
    phases["fixed_point"] = time.perf_counter() - start - sum(v for k, v in phases.items() if k != "fixed_point")
    stop = "tolerance" if converged else "no-descent" if state.gave_up else "iterations"
    return _conditioned(game, shifted, sol, moves, converged, lm_iterations + iterations, start, phases, stop)


def _linearize_parts(
    problem: LeastSquaresProblem, drivers: LeastSquaresProblem, measured: LeastSquaresProblem, state: LMState
) -> tuple[gtsam.GaussianFactorGraph, gtsam.GaussianFactorGraph]:
    """The drivers' and the measurements' graphs linearised apart at ``state`` (the joint ``problem``'s
    custom terms primed at its arrays, as :func:`gtpslam_env.solver.lm.linearize` does for one graph)."""
    problem.prime(*state.arrays)
    try:
        return drivers.graph.linearize(state.values), measured.graph.linearize(state.values)
    finally:
        problem.unprime()


def _joint_solution(
    state: LMState, shifted: Game, solver: PotentialSolver, first_potential: float, iterations: int, wall_time: float
) -> GameSolution:
    """The joint solve's iterate ``state`` as the :class:`GameSolution` of ``shifted`` (each player's
    cost with the solver's measurements), its potential from ``first_potential`` to ``state.cost``."""
    states, controls, lms = state.arrays
    costs = [
        game_terms.player_cost_value(i, states, controls, shifted, landmarks=lms, measurements=solver.measurements)
        for i in range(shifted.n_players)
    ]
    return GameSolution(
        states=states,
        controls=controls,
        landmarks=lms,
        method="potential",
        converged=state.converged,
        rounds=0,
        potentials=(first_potential, state.cost),
        costs=np.array(costs),
        iterations=iterations,
        wall_time=wall_time,
    )


def _conditioned(
    game: Game,
    shifted: Game,
    solution: GameSolution,
    moves: list[float],
    converged: bool,
    lm_iterations: int,
    start: float,
    phase_times: dict[str, float] | None = None,
    stop: str = "tolerance",
) -> StartConditioned:
    """The result of a start fixed point: ``solution`` of ``shifted`` (``game`` with its start
    priors moved; the push read back from them), after the estimation solves that moved the
    start estimate by ``moves``, timed from ``start``, stopped by ``stop``."""
    return StartConditioned(
        solution=solution,
        game=shifted,
        push=shifted_push(game, shifted),
        iterations=len(moves),
        moves=tuple(moves),
        converged=converged,
        lm_iterations=lm_iterations,
        wall_time=time.perf_counter() - start,
        phase_times=dict(phase_times or {}),
        stop=stop,
    )


def _solver_of(solve: Solve, measurements: Measurements | None) -> PotentialSolver | None:
    """``solve`` if it is a PotentialSolver of these measurements (its graphs serve the push)."""
    return solve if isinstance(solve, PotentialSolver) and solve.measurements is measurements else None


def shifted_push(game: Game, shifted: Game) -> np.ndarray:
    """The ``g`` that :func:`shifted_start_priors` turned ``game`` into ``shifted`` with."""
    std2 = np.where(game.initial_std > 0, game.initial_std**2, 1.0)
    return 2.0 * (shifted.initial_states - game.initial_states) / std2


def anderson_step(xs: list[np.ndarray], gs: list[np.ndarray]) -> np.ndarray:
    """Anderson mixing (type II) of fixed-point iterates ``g_k = T(x_k)``: the plain step
    ``g_k`` with one iterate, else ``g_k − ΔG γ`` with ``γ`` minimising ``‖f_k − ΔF γ‖``."""
    if len(xs) < 2:
        return gs[-1]
    f = [g - x for x, g in zip(xs, gs, strict=True)]
    d_f = np.stack([b - a for a, b in zip(f[:-1], f[1:], strict=True)], axis=1)
    d_g = np.stack([b - a for a, b in zip(gs[:-1], gs[1:], strict=True)], axis=1)
    gamma = np.linalg.lstsq(d_f, f[-1], rcond=None)[0]
    return gs[-1] - d_g @ gamma


START_METHODS = ("fixed-point", "newton")
START_STOPS = ("tolerance", "iterations", "stalled", "no-descent", "not-fitted")
STALL_WINDOW = 3  # start steps in a row that did not contract ...
STALL_RATIO = 0.9  # ... each at least this fraction of the one before ...
STALL_FLOOR = 10.0  # ... the last below this many times the tolerance: the Newton loop has stalled


def start_steps_stalled(moves: list[float] | tuple[float, ...], tol: float) -> bool:
    """Whether the start steps ``moves`` (per iteration, the largest start move [prior σ]) have stopped
    contracting near the tolerance ``tol``: each of the last :data:`STALL_WINDOW` steps is at least
    :data:`STALL_RATIO` times the one before, and the last is below :data:`STALL_FLOOR` ``· tol``.

    A converging Newton loop's steps fall by one to two orders of magnitude each; a stalled one
    repeats a step of the same size (measured on the dense road at σ 1: the starts flip between two
    points 0.0023–0.0024 prior σ apart, the outer gradient reversing with them, with a fresh Hessian
    or a reused one: a kink of the bilevel objective, which Gauss–Newton steps across and back).
    Further iterations would only repeat it, up to the iteration limit; the floor keeps the rule from
    firing far from the fixed point, where steps may grow for a few iterations."""
    if len(moves) <= STALL_WINDOW or not moves[-1] < STALL_FLOOR * tol:
        return False
    last = moves[-STALL_WINDOW - 1 :]
    return all(b >= STALL_RATIO * a for a, b in zip(last[:-1], last[1:], strict=True))


def _rotation_blocks(states: np.ndarray, free: list[int]) -> np.ndarray:
    """Per free start, the world-from-tangent rotation ``diag(R(θ), 1)`` ``(len(free), 3, 3)``."""
    c, s = np.cos(states[free, 0, 2]), np.sin(states[free, 0, 2])
    out = np.zeros((len(free), 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1], out[:, 2, 2] = c, -s, s, c, 1.0
    return out


class _Columns:
    """Where each key's tangent block sits in ``VectorValues.vector()`` over every variable (sorted
    keys) and in the columns of a ``sparseJacobian_`` over a subset of them (also sorted keys)."""

    def __init__(self, layout: Layout, graph_keys) -> None:
        dims = dict(layout.keys_with_dims())
        self.offsets, at = {}, 0
        for key in sorted(dims):
            self.offsets[key] = at
            at += dims[key]
        self.size = at
        sub = sorted(int(k) for k in graph_keys)
        blocks = [np.arange(self.offsets[k], self.offsets[k] + dims[k]) for k in sub]
        self.sub_index = np.concatenate(blocks) if blocks else np.zeros(0, dtype=int)  # no measurements: empty

    def rows(self, keys) -> np.ndarray:
        return np.concatenate([np.arange(self.offsets[k], self.offsets[k] + 3) for k in keys])

    def frontal_entries(self, layout: Layout, bayes: gtsam.GaussianBayesNet) -> np.ndarray:
        """The entries of ``VectorValues.vector()`` of the frontal variables of ``bayes`` (a sequential
        elimination's: one a conditional), in the order of its conditionals, which is GTSAM's
        elimination tree's, not the ordering's."""
        dims = dict(layout.keys_with_dims())
        keys = [bayes.at(j).firstFrontalKey() for j in range(bayes.size())]
        return np.concatenate([np.arange(self.offsets[k], self.offsets[k] + dims[k]) for k in keys])


def start_sensitivity(
    bayes: gtsam.GaussianBayesNet, size: int, z_entries: np.ndarray, x_rows: np.ndarray
) -> np.ndarray:
    """``W = ∂δ/∂δx_0`` ``(size, len(x_rows))``: the response of every variable's step (``size``
    entries of ``VectorValues.vector()``) to the starts' (``x_rows``, identity there) in the Bayes net
    ``bayes`` of a partial elimination with the starts left as parents: ``Z = −R_zz⁻¹ R_zx`` in the
    other variables' entries ``z_entries``, those of its frontal variables in the order of its
    conditionals (:meth:`_Columns.frontal_entries`).

    One sparse triangular solve with the ``len(x_rows)`` right-hand sides at once (compiled,
    :data:`UPPER_SOLVE_KERNEL`, where numba is installed; SciPy's otherwise), on the
    conditionals' ``[R S]`` read as one sparse matrix (``sparseJacobian_``, its columns put in
    elimination order): the same ``W`` to round-off as one back-substitution per start component
    (``bayes.optimize`` of each unit step minus that of zero), which at N = 16 (45 start components,
    1,900 conditionals) cost about five times as much."""
    n_z, n_x = len(z_entries), len(x_rows)
    ijs = gtsam.GaussianFactorGraph(bayes).sparseJacobian_()  # 1-based; column ``size`` is the rhs
    rows, cols, vals = ijs[0].astype(np.intp) - 1, ijs[1].astype(np.intp) - 1, ijs[2]
    position = np.full(size + 1, -1, dtype=np.intp)  # sorted-key entry -> elimination column
    position[z_entries] = np.arange(n_z)
    position[x_rows] = n_z + np.arange(n_x)
    col = position[cols]
    in_z, in_x = (col >= 0) & (col < n_z), col >= n_z
    rhs = np.zeros((n_z, n_x))
    np.add.at(rhs, (rows[in_x], col[in_x] - n_z), -vals[in_x])
    out = np.zeros((size, n_x))
    # rows: the conditionals in elimination order, so R_zz is upper triangular
    if UPPER_SOLVE_KERNEL is not None:
        r_zz = scipy.sparse.csr_matrix((vals[in_z], (rows[in_z], col[in_z])), shape=(n_z, n_z))
        out[z_entries] = UPPER_SOLVE_KERNEL(r_zz.indptr, r_zz.indices, r_zz.data, rhs)
    else:
        r_zz = scipy.sparse.csc_matrix((vals[in_z], (rows[in_z], col[in_z])), shape=(n_z, n_z))
        out[z_entries] = scipy.sparse.linalg.spsolve_triangular(r_zz, rhs, lower=False)
    out[x_rows] = np.eye(n_x)
    return out


def upper_solve_loop(indptr: np.ndarray, indices: np.ndarray, data: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``R⁻¹ rhs`` ``(n, m)`` for an upper-triangular ``R`` ``(n, n)`` in CSR (``indptr``, ``indices``,
    ``data``; entries below the diagonal are not read): back-substitution row by row, every right-hand
    side at once. The loop :data:`UPPER_SOLVE_KERNEL` compiles; ``scipy.sparse.linalg.spsolve_triangular``
    is the reference (the same to round-off, ``tests/gtpslam_env/solver/test_solver_starts.py``)."""
    n, m = rhs.shape
    out = rhs.copy()
    for i in range(n - 1, -1, -1):
        diag = 0.0
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            if j == i:
                diag = data[p]
            elif j > i:
                v = data[p]
                for c in range(m):
                    out[i, c] -= v * out[j, c]
        for c in range(m):
            out[i, c] /= diag
    return out


# Compiled (the `fast` extra): at N = 16 on the dense road (45 start components, 5,800 rows) SuperLU's
# triangular solve behind spsolve_triangular took 36 ms a call (docs/speed.md); None without numba.
UPPER_SOLVE_KERNEL = jit.kernel(upper_solve_loop)


def _given(keys: list[int], values: np.ndarray) -> gtsam.VectorValues:
    """A VectorValues of ``keys`` (each 3-dimensional) from ``values`` ``(3·len(keys),)``."""
    out = gtsam.VectorValues()
    for q, key in enumerate(keys):
        out.insert(key, np.ascontiguousarray(values[3 * q : 3 * q + 3]))
    return out


# The outer Hessian is recomputed after a step that shrank the start move by less than this factor (the first
# iteration's is reused while the moves contract faster: it then only sets the rate, and they converge as fast).
# Measured: on the default world (6 episodes) one computation per estimate instead of two to three, the same
# iterations and RMSE to 1e-6 m; on the dense road at σ 1 the moves contract at 0.6 a step with the first
# Hessian alone, as fast as with every one recomputed (0.2-0.5) with this rule.
REFRESH_RATIO = 0.25
# The estimators' Newton loop starts its LM damping here instead of LMOptions' 1: λ enters the starts' 9-by-9
# step as λI against a prior Hessian of 1/σ² in the same units, so λ = 1 halves the first steps towards the
# fixed point. Measured (default world, 6 episodes): 4-5 iterations against 4-5 (σ 0.05) and 4 against 4-5
# (σ 0.5), the estimates within 1e-6 m of RMSE.
NEWTON_LAMBDA_INITIAL = 1e-2
# The Newton loop also stops at a start move below tol whose whole step (the largest change of any state,
# control or landmark entry: m, rad, rad/s) is below this, before the LM's own relative-decrease test fires:
# the loop converges quadratically there (start moves 1 → 0.02 → 2e-4 → 2e-6 prior σ on the default world),
# so the step it would still take is of the order of this bound squared [m]. Measured (20 paper-preset
# episodes): gtp-slam 4.2 → 3.4 start iterations, motion-priors 4.0 → 3.05, the estimates within 1.8e-4 m and
# their RMSE within 2.8e-5 m of the loop without this stop (before the proviso below, which changes 2 of the
# quick preset's 280 such rows); 1e-3 stopped early in half as many episodes (docs/speed.md, "The presets' compute").
NEWTON_STEP_TOL = 1e-2
# ... and only while the start moves contract quadratically: the last at most this fraction of the one before
# (0.006-0.03 on the default world). On the dense road at σ 1 the moves fall 4.5e-3 → 8.1e-4 (0.18) and then
# flip between points 0.0023 prior σ apart (a kink, see start_steps_stalled): no convergence to stop at.
NEWTON_STOP_CONTRACTION = 0.1


def newton_start_conditioned(
    game: Game,
    solver: PotentialSolver,
    *,
    initial: Any,
    tol: float = 1e-3,
    lm_options: LMOptions | None = None,
) -> StartConditioned:
    """The start-conditioned estimate (``push="equilibrium"``) by one bilevel Gauss–Newton LM loop
    from ``initial`` ``(states, controls, landmarks)``: no seed prediction, no separate first solve.

    The fixed point of :func:`solve_start_conditioned` is the stationary point of
    ``prior(x_0) + meas(x_0, z*(x_0))``, ``z*(x_0)`` the estimation game's equilibrium from the
    starts ``x_0`` (its stationarity condition is the one :func:`equilibrium_push` makes the start
    priors' moved means satisfy). Each iteration linearises the drivers' terms, the measurements and
    the start priors once and eliminates every variable but the uncertain starts from the damped
    system in one partial elimination (the starts ordered last). That Bayes net gives the inner step
    ``δz(δx_0) = δz_0 + Z δx_0`` (``Z`` the equilibrium's sensitivity to the starts) and, by one
    transposed back-substitution, the exact gradient of the linearised outer objective (the start
    priors plus the measurements along ``δz(δx_0)``); its Gauss–Newton Hessian needs ``Z`` itself,
    one sparse triangular solve with every start component as a right-hand side
    (:func:`start_sensitivity`), computed at the first iteration and again only after a step that
    contracted the start move by less than :data:`REFRESH_RATIO` (it sets the rate). The starts'
    step solves that small damped system (9 by 9 for three uncertain starts, 45 by 45 for fifteen);
    the push ``g`` is the one whose moved-prior game has this step as its damped LM step, so every
    accepted step decreases that game's potential, as in :func:`interleaved_fixed_point`. A step
    the model under-predicts is extended as ``lm_options.extend_rule`` says, ``"auto"`` resolved as
    :func:`~gtpslam_env.solver.lm.levenberg_marquardt` resolves it (the line search on a problem with
    a compressed pair term, the close-range games; doubling on every other, the default world).

    Stops (``stop`` of the result) when the last step moved no start more than ``tol`` prior σ and
    either the LM has converged or that whole step was below :data:`NEWTON_STEP_TOL` with the start
    moves contracting by :data:`NEWTON_STOP_CONTRACTION` (``"tolerance"``); when the start steps stall near ``tol``
    (:func:`start_steps_stalled`: ``"stalled"``, not converged); at ``lm_options.max_iterations``
    (``"iterations"``); or when no step decreases the cost (``"no-descent"``).
    The iteration converges to the fixed point itself (measured: the start moves fall by one to two
    orders of magnitude a step), so where it stops does not depend on the path, unlike the
    Anderson-mixed pushes, which stop within ``tol`` of a step, not of the fixed point.
    ``phase_times`` holds ``"fixed_point"`` only (the whole loop).
    """
    start = time.perf_counter()
    opts = lm_options or LMOptions()
    free = [i for i in range(game.n_players) if not game.fixed_initial(i)]
    if not free:  # every start known: nothing to condition
        sol = solver(game, initial)
        return StartConditioned(
            sol, game, np.zeros((game.n_players, 3)), 1, (0.0,), True, sol.iterations, 0.0, stop="not-fitted"
        )
    scale = np.where(game.initial_std[free] > 0, game.initial_std[free], 1.0)
    states, controls, lms = initial_arrays(game, initial, initial[2] if len(initial) == 3 else None)
    drivers, measured = solver.parts(game, states, controls, lms)
    problem = solver.problem(game, states, controls, lms)
    if opts.extend_rule == "auto":  # as levenberg_marquardt resolves it: the line search on close-range games
        opts = replace(opts, extend_rule=extend_rule_for(problem))
    starts = [state_key(i, 0) for i in free]
    n_x = 3 * len(starts)
    z_order, x_order = _start_last_orderings(drivers, measured, starts)
    values = problem.initial_values()
    state = LMState(values, problem.arrays(values), 0.0)
    initial_potential = solver.cost_of(game)(*state.arrays)
    priors = start_prior_graph(game)
    columns: _Columns | None = None
    z_entries: np.ndarray | None = None
    zero = _given(starts, np.zeros(n_x))
    outer_hessian: np.ndarray | None = None
    moves: list[float] = []
    shifted = game
    iterations = 0
    stop = "iterations"
    while iterations < opts.max_iterations and not state.gave_up:
        lin_d, lin_m = _linearize_parts(problem, drivers, measured, state)
        lin_s = priors.linearize(state.values)
        iterations += 1
        if columns is None:
            columns = _Columns(problem.layout, lin_m.keys())
            x_rows = columns.rows(starts)
        a_s, b_s = lin_s.jacobian(x_order)
        h_s, eta_s = a_s.T @ a_s, a_s.T @ b_s.ravel()
        base = gtsam.GaussianFactorGraph()
        base.push_back(lin_d)
        base.push_back(lin_m)
        gradient = base.gradientAtZero().vector()  # −Aᵀb of the drivers and the measurements
        gradient[x_rows] -= eta_s
        refresh = outer_hessian is None or (len(moves) >= 2 and moves[-1] > REFRESH_RATIO * moves[-2])
        a_m = sparse_jacobian(lin_m, len(columns.sub_index))[0] if refresh else None
        x_in = state.arrays[0][free, 0] / scale
        arrays_in = state.arrays
        raise_by = 1
        step_taken = False
        while True:
            damped, lam = damped_system(state, base, problem.layout, opts)
            if damped is None:
                break
            try:
                bayes, rest = damped.eliminatePartialSequential(z_order)
            except RuntimeError:  # indeterminant linear system: damp harder
                state.exponent += raise_by
                raise_by += 1
                continue
            d0 = bayes.optimize(zero)  # the inner step with the starts held
            # the outer gradient at δx_0 = 0: −A_sᵀb_s + Wᵀ J_mᵀ(J_m δ_0 − b_m), W = [I; Z], by one transposed
            # back-substitution (it adds −R_zxᵀ R_zz⁻ᵀ v_z = Zᵀ v_z to the starts' entries)
            v = d0.scale(0.0)
            v.update(lin_m.gradient(d0))
            adjoint = bayes.backSubstituteTranspose(v)
            outer_gradient = np.concatenate([adjoint.at(key) for key in starts]) - eta_s
            if refresh:
                if z_entries is None:  # the elimination tree's order: the same graph structure every iteration
                    z_entries = columns.frontal_entries(problem.layout, bayes)
                sens = start_sensitivity(bayes, columns.size, z_entries, x_rows)
                k_m = a_m @ sens[columns.sub_index]
                # einsum, not BLAS: OpenBLAS's threads turn this (2,500 by 45 at N = 16) 0.3 ms product into 50 ms
                # of spinning when the cores are busy (measured, load 7 on 2 cores); einsum's loop takes 3 ms
                outer_hessian = np.einsum("ki,kj->ij", k_m, k_m)
            dx = np.linalg.solve(h_s + outer_hessian + lam * np.eye(n_x), -outer_gradient)
            delta = bayes.optimize(_given(starts, dx))  # exact for the damped system, every variable
            a_r, b_r = rest.jacobian(x_order)
            # the push whose game's damped system has this step: the starts' rows of that system
            g_hat = a_r.T @ (a_r @ dx - b_r.ravel()) + h_s @ dx - eta_s
            g_new = np.zeros((game.n_players, 3))
            rotations = _rotation_blocks(state.arrays[0], free)
            g_new[free] = 2.0 * np.einsum("pij,pj->pi", rotations, g_hat.reshape(-1, 3))
            shifted_new = shifted_start_priors(game, g_new)
            cost = solver.cost_of(shifted_new)
            state.cost = cost(*state.arrays)
            step_gradient = gradient.copy()
            step_gradient[x_rows] -= g_hat
            if try_step(state, delta, step_gradient, lam, cost, problem.arrays, opts):
                shifted, step_taken = shifted_new, True
                break
            state.exponent += raise_by
            raise_by += 1
        if not step_taken:
            stop = "no-descent"
            break
        moves.append(float(np.abs(state.arrays[0][free, 0] / scale - x_in).max()))
        small_step = (
            len(moves) >= 2
            and moves[-1] <= NEWTON_STOP_CONTRACTION * moves[-2]
            and _largest_change(arrays_in, state.arrays) < NEWTON_STEP_TOL
        )
        if (state.converged or small_step) and moves[-1] < tol:
            stop = "tolerance"
            break
        if start_steps_stalled(moves, tol):
            stop = "stalled"
            break
    converged = stop == "tolerance"
    state.converged = state.converged or converged  # the small-step stop converges the joint iterate too
    sol = _joint_solution(state, shifted, solver, initial_potential, iterations, time.perf_counter() - start)
    phases = {"fixed_point": time.perf_counter() - start}
    return _conditioned(game, shifted, sol, moves, converged, iterations, start, phases, stop)


def _largest_change(before: tuple, after: tuple) -> float:
    """The largest change of any entry between two ``(states, controls, landmarks)`` [m, rad, rad/s],
    headings wrapped."""
    d_states = np.asarray(after[0], dtype=float) - np.asarray(before[0], dtype=float)
    d_states[..., 2] = wrap_angle(d_states[..., 2])
    changes = [np.abs(d_states), np.abs(np.asarray(after[1], dtype=float) - np.asarray(before[1], dtype=float))]
    if before[2] is not None and after[2] is not None:
        changes.append(np.abs(np.asarray(after[2], dtype=float) - np.asarray(before[2], dtype=float)))
    return float(max(np.max(c, initial=0.0) for c in changes))


def _start_last_orderings(
    drivers: LeastSquaresProblem, measured: LeastSquaresProblem, starts: list[int]
) -> tuple[gtsam.Ordering, gtsam.Ordering]:
    """COLAMD of the joint graph with ``starts`` last: the ordering of every other variable (what the
    partial elimination eliminates) and that of ``starts``."""
    joint = gtsam.NonlinearFactorGraph()
    joint.push_back(drivers.graph)
    joint.push_back(measured.graph)
    constrained = gtsam.Ordering.ColamdConstrainedLastNonlinearFactorGraph(joint, starts)
    z_order, x_order = gtsam.Ordering(), gtsam.Ordering()
    for j in range(constrained.size() - len(starts)):
        z_order.push_back(constrained.at(j))
    for key in starts:
        x_order.push_back(key)
    return z_order, x_order
