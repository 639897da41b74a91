"""The plan-deviation estimation model: the game acts on the drivers' plans, the process
noise is a deviation from them.

The drivers optimise *plans*: noise-free trajectories ``(x^p, u^p)`` tied by the dynamics
(:mod:`gtpslam_env.dynamics`), on which the lane, heading, effort and 1/d interaction terms
of :mod:`gtpslam_env.game` are charged (the 1/d terms between plans). The plans are an
open-loop Nash equilibrium of the told game from the plans' starts, found by the solver's
joint potential LM and certified by IBR (:mod:`gtpslam_env.solver.ibr`). What the world
then does with a plan depends on how the drivers drive it (the *driver model*,
:data:`DRIVER_MODELS`):

- ``"open-loop"``: the plan is replayed; the actual trajectory accumulates the process
  noise, ``x_{k+1} = f(x_k, u^p_k) + w_k``, from the plan's start (the plan is solved from
  the actual start);
- ``"feedback"``: the driver plays its feedback Nash strategy around the plan,
  ``u_k = u^p_k − P_k (x_k − x^p_k)`` (full-state feedback, the gains of the told game's LQ
  approximation along the plan, :func:`gtpslam_env.solver.lq.feedback_nash_gains`), and
  ``x_{k+1} = f(x_k, u_k) + w_k``; the plan starts at the nominal starts (the world's
  feedback drivers plan from them). As the world's drivers do (:mod:`agents.feedback`), the
  law is clipped to ``±max_yaw_rate`` and re-linearised at a step where a pair comes closer
  than the trigger: the model plays the drivers' own law (``Plan.law``, a
  :class:`agents.feedback.FeedbackNash` on the plans), with the trigger's probability taken
  from the estimate (:func:`trigger_probability`) and the tie of an uncertain step the
  two-point mixture of both laws matched in its first two moments (:func:`feedback_flags`).

This module holds the factors of the *deviation* part: a least-squares problem over the
actual states, the applied controls ``u_k`` and the landmarks, with the plan as constants:

================ ======================================== =====================================
term             residual                                 factor
================ ======================================== =====================================
process noise    (f(x_k, u_k) − x_{k+1}) / σ_w            :class:`~gtpslam_env.solver.factors.DynamicsTerm`
                                                          of the game with ``sigma_dynamics = σ_w``
applied control  (u_k − u^p_k) / σ_tie (open loop)        ``PriorFactorVector``
                 (u_k − π_k(x_k)) / σ_k (feedback)        :class:`FeedbackControlTerm`
start prior      (x_0 − x̄_0) / σ_0                        the game's prior (uncertain starts)
measurements     the estimation game's                    :func:`~gtpslam_env.solver.factors.build_problem`
================ ======================================== =====================================

``σ_tie`` (:data:`TIE_STD`; for feedback drivers ``σ_k`` is it widened at the steps whose
re-linearisation is uncertain) makes the applied control equal the driver model's in all but
name (50× below the yaw rate ``σ_w,θ / dt`` the process noise stands for); the applied
controls are variables so that the actual states keep the solver's layout (and the
odometry returns act on what was applied). The measurements act on the actual states.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from gtpslam_env.game import Game, Measurements
from gtpslam_env.solver.covariance import rotation_to_world
from gtpslam_env.solver.factors import (
    CustomTerm,
    DynamicsTerm,
    LeastSquaresProblem,
    add_initial_prior,
    build_problem,
)
from gtpslam_env.solver.lq import state_deviation
from gtpslam_env.solver.variables import Layout, control_key, pose_array, state_key, to_pose_tangent

DRIVER_MODELS = ("open-loop", "feedback")
TIE_STD = 1e-5  # [rad/s] σ of the applied-control tie (module docstring)


class DriverModelError(ValueError):
    """A driver model the plan-deviation model cannot represent (names it)."""


def check_driver_model(drivers: object) -> str:
    """``drivers`` if it is one of :data:`DRIVER_MODELS`, else :class:`DriverModelError` naming it."""
    if drivers not in DRIVER_MODELS:
        raise DriverModelError(
            f"unknown drivers kind {drivers!r}: the plan-deviation model represents {', '.join(DRIVER_MODELS)}"
        )
    return str(drivers)


def process_std(game: Game, std: np.ndarray | list | tuple) -> np.ndarray:
    """The process-noise σ_w ``(3,)`` of the deviation factors: ``std`` (x [m], y [m], θ [rad]
    per step), each component floored at the game's planning dynamics σ (a zero component
    means the world follows the plan there exactly: the dynamics σ is the model's hard limit).
    :class:`ValueError` unless three finite non-negative numbers."""
    s = np.asarray(std, dtype=float)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s < 0):
        raise ValueError(f"process noise σ must be three finite numbers >= 0 (x, y, θ), got {std!r}")
    return np.maximum(s, np.asarray(game.sigma_dynamics, dtype=float))


@dataclass(frozen=True)
class FeedbackFlags:
    """Where feedback drivers leave their linear law, at some estimate of the actual states
    (:func:`feedback_flags`): ``relinearise`` ``(K,)``, the probability that the drivers
    re-linearised step ``k`` (a pair closer than the trigger); ``clipped`` ``(K, N)`` int, ``±1``
    where player ``i``'s law at step ``k`` is beyond ``±max_yaw_rate`` (the applied control is the
    bound), else 0; ``sigma`` ``(K, N)``: the applied-control tie's σ [rad/s], :data:`TIE_STD`
    widened by the spread of the two laws where the step's flag is uncertain; ``jacobian``
    ``(K, N, N, 3)``: the re-linearised law's world-frame Jacobian ``∂a^i_k/∂x^j_k`` at the
    states the flags were evaluated at (zero where ``relinearise`` is 0; :func:`relinearised_law`).

    ``law_cache``: the re-linearised law's values already computed for these flags (:meth:`law_at`),
    seeded with the ones at the flags' own states; not part of the flags' value."""

    relinearise: np.ndarray
    clipped: np.ndarray
    sigma: np.ndarray
    jacobian: np.ndarray | None = None
    law_cache: dict = field(default_factory=dict, compare=False, repr=False)

    def law_at(self, law, steps: np.ndarray, xs: np.ndarray) -> np.ndarray:
        """:func:`relinearised_law` ``(S, N)`` of ``law`` at steps ``(S,)`` and states ``(S, N, 3)``,
        from :attr:`law_cache` where the same steps and states (bit for bit) were evaluated before.
        The deviation LM evaluates its cost at a step's candidate and then linearises at the same
        point once accepted, and its first cost is at the states the flags were found at: each
        re-linearised window is computed once per point, not two or three times. The last
        :data:`LAW_CACHE_SIZE` points are kept."""
        steps = np.ascontiguousarray(steps, dtype=np.int64)
        xs = np.ascontiguousarray(xs, dtype=float)
        key = (xs.shape, steps.tobytes(), xs.tobytes())
        hit = self.law_cache.get(key)
        if hit is None:
            hit = relinearised_law(law, steps, xs)
            self._remember(key, hit)
        return hit.copy()

    def _remember(self, key: tuple, value: np.ndarray) -> None:
        while len(self.law_cache) >= LAW_CACHE_SIZE:
            self.law_cache.pop(next(iter(self.law_cache)))
        self.law_cache[key] = np.array(value, dtype=float)

    def settled(self, other: FeedbackFlags | None, tol: float) -> bool:
        """Whether ``other`` clips the same controls and re-linearises every step with a
        probability within ``tol`` of this one's."""
        return (
            other is not None
            and np.array_equal(self.clipped, other.clipped)
            and float(np.max(np.abs(self.relinearise - other.relinearise), initial=0.0)) < tol
        )

    @property
    def relinearised_steps(self) -> list[int]:
        """The steps more likely re-linearised than not."""
        return [int(k) for k in np.flatnonzero(self.relinearise > 0.5)]

    @property
    def uncertain_steps(self) -> list[int]:
        """The steps whose tie is widened (the flag's probability strictly between 0 and 1 and
        the two laws apart)."""
        return [int(k) for k in np.flatnonzero(np.any(self.sigma > TIE_STD, axis=1))]

    @property
    def clipped_count(self) -> int:
        return int(np.count_nonzero(self.clipped))


def trigger_probability(law, states: np.ndarray, position_cov: np.ndarray | None = None) -> np.ndarray:
    """``(K,)``: the probability that the feedback law ``law`` (an :class:`agents.feedback.FeedbackNash`)
    re-linearises step ``k`` of the actual states ``(N, ≥K, 3)``, every vehicle driving. The
    trigger is the drivers' own (:meth:`~agents.feedback.FeedbackNash.trigger_gaps`: a pair's
    distance below its threshold); with ``position_cov`` ``(N, ≥K, 2, 2)`` (the estimate's
    world-frame position marginals) each pair's gap is Gaussian with the linearised variance
    ``gᵀ(Σ_a + Σ_b)g`` (``g`` the unit vector between them; the pair's cross-covariance left
    out), the pairs independent; without (or where it is not finite) the trigger is tested on the
    states as they are (0 or 1)."""
    from scipy.special import ndtr

    k_max = law.horizon
    x = np.asarray(states, dtype=float)[:, :k_max].transpose(1, 0, 2)  # (K, N, 3)
    gaps, (a, b) = law.trigger_gaps(np.arange(k_max), x)  # (K, P)
    hard = (gaps < 0.0).astype(float)
    if position_cov is None:
        p_pair = hard
    else:
        cov = np.asarray(position_cov, dtype=float)[:, :k_max].transpose(1, 0, 2, 3)  # (K, N, 2, 2)
        d = x[:, a, :2] - x[:, b, :2]
        g = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
        var = np.einsum("kpi,kpij,kpj->kp", g, cov[:, a] + cov[:, b], g)
        std = np.sqrt(np.maximum(var, 0.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            p_pair = np.where(np.isfinite(std) & (std > 0) & np.isfinite(gaps), ndtr(-gaps / std), hard)
    return 1.0 - np.prod(1.0 - p_pair, axis=1)


def feedback_flags(
    law, states: np.ndarray, position_cov: np.ndarray | None = None, *, jacobian: bool = True
) -> FeedbackFlags:
    """The :class:`FeedbackFlags` of the feedback law ``law`` (an :class:`agents.feedback.FeedbackNash`)
    at the actual states ``(N, ≥K, 3)``: the trigger's probability :func:`trigger_probability`
    ``p_k``; at each step the applied control is the re-linearised law ``a`` with probability
    ``p_k``, else the linear one ``b`` (:meth:`~agents.feedback.FeedbackNash.law_controls`), a
    two-point mixture whose moments are the mean ``b + p (a − b)`` and the variance
    ``p (1 − p) (a − b)²``: the tie is centred on the mean (:class:`FeedbackControlTerm`) with
    ``σ² = TIE_STD² + p (1 − p) (a − b)²``. ``clipped``: where the mean is beyond the clip.
    ``jacobian=False``: without the re-linearised law's Jacobian (``None``; :func:`with_law_jacobian`
    adds it), the flags' other fields the same: a caller that only tests whether the flags settled
    does not pay for the ``3N`` windows per step."""
    k_max = law.horizon
    x = np.asarray(states, dtype=float)[:, :k_max].transpose(1, 0, 2)  # (K, N, 3)
    steps = np.arange(k_max)
    active = np.ones(x.shape[:2], dtype=bool)
    p = trigger_probability(law, states, position_cov)
    linear = law.law_controls(steps, x, active, np.zeros(k_max, dtype=bool))
    mean, sigma = linear.copy(), np.full(linear.shape, TIE_STD)
    some = np.flatnonzero(p > 0.0)
    jac = np.zeros((k_max, x.shape[1], x.shape[1], 3)) if jacobian else None
    if some.size:
        if jacobian:
            relinearised, jac[some] = relinearised_law(law, steps[some], x[some], jacobian=True)
        else:
            relinearised = relinearised_law(law, steps[some], x[some])
        w = p[some, None]
        mean[some] = linear[some] + w * (relinearised - linear[some])
        sigma[some] = np.sqrt(TIE_STD**2 + w * (1.0 - w) * (relinearised - linear[some]) ** 2)
    clipped = (np.sign(mean) * (np.abs(mean) > law.max_yaw_rate)).astype(np.int64)
    flags = FeedbackFlags(p, clipped, sigma, jac)
    if some.size:
        at = np.ascontiguousarray(steps[some], dtype=np.int64)
        xs = np.ascontiguousarray(x[some], dtype=float)
        flags._remember((xs.shape, at.tobytes(), xs.tobytes()), relinearised)
    return flags


def with_law_jacobian(law, flags: FeedbackFlags, states: np.ndarray) -> FeedbackFlags:
    """``flags`` (of :func:`feedback_flags` with ``jacobian=False`` at ``states``) with the
    re-linearised law's Jacobian at ``states``: the same as ``feedback_flags(..., jacobian=True)``
    (sharing ``flags``' law cache)."""
    k_max = law.horizon
    x = np.asarray(states, dtype=float)[:, :k_max].transpose(1, 0, 2)  # (K, N, 3)
    jac = np.zeros((k_max, x.shape[1], x.shape[1], 3))
    some = np.flatnonzero(flags.relinearise > 0.0)
    if some.size:
        _, jac[some] = relinearised_law(law, some, x[some], jacobian=True)
    return replace(flags, jacobian=jac)


def relinearised_law(law, steps: np.ndarray, xs: np.ndarray, *, jacobian: bool = False, differences: str | None = None):
    """The feedback law ``law``'s re-linearised control ``(S, N)`` (before the clip) at steps ``(S,)``
    and states ``(S, N, 3)``, every vehicle driving, in one batched call; with ``jacobian`` also its
    world-frame Jacobian ``(S, N, N, 3)`` (``∂a^i/∂x^j``) by finite differences: ``differences``
    (default :data:`LAW_DIFFERENCES`) ``"forward"``, steps of :data:`LAW_FORWARD_STEP` (``3N`` more
    worlds per step), or ``"central"``, steps of :data:`LAW_DIFFERENCE_STEP` (``6N`` more)."""
    differences = LAW_DIFFERENCES if differences is None else differences
    if differences not in ("forward", "central"):
        raise ValueError(f"differences must be 'forward' or 'central', got {differences!r}")
    steps = np.asarray(steps, dtype=np.int64)
    xs = np.asarray(xs, dtype=float)
    n = xs.shape[1]
    h = LAW_FORWARD_STEP if differences == "forward" else LAW_DIFFERENCE_STEP
    moves = np.zeros((1, 3 * n))
    if jacobian:
        ahead = [h * np.eye(3 * n)] + ([-h * np.eye(3 * n)] if differences == "central" else [])
        moves = np.concatenate([moves, *ahead])  # (1+3N or 1+6N, 3N)
    worlds = xs[:, None] + moves.reshape(1, -1, n, 3)  # (S, 1 or 1+6N, N, 3)
    count = worlds.shape[1]
    u = law.law_controls(
        np.repeat(steps, count),
        worlds.reshape(-1, n, 3),
        np.ones((steps.size * count, n), dtype=bool),
        np.ones(steps.size * count, dtype=bool),
    ).reshape(steps.size, count, n)
    if not jacobian:
        return u[:, 0]
    if differences == "central":
        d = (u[:, 1 : 1 + 3 * n] - u[:, 1 + 3 * n :]) / (2 * h)  # (S, 3N, N)
    else:
        d = (u[:, 1:] - u[:, :1]) / h
    return u[:, 0], d.transpose(0, 2, 1).reshape(steps.size, n, n, 3)


@dataclass(frozen=True)
class Plan:
    """The drivers' plans the deviation is taken from: states ``(N, K+1, 3)`` and controls
    ``(N, K)`` (noise-free, tied by the dynamics); for feedback drivers the gains ``P``
    ``(K, N, 3N)`` (``None``: open loop); for open-loop drivers whose plans start at
    uncertain actual starts, the plan controls' response to those starts (``response``
    ``(S, 3, N, K)``: ``∂u^p / ∂x_0`` of start player ``starts[s]``'s world-frame start
    component, :func:`plan_start_response`; ``None``: the plan held). For feedback drivers
    played as the world plays them, ``law`` (the :class:`agents.feedback.FeedbackNash` of the
    plan and gains: its clip and re-linearisation) and ``flags`` (:class:`FeedbackFlags`, where
    the law leaves the linear one; both ``None``: the linear law everywhere)."""

    states: np.ndarray
    controls: np.ndarray
    gains: np.ndarray | None = None
    response: np.ndarray | None = None
    starts: tuple[int, ...] = ()
    law: object | None = None
    flags: FeedbackFlags | None = None


RESPONSE_STD = 1e-6  # [m, rad] σ of the unary factors that set a start's perturbation in the sensitivity solves


@dataclass(frozen=True)
class StartResponse:
    """The equilibrium plan's linear response to its starts (:func:`plan_start_response`):
    ``controls`` ``(S, 3, N, K)`` = ``∂u^p/∂x_0`` and ``states`` ``(S, 3, N, K+1, 3)`` =
    ``∂x^p/∂x_0`` (world frame) per unit move of start player ``s``'s world-frame start
    component (x [m], y [m], θ [rad])."""

    controls: np.ndarray
    states: np.ndarray


def plan_start_response(
    game: Game,
    states: np.ndarray,
    controls: np.ndarray,
    players: tuple[int, ...],
    directions: np.ndarray | None = None,
) -> StartResponse:
    """How the equilibrium plan moves per unit move of player ``players[s]``'s start (world
    frame), the other starts held: a :class:`StartResponse`.

    ``directions`` ``(S, D, 3)``: the world-frame start moves of each player to respond to
    (column ``d`` of the result is the response to ``directions[s, d]``; default the three
    world components, ``D = 3``). The response is linear in the move, so any direction is the
    same combination of the world columns (to rounding); asking for fewer saves their solves.

    The implicit-function derivative ``−H_zz⁻¹ H_zs`` of the drivers' game potential at the plan
    (Gauss–Newton Hessian of the drivers' terms of :func:`~gtpslam_env.solver.factors.build_problem`,
    linearised there with every start a variable): one sparse solve per direction with the
    starts set by stiff unary factors (σ :data:`RESPONSE_STD`), minus the solve with none moved.
    ``states``/``controls`` must be an equilibrium of ``game`` from their starts."""
    states = np.asarray(states, dtype=float)
    controls = np.asarray(controls, dtype=float)
    n, k_max = controls.shape
    free = replace(game, initial_states=states[:, 0], initial_std=np.ones_like(game.initial_std))
    drivers = build_problem(free, None, states, controls, None, None, start_priors=False)
    values = drivers.layout.to_values(states, controls, None)
    drivers.prime(states, controls, None)
    try:
        linear = drivers.graph.linearize(values)
    finally:
        drivers.unprime()
    stiff = np.eye(3) / RESPONSE_STD
    ordering = drivers.graph.orderingCOLAMD()
    to_world = rotation_to_world(states[..., 2])  # (N, K+1, 3, 3): Pose2 tangent -> world (x, y, θ)

    def solve(player: int | None, world: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        graph = gtsam.GaussianFactorGraph()
        graph.push_back(linear)
        for j in range(n):
            target = np.zeros(3)
            if j == player:  # the world-frame move in the Pose2 (body-frame) tangent
                target = to_world[j, 0].T @ world
            graph.add(state_key(j, 0), stiff, target / RESPONSE_STD)
        delta = graph.optimize(ordering)
        du = np.array([[delta.at(control_key(i, k))[0] for k in range(k_max)] for i in range(n)])
        body = np.array([[delta.at(state_key(i, k)) for k in range(k_max + 1)] for i in range(n)])
        dx = np.einsum("nkij,nkj->nki", to_world, body)
        return du, dx

    if directions is None:
        directions = np.broadcast_to(np.eye(3), (len(players), 3, 3))
    directions = np.asarray(directions, dtype=float)
    base_u, base_x = solve(None, None)
    d_count = directions.shape[1]
    out_u = np.empty((len(players), d_count, n, k_max))
    out_x = np.empty((len(players), d_count, n, k_max + 1, 3))
    for m, j in enumerate(players):
        for d in range(d_count):
            du, dx = solve(j, directions[m, d])
            out_u[m, d], out_x[m, d] = du - base_u, dx - base_x
    return StartResponse(out_u, out_x)


def road_basis(heading: float) -> np.ndarray:
    """The ``(3, 3)`` world-frame directions (rows) of a start move along the road (the start's
    heading), across it and in heading, at a start of heading ``heading`` [rad]."""
    c, s = np.cos(heading), np.sin(heading)
    return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


SECANT_COLUMNS = ("along", "all")  # secant_start_response's ``columns``


def secant_start_response(
    game: Game,
    states: np.ndarray,
    controls: np.ndarray,
    players: tuple[int, ...],
    steps: np.ndarray,
    solve,
    previous: StartResponse | None = None,
    columns: str = "along",
) -> StartResponse:
    """The equilibrium plan's response to its starts, in world-frame columns: with
    ``columns="along"`` along the road by secants, across it and in heading by the Gauss–Newton
    response :func:`plan_start_response`; with ``columns="all"`` every world column by a secant
    (three solves per start, the start fit's safeguard, ``estimators.plan_deviation``).

    Per start player ``players[s]`` the along-road column is ``(plan(x_0 + h a) − plan(x_0)) / h``
    with ``a`` the start's heading direction (:func:`road_basis`), ``h`` the length of
    ``steps[s]`` (world-frame x, y, θ steps) along ``a``; with ``columns="all"`` world column
    ``c`` is ``(plan(x_0 + h_c e_c) − plan(x_0)) / h_c`` with ``h_c = steps[s, c]``. Each
    equilibrium is re-solved by ``solve(held_game, warm)`` (a
    :class:`~gtpslam_env.solver.GameSolution`); ``warm`` is the plan moved by the secant's step
    times ``previous``'s response (the last pass's, nearer than the Gauss–Newton one), else the
    Gauss–Newton response's. With ``previous`` and ``columns="along"`` the Gauss–Newton response
    is solved for the across-road and heading directions alone (the along-road one would only
    warm-start the secant); with ``columns="all"`` and ``previous`` no Gauss–Newton solve is made.
    ``states``/``controls``: the equilibrium of ``game`` from their starts, converged as tightly
    as ``solve`` converges (the secants difference against them, no base re-solve).

    Why this split: the Gauss–Newton response leaves out the 1/d terms' second-order part, and
    an along-road start move acts on the others' plans through those terms alone. With the
    drivers' stiff planning dynamics that part dominates: the along-road response is 3–4× the
    Gauss–Newton one on the default and sparse worlds' episodes, while the across-road and
    heading ones agree within 6 % (and are 4–20× larger per prior σ); measured by
    ``examples/diagnostics/plan_deviation.py --secants``. One secant solve per uncertain start,
    not three."""
    if columns not in SECANT_COLUMNS:
        raise ValueError(f"columns must be one of {', '.join(SECANT_COLUMNS)}, got {columns!r}")
    states = np.asarray(states, dtype=float)
    controls = np.asarray(controls, dtype=float)
    steps = np.asarray(steps, dtype=float)
    from gtpslam_env.solver.starts import held_starts

    n, k_max = controls.shape
    x0 = states[:, 0].copy()
    bases = np.array([road_basis(x0[j, 2]) for j in players]).reshape(len(players), 3, 3)

    def secant(j: int, move: np.ndarray, guide_u: np.ndarray, guide_x: np.ndarray, h: float):
        moved = x0.copy()
        moved[j] += move
        sol = solve(held_starts(game, moved), (states + h * guide_x, controls + h * guide_u))
        return (sol.controls - controls) / h, state_deviation(sol.states, states) / h

    if columns == "all":
        guide = previous if previous is not None else plan_start_response(game, states, controls, players)
        out_u = np.empty((len(players), 3, n, k_max))
        out_x = np.empty((len(players), 3, n, k_max + 1, 3))
        for m, j in enumerate(players):
            for c in range(3):
                h = float(steps[m, c])
                out_u[m, c], out_x[m, c] = secant(j, h * np.eye(3)[c], guide.controls[m, c], guide.states[m, c], h)
        return StartResponse(out_u, out_x)

    if previous is not None:  # across the road and in heading only: the along-road solve would only warm-start
        tangent = plan_start_response(game, states, controls, players, bases[:, 1:])
        across_u, across_x = tangent.controls[:, 0], tangent.states[:, 0]
        heading_u, heading_x = tangent.controls[:, 1], tangent.states[:, 1]
        guide = previous
    else:
        tangent = plan_start_response(game, states, controls, players)
        across_u = np.einsum("mc,mc...->m...", bases[:, 1], tangent.controls)
        across_x = np.einsum("mc,mc...->m...", bases[:, 1], tangent.states)
        heading_u, heading_x = tangent.controls[:, 2], tangent.states[:, 2]
        guide = tangent
    out_u = np.empty((len(players), 3, n, k_max))
    out_x = np.empty((len(players), 3, n, k_max + 1, 3))
    for m, j in enumerate(players):
        along = bases[m, 0]
        h = float(np.linalg.norm(along * steps[m]))
        du_along, dx_along = secant(
            j,
            h * along,
            np.einsum("c,c...->...", along, guide.controls[m]),
            np.einsum("c,c...->...", along, guide.states[m]),
            h,
        )
        # world column c = Σ_d basis[d, c] · (column in direction d)
        for c in range(2):
            out_u[m, c] = bases[m, 0, c] * du_along + bases[m, 1, c] * across_u[m]
            out_x[m, c] = bases[m, 0, c] * dx_along + bases[m, 1, c] * across_x[m]
        out_u[m, 2], out_x[m, 2] = heading_u[m], heading_x[m]
    return StartResponse(out_u, out_x)


class PlanResponseControlTerm(CustomTerm):
    """The applied control of open-loop drivers whose plans start at uncertain actual starts:
    ``(u_k^i − u^{p,i}_k − Σ_s ∂u^{p,i}_k/∂x_0^s · (x_0^s − x̄_0^s)) / σ``, the plan's controls
    linearised in the starts about the plan's own (``x̄_0``; deviation heading wrapped).

    One 1-row factor per player ``i`` and step ``k`` on ``u_k^i`` and the actual starts of
    ``plan.starts`` (variables of the layout)."""

    def __init__(self, plan: Plan, layout: Layout, sigma: float) -> None:
        super().__init__()
        if plan.response is None:
            raise ValueError("PlanResponseControlTerm needs the plan's start response")
        self.sigma = float(sigma)
        self.plan_controls = np.asarray(plan.controls, dtype=float)
        self.plan_starts = np.asarray(plan.states, dtype=float)[list(plan.starts), 0]  # (S, 3)
        self.response = np.asarray(plan.response, dtype=float)  # (S, 3, N, K)
        self.starts = tuple(int(j) for j in plan.starts)
        n, k_max = self.plan_controls.shape
        self.n, self.k_max = n, k_max
        for i in range(n):
            for k in range(k_max):
                keys = [control_key(i, k)] + [state_key(j, 0) for j in self.starts]
                self._add(keys, ("u",) + self.starts, i * k_max + k, 1)

    def _arrays_inputs(self, states, controls, landmarks):
        x0 = np.asarray(states, dtype=float)[list(self.starts), 0]
        return x0, np.asarray(controls, dtype=float).reshape(-1), np.arange(self.n * self.k_max)

    def _values_inputs(self, m, values):
        x0 = np.array([pose_array(values.atPose2(state_key(j, 0))) for j in self.starts]).reshape(-1, 3)
        i, k = divmod(m, self.k_max)
        return x0, values.atVector(control_key(i, k))[:1], np.array([m])

    def _compute(self, x0, u, rows):
        dev = state_deviation(x0, self.plan_starts)  # (S, 3)
        g = self.response.reshape(len(self.starts), 3, -1)[..., rows]  # (S, 3, M)
        r = (u - self.plan_controls.reshape(-1)[rows] - np.einsum("sc,scm->m", dev, g)) / self.sigma
        jac: dict = {"u": np.full((len(rows), 1, 1), 1.0 / self.sigma)}
        for s, j in enumerate(self.starts):
            world = -(g[s].T / self.sigma)[:, None, :]  # (M, 1, 3)
            jac[j] = to_pose_tangent(world, np.full(len(rows), x0[s, 2]))
        return r[:, None], jac


def _state_or_constant(values: gtsam.Values, player: int, step: int, layout: Layout, base: np.ndarray) -> np.ndarray:
    """Player ``player``'s state at ``step`` from ``values`` if it is a variable of ``layout``, else ``base``'s."""
    if player in layout.players and step >= layout.first_step(player):
        return pose_array(values.atPose2(state_key(player, step)))
    return base[player, step]


LAW_DIFFERENCE_STEP = 1e-4  # [m, rad] the central differences of the re-linearised law's Jacobian
LAW_FORWARD_STEP = 1e-6  # [m, rad] its forward differences
LAW_DIFFERENCES = "forward"  # relinearised_law's scheme for the Jacobian (half the windows of "central")
LAW_CACHE_SIZE = 4  # points whose re-linearised law FeedbackFlags.law_at keeps


class FeedbackControlTerm(CustomTerm):
    """The applied control of feedback drivers: ``(u_k^i − π_k^i(x_k)) / σ``, with ``π`` the
    strategy the feedback drivers of :mod:`agents.feedback` play.

    One 1-row factor per player ``i`` and step ``k`` on ``u_k^i`` and every player's actual
    state ``x_k^j`` that is a variable (a known ``x_0`` is a constant). Where ``plan.flags``
    says the law is linear, ``π_k^i(x_k) = u^{p,i}_k − P_k^i (x_k − x^p_k)`` (``x_k − x^p_k`` is
    :func:`gtpslam_env.solver.lq.state_deviation`, heading wrapped; without ``plan.law`` it is
    this everywhere); at a re-linearised step it is ``plan.law``'s own re-linearised control
    (:meth:`~agents.feedback.FeedbackNash.law_controls`, the window's iLQGames step from
    ``x_k``), exact in ``x_k``, with the Jacobian ``plan.flags.jacobian`` held at the states
    the flags were evaluated at (each re-linearised window costs a batched iLQGames step per
    evaluation, once per point (:meth:`FeedbackFlags.law_at`), its Jacobian ``3N`` of them
    (forward differences, :func:`relinearised_law`): held, a solve's steps are Gauss–Newton steps
    with a slightly stale Jacobian, and the caller's next flag pass refreshes it); where
    the step's flag is uncertain (probability ``p`` strictly between 0 and 1) it is the two
    laws' mixture mean ``(1 − p)·linear + p·re-linearised`` and the row's σ the flags' widened
    one; where the flags say clipped it is the bound ``±max_yaw_rate`` (no dependence on
    ``x_k``). The flags (``p``, σ, clip) are held: the model is smooth within one solve, and
    the caller re-evaluates them at its solution (:func:`feedback_flags`).
    """

    def __init__(self, plan: Plan, layout: Layout, base_states: np.ndarray, sigma: float) -> None:
        super().__init__()
        if plan.gains is None:
            raise ValueError("FeedbackControlTerm needs the plan's feedback gains")
        self.layout, self.sigma = layout, float(sigma)
        self.base = np.array(base_states, dtype=float)
        self.plan_states = np.asarray(plan.states, dtype=float)
        self.plan_controls = np.asarray(plan.controls, dtype=float)
        self.gains = np.asarray(plan.gains, dtype=float)  # (K, N, 3N)
        self.law, self.flags = plan.law, plan.flags if plan.law is not None else None
        n, k_max = self.plan_controls.shape
        self.n, self.k_max = n, k_max
        self._factor_players: list[tuple[int, int, tuple[int, ...]]] = []
        for i in range(n):
            for k in range(k_max):
                varying = tuple(j for j in layout.players if k >= layout.first_step(j))
                keys = [control_key(i, k)] + [state_key(j, k) for j in varying]
                self._factor_players.append((i, k, varying))
                self._add(keys, ("u",) + varying, i * k_max + k, 1)

    def _arrays_inputs(self, states, controls, landmarks):
        x = np.asarray(states, dtype=float)[:, : self.k_max].transpose(1, 0, 2)  # (K, N, 3)
        xs = np.broadcast_to(x[None], (self.n, self.k_max, self.n, 3)).reshape(-1, self.n, 3)
        steps = np.tile(np.arange(self.k_max), self.n)
        players = np.repeat(np.arange(self.n), self.k_max)
        return xs, np.asarray(controls, dtype=float).reshape(-1), players, steps

    def _values_inputs(self, m, values):
        i, k, _ = self._factor_players[m]
        xs = np.array([_state_or_constant(values, j, k, self.layout, self.base) for j in range(self.n)])
        u = values.atVector(control_key(i, k))[:1]
        return xs[None], u, np.array([i]), np.array([k])

    def _compute(self, xs, u, players, steps):
        xp = self.plan_states[:, steps].transpose(1, 0, 2)  # (M, N, 3)
        dev = state_deviation(xs, xp).reshape(len(steps), -1)  # (M, 3N)
        gain = self.gains[steps, players]  # (M, 3N)
        r = (u - self.plan_controls[players, steps] + np.einsum("mc,mc->m", gain, dev)) / self.sigma
        world = (gain / self.sigma).reshape(len(steps), self.n, 1, 3)  # ∂r/∂x_j, world frame
        if self.flags is not None:
            # r = (u − π)/σ_row with π the two laws' mixture mean (feedback_flags), the bound where clipped
            sigma = self.flags.sigma[steps, players]
            r, world = r * (self.sigma / sigma), world * (self.sigma / sigma)[:, None, None, None]
            p = self.flags.relinearise[steps]
            relin = np.flatnonzero(p > 0.0)
            if relin.size:
                at, first = np.unique(steps[relin], return_index=True)  # a step's rows share its states
                law = self.flags.law_at(self.law, at, xs[relin[first]])
                s_of = np.searchsorted(at, steps[relin])
                d_law = self.flags.jacobian[at]  # held at the flags' states (a Gauss-Newton approximation)
                w, sr = p[relin], sigma[relin]
                linear = u[relin] - r[relin] * sr  # the linear law at these rows
                mix = linear + w * (law[s_of, players[relin]] - linear)
                r[relin] = (u[relin] - mix) / sr
                d_mix = -(d_law[s_of, players[relin]] / sr[:, None, None])[:, :, None, :]  # ∂(−a/σ)/∂x
                world[relin] = (1.0 - w)[:, None, None, None] * world[relin] + w[:, None, None, None] * d_mix
            bound = self.flags.clipped[steps, players]
            held = np.flatnonzero(bound)
            if held.size:
                r[held] = (u[held] - bound[held] * self.law.max_yaw_rate) / sigma[held]
                world[held] = 0.0
        jx = to_pose_tangent(world, xs[..., 2])  # (M, N, 1, 3)
        row_sigma = self.sigma if self.flags is None else sigma
        jac: dict = {"u": np.broadcast_to(1.0 / np.asarray(row_sigma, dtype=float), (len(steps),))[:, None, None]}
        for j in self.layout.players:
            jac[j] = jx[:, j]
        return r[:, None], jac


def build_deviation_problem(
    game: Game,
    plan: Plan,
    sigma_w: np.ndarray,
    states: np.ndarray,
    controls: np.ndarray,
    landmarks: np.ndarray | None,
    measurements: Measurements | None,
) -> LeastSquaresProblem:
    """The deviation problem: the actual states, applied controls and landmarks of every
    player given the plans (module docstring). ``game`` carries the start knowledge (its
    uncertain starts' priors act on the actual starts) and the speeds; its drivers' cost
    terms are not part of it. ``states``/``controls``/``landmarks``: the initial guess and
    the constants (known starts). ``cost`` is ``2 · graph.error`` at the arrays."""
    measured = build_problem(
        game, None, states, controls, landmarks, measurements, start_priors=False, driver_terms=False
    )
    layout, base = measured.layout, measured.base
    graph = gtsam.NonlinearFactorGraph()
    graph.push_back(measured.graph)
    terms = list(measured.terms)
    noisy = replace(game, sigma_dynamics=np.asarray(sigma_w, dtype=float))
    for i in range(game.n_players):
        if not game.fixed_initial(i):
            add_initial_prior(graph, i, game)
        dyn = DynamicsTerm(i, noisy, layout, base[0])
        terms.append(dyn)
        for factor in dyn.factors:
            graph.add(factor)
    if plan.response is not None and plan.starts:
        pr = PlanResponseControlTerm(plan, layout, TIE_STD)
        terms.append(pr)
        for factor in pr.factors:
            graph.add(factor)
    elif plan.gains is None:
        tie = gtsam.noiseModel.Isotropic.Sigma(1, TIE_STD)
        for i in range(game.n_players):
            for k in range(game.horizon):
                graph.add(gtsam.PriorFactorVector(control_key(i, k), np.array([plan.controls[i, k]], dtype=float), tie))
    else:
        fb = FeedbackControlTerm(plan, layout, base[0], TIE_STD)
        terms.append(fb)
        for factor in fb.factors:
            graph.add(factor)
    problem = LeastSquaresProblem(graph, layout, terms, base, cost=lambda s, u, lms: 0.0)

    def cost(s, u, lms):
        problem.prime(s, u, lms)
        try:
            return 2.0 * graph.error(layout.to_values(s, u, lms))
        finally:
            problem.unprime()

    problem.cost = cost
    return problem
