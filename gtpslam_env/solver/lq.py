"""The LQ approximation of the highway game along a nominal trajectory, and its feedback Nash gains.

Around a nominal trajectory ``(x̄_k, ū_k)`` (typically the open-loop equilibrium of
:func:`~gtpslam_env.solver.solve_ibr`), in deviation coordinates ``δx_k = x_k − x̄_k``
(all players stacked, ``n = 3N``, headings wrapped) and ``δu_k^i = u_k^i − ū_k^i``:

- dynamics ``δx_{k+1} = A_k δx_k + Σ_i B_k^i δu_k^i`` from :func:`gtpslam_env.dynamics.step_jacobians`
  (block diagonal over the players; the dynamics are a constraint, not a cost);
- player ``i``'s cost ``Σ_k δx_kᵀ Q_k^i δx_k + Σ_k R_k^i (δu_k^i)²`` with the Gauss–Newton
  Hessians ``JᵀJ`` of the whitened residuals of :mod:`gtpslam_env.game` it owns (lane
  tracking, heading, control effort, and the 1/d interaction with every other player), so
  ``Q_k^i`` is positive semi-definite by construction. The Jacobians of the lane, heading
  and effort residuals are taken from :mod:`gtpslam_env.game`'s residual functions by a
  central difference (exact to round-off: they are affine); the interaction's from
  :func:`gtpslam_env.game.interaction_residual_jacobians`. With the compiled kernels
  (:mod:`gtpslam_env.jit`) the same terms are one compiled pass with the unary Jacobians analytic
  (:func:`_lq_stage_loops`; the tests hold it to the NumPy path to 1e-12).

:func:`window_gains_batch` is the re-linearised feedback drivers' window: the LQ approximation and
one affine Riccati step from a terminal value function, fused into one compiled pass when the
kernels are on (each stage approximated and taken at once, nothing of the LQ game stored).

:func:`feedback_nash_gains` runs the coupled Riccati recursion of N-player LQ games
(Başar & Olsder ch. 6; iLQGames, Fridovich-Keil et al., ICRA 2020), homogeneous part only,
so that with no deviation the strategies ``u_k^i = ū_k^i − P_k^i δx_k`` reproduce the nominal:

    (R_k^i + B_k^iᵀ Z_{k+1}^i B_k^i) P_k^i + B_k^iᵀ Z_{k+1}^i Σ_{j≠i} B_k^j P_k^j = B_k^iᵀ Z_{k+1}^i A_k
    Z_k^i = F_kᵀ Z_{k+1}^i F_k + P_k^iᵀ R_k^i P_k^i + Q_k^i,    F_k = A_k − Σ_j B_k^j P_k^j,   Z_K^i = Q_K^i

    from gtpslam_env.solver import solve_ibr, lq_approximation, feedback_nash_gains
    eq = solve_ibr(game)
    gains = feedback_nash_gains(lq_approximation(game, eq.states, eq.controls))
    gains.P[k, i]   # (3N,): player i's gain at step k
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from gtpslam_env import dynamics, jit
from gtpslam_env import game as game_terms
from gtpslam_env.angles import wrap_angle
from gtpslam_env.game import Game, stage_proximity

# A stage's coupled system is regularised when its condition number exceeds this.
MAX_CONDITION = 1e10
FD_STEP = 1e-3  # central-difference step of the (affine) unary residuals' Jacobians
CONTACT_FLOOR = game_terms.CONTACT_FLOOR  # the contact barrier's floor, for the compiled LQ terms


class SingularRiccatiError(ValueError):
    """The coupled Riccati recursion met a system it cannot solve, even regularised."""

    def __init__(self, step: int, message: str) -> None:
        super().__init__(f"feedback Nash gains, step {step}: {message}")
        self.step = step
        self.world = 0  # the failing game's index in a batch (feedback_nash_gains_batch)


@dataclass(frozen=True)
class LQGame:
    """The LQ approximation of an N-player game along a nominal trajectory.

    Player ``i``'s cost is ``Σ_k ½δx_kᵀQ_k^iδx_k + q_k^iᵀδx_k + Σ_k ½R_k^i(δu_k^i)² + r_k^i δu_k^i``
    (up to a constant; half the Gauss–Newton model of ``‖residuals‖²``, which has the same minimisers).
    ``A`` ``(K, n, n)``, ``B`` ``(K, n, N)`` (column ``i`` is ``B_k^i``), ``Q`` ``(N, K+1, n, n)``
    (player ``i``'s state Hessian ``JᵀJ`` at each state), ``R`` ``(N, K)`` (its control Hessian),
    ``q`` ``(N, K+1, n)`` and ``r`` ``(N, K)`` the gradients ``Jᵀ·residual`` (``None``: zero),
    with ``n = 3N``; ``states`` ``(N, K+1, 3)`` and ``controls`` ``(N, K)`` the nominal.

    The speed channel (:func:`speed_channel_lq_batch`): each player has the 4-state ``(x, y, θ, v_{k−1})``
    (``n = 4N``) and the two controls ``(ω_k, a_k)`` (``C = 2N`` columns, ``control_players`` their
    owners), ``B`` ``(K, n, C)``, ``R``, ``r`` ``(C, K)``, ``states`` ``(N, K+1, 4)``, ``controls`` ``(N, K, 2)``.
    """

    A: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    states: np.ndarray
    controls: np.ndarray
    q: np.ndarray | None = None
    r: np.ndarray | None = None
    # the player of each control column (C,) when a player has more than one (the speed channel: player i
    # owns columns 2i (yaw rate) and 2i+1 (acceleration)); None: one control per player, column i is player i's
    control_players: np.ndarray | None = None

    @property
    def n_players(self) -> int:
        return int(self.Q.shape[-4])

    @property
    def n_controls(self) -> int:
        """How many control columns ``C`` (``N`` with one control per player)."""
        return int(self.R.shape[-2])

    @property
    def horizon(self) -> int:
        return int(self.R.shape[-1])


@dataclass(frozen=True)
class FeedbackGains:
    """Feedback Nash gains ``P`` ``(K, N, n)``: ``δu_k^i = −P[k, i] · δx_k − alpha[k, i]``.

    ``Z`` ``(N, K+1, n, n)``: each player's value-function Hessian (``Z[:, K] = Q_K``);
    ``alpha`` ``(K, N)`` and ``zeta`` ``(N, K+1, n)`` the affine terms (zero for the homogeneous recursion).
    ``regularised``: the steps whose coupled system got ``μ`` added to its diagonal
    (condition number above ``MAX_CONDITION``), with the ``μ`` used in ``mu``;
    ``max_condition``: the largest condition number met (before regularisation).
    """

    P: np.ndarray
    Z: np.ndarray
    alpha: np.ndarray
    zeta: np.ndarray
    regularised: tuple[int, ...]
    mu: tuple[float, ...]
    max_condition: float
    wall_time: float  # [s]

    def deviation_controls(self, step: int, deviation: np.ndarray) -> np.ndarray:
        """Every player's control deviation ``δu_k = −P_k δx_k`` ``(N,)`` for ``δx_k`` ``(N, 3)``."""
        return -(self.P[step] @ np.asarray(deviation, dtype=float).reshape(-1)) - self.alpha[step]


def state_deviation(states: np.ndarray, nominal: np.ndarray) -> np.ndarray:
    """``x − x̄`` with the heading difference wrapped to ``[−π, π)``: ``(..., 3)``."""
    d = np.asarray(states, dtype=float) - nominal
    d[..., 2] = wrap_angle(d[..., 2])
    return d


def _unary_jacobian(residual, x: np.ndarray) -> np.ndarray:
    """``∂r/∂x`` ``(..., d, c)`` of ``residual(x)`` ``(..., d)`` by central differences on ``x`` ``(..., c)``."""
    cols = []
    for c in range(x.shape[-1]):
        xp, xm = x.copy(), x.copy()
        xp[..., c] += FD_STEP
        xm[..., c] -= FD_STEP
        cols.append((residual(xp) - residual(xm)) / (2.0 * FD_STEP))
    return np.stack(cols, axis=-1)


def lq_approximation(game: Game, states: np.ndarray, controls: np.ndarray) -> LQGame:
    """The LQ approximation of ``game``'s driving objectives along ``(states, controls)``.

    ``states`` ``(N, K+1, 3)``, ``controls`` ``(N, K)`` (usually an open-loop equilibrium
    of ``game``). Measurement terms and the initial prior are not part of it: the drivers'
    initial states are known, and the strategies act on true states.
    """
    states = np.asarray(states, dtype=float)
    controls = np.asarray(controls, dtype=float)
    n_players, k_max = game.n_players, game.horizon
    if game.speed_channel:
        if states.shape != (n_players, k_max + 1, 3) or controls.shape != (n_players, k_max, 2):
            raise ValueError(
                f"nominal states {states.shape} / controls {controls.shape}: expected "
                f"{(n_players, k_max + 1, 3)} / {(n_players, k_max, 2)} (the speed channel's (ω_k, v_k))"
            )
        x4, u2 = speed_channel_nominal(states, controls, game.initial_speed, game.dt)
        lq = speed_channel_lq_batch(x4[None], u2[None], **_speed_channel_terms(game, 1))
        return LQGame(**{f: v if v is None or f == "control_players" else v[0] for f, v in vars(lq).items()})
    if states.shape != (n_players, k_max + 1, 3) or controls.shape != (n_players, k_max):
        raise ValueError(
            f"nominal states {states.shape} / controls {controls.shape}: expected "
            f"{(n_players, k_max + 1, 3)} / {(n_players, k_max)}"
        )
    lq = lq_approximation_batch(
        states[None],
        controls[None],
        np.asarray(game.lane_targets, dtype=float)[None],
        np.asarray(game.sigma_lane, dtype=float)[None],
        np.asarray(game.sigma_heading, dtype=float)[None],
        np.asarray(game.sigma_control, dtype=float)[None],
        game.speed,
        game.dt,
        game.sigma_interaction if game.interactions else None,
        road=game_terms.road_tuple(game, game.road_low[None], game.road_high[None]) if game.road else None,
        proximity=stage_proximity(game),
        frames=None if game.road_frames is None else game.road_frames[None],
        control_ref=None if game.control_ref is None else game.control_ref[None],
    )
    return LQGame(**{f: None if v is None else v[0] for f, v in vars(lq).items()})


def _nominal_arrays(
    states: np.ndarray, controls: np.ndarray, speed: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The nominal trajectory of :func:`lq_approximation_batch` and :func:`window_gains_batch` as float arrays
    (non-finite entries are an error) and ``speed`` broadcast over the steps: per player ``(N,)`` / ``(M, N)`` gets
    a steps axis; ``(M, N, K)`` (the speed channel: each step's own speed) stays."""
    states = np.asarray(states, dtype=float)
    controls = np.asarray(controls, dtype=float)
    if not (np.all(np.isfinite(states)) and np.all(np.isfinite(controls))):
        raise ValueError("the nominal trajectory has non-finite entries")
    speed = np.asarray(speed, dtype=float)
    return states, controls, speed[..., None] if 0 < speed.ndim < 3 else speed


def lq_approximation_batch(
    states: np.ndarray,
    controls: np.ndarray,
    lane_targets: np.ndarray,
    sigma_lane: np.ndarray,
    sigma_heading: np.ndarray,
    sigma_control: np.ndarray,
    speed: float | np.ndarray,
    dt: float,
    sigma_interaction: float | None,
    *,
    road: tuple | None = None,
    proximity: tuple[float, float, float] | None = None,
    frames: np.ndarray | None = None,
    control_ref: np.ndarray | None = None,
) -> LQGame:
    """:func:`lq_approximation` of ``M`` games at once: states ``(M, N, K+1, 3)``, controls
    ``(M, N, K)``, lane targets ``(M, N, K+1)``, the σ's ``(M, N)``, ``speed`` one for all or per
    player ``(N,)`` / ``(M, N)``; ``sigma_interaction`` ``None``: no interaction terms. ``road``:
    the road tuple ``(low, high, σ_road[, w, inset, σ_rb, δ])`` (:func:`~gtpslam_env.game.road_tuple`) with
    ``low``/``high`` ``(M, N, K+1)`` (``None``: off); ``proximity``:
    ``(length, width, σ_p)`` (``None``: off; only with the interaction terms). ``frames``
    ``(M, N, K+1, 3)`` and ``control_ref`` ``(M, N, K)``: a curved road's frames (:mod:`gtpslam_env.road`;
    ``None``: the straight road). Every field of the returned :class:`LQGame` has a leading ``M`` axis.
    With the compiled kernels (:mod:`gtpslam_env.jit`) the whole approximation is one compiled pass,
    :func:`_lq_terms_loops` (analytic Jacobians of the unary terms where the NumPy path below takes central
    differences: the same numbers to round-off)."""
    states, controls, speed = _nominal_arrays(states, controls, speed)
    m, n_players, k1 = states.shape[:3]
    k_max = k1 - 1
    n = 3 * n_players
    if _lq_terms_kernel is not None:
        return _compiled_lq(
            states,
            controls,
            lane_targets,
            (sigma_lane, sigma_heading, sigma_control),
            speed,
            dt,
            sigma_interaction,
            road,
            proximity,
            frames,
            control_ref,
        )
    a, b = dynamics.step_jacobians(states[..., :-1, :], controls, speed, dt)  # (M, N, K, 3, 3), (M, N, K, 3, 1)
    # A, B, Q and q are views of step-major buffers: the Riccati recursion reads one contiguous block per step
    A = np.zeros((k_max, m, n, n)).transpose(1, 0, 2, 3)
    B = np.zeros((k_max, m, n, n_players)).transpose(1, 0, 2, 3)
    for i in range(n_players):
        s = slice(3 * i, 3 * i + 3)
        A[:, :, s, s] = a[:, i]
        B[:, :, s, i] = b[:, i, :, :, 0]

    sigma_lane = np.asarray(sigma_lane, dtype=float)[..., None]
    sigma_heading = np.asarray(sigma_heading, dtype=float)[..., None]
    sigma_control = np.asarray(sigma_control, dtype=float)[..., None]
    j_lane = _unary_jacobian(lambda x: game_terms.lane_residual(x, lane_targets, sigma_lane, frames), states)
    j_heading = _unary_jacobian(lambda x: game_terms.heading_residual(x, sigma_heading, frames), states)
    r_lane = game_terms.lane_residual(states, lane_targets, sigma_lane, frames)
    r_heading = game_terms.heading_residual(states, sigma_heading, frames)
    own = np.einsum("...nkdc,...nkde->...nkce", j_lane, j_lane) + np.einsum(
        "...nkdc,...nkde->...nkce", j_heading, j_heading
    )
    own_grad = np.einsum("...nkdc,...nkd->...nkc", j_lane, r_lane) + np.einsum(
        "...nkdc,...nkd->...nkc", j_heading, r_heading
    )
    if road is not None:
        low, high, sigma_road, barrier = game_terms.road_parts(road)
        j_road = game_terms.road_residual_jacobian(states, low, high, sigma_road, frames, barrier)
        r_road = game_terms.road_residual(states, low, high, sigma_road, frames, barrier)
        own = own + np.einsum("...nkdc,...nkde->...nkce", j_road, j_road)
        own_grad = own_grad + np.einsum("...nkdc,...nkd->...nkc", j_road, r_road)
    # each pairwise term as (residual, jacobians) of (states_i, states_j, i, j)
    pair_terms = []
    if sigma_interaction is not None:
        pair_terms.append(
            (
                lambda a, b, i, j: game_terms.interaction_residual(a, b, sigma_interaction),
                lambda a, b, i, j: game_terms.interaction_residual_jacobians(a, b, sigma_interaction),
            )
        )
        if proximity is not None:

            def angle(i, j):  # the proximity ellipse turns with a curved road
                return None if frames is None else game_terms.pair_angle(frames[:, i], frames[:, j])

            pair_terms.append(
                (
                    lambda a, b, i, j: game_terms.close_range_residual(a, b, proximity, angle(i, j)),
                    lambda a, b, i, j: game_terms.close_range_residual_jacobians(a, b, proximity, angle(i, j)),
                )
            )
    blocks = []  # (i, j, ∂r/∂x_i, ∂r/∂x_j, r) of every term and pair; a pair's term is in both players' objectives
    for residual_of, jacobians_of in pair_terms:
        for i in range(n_players):
            for j in range(i + 1, n_players):
                hi, hj = jacobians_of(states[:, i], states[:, j], i, j)
                blocks.append((i, j, hi, hj, residual_of(states[:, i], states[:, j], i, j)))
    if blocks:
        # every player's pairwise rows stacked (the same count for each), zero-padded to the joint state:
        # Jᵀ (M, N, K+1, n, D), so that the Gauss-Newton Hessians of all players are one matrix product
        rows = sum(hi.shape[-2] for i, j, hi, _, _ in blocks if 0 in (i, j))
        jac_t = np.zeros((k_max + 1, m, n_players, n, rows))  # step-major
        res = np.zeros((k_max + 1, m, n_players, rows, 1))
        slot = [0] * n_players
        for i, j, hi, hj, residual in blocks:
            d = hi.shape[-2]
            hi_t, hj_t = hi.transpose(1, 0, 3, 2), hj.transpose(1, 0, 3, 2)  # (K+1, M, 3, d)
            residual_t = residual.transpose(1, 0, 2)
            for player in (i, j):
                cols = slice(slot[player], slot[player] + d)
                jac_t[:, :, player, 3 * i : 3 * i + 3, cols] = hi_t
                jac_t[:, :, player, 3 * j : 3 * j + 3, cols] = hj_t
                res[:, :, player, cols, 0] = residual_t
                slot[player] += d
        Q = (jac_t @ np.ascontiguousarray(np.swapaxes(jac_t, -1, -2))).transpose(1, 2, 0, 3, 4)
        q = (jac_t @ res)[..., 0].transpose(1, 2, 0, 3)
    else:
        Q = np.zeros((k_max + 1, m, n_players, n, n)).transpose(1, 2, 0, 3, 4)
        q = np.zeros((k_max + 1, m, n_players, n)).transpose(1, 2, 0, 3)
    for i in range(n_players):
        s = slice(3 * i, 3 * i + 3)
        Q[:, i, :, s, s] += own[:, i]
        q[:, i, :, s] += own_grad[:, i]
    u = controls[..., None]
    j_control = _unary_jacobian(lambda v: game_terms.control_residual(v[..., 0], sigma_control, control_ref), u)
    j_control = j_control.reshape(m, n_players, k_max)  # from (M, N, K, 1, 1)
    R = j_control**2
    r = j_control * game_terms.control_residual(controls, sigma_control, control_ref)[..., 0]
    return LQGame(A=A, B=B, Q=Q, R=R, states=states, controls=controls, q=q, r=r)


def speed_channel_nominal(
    states: np.ndarray, controls: np.ndarray, initial_speed: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """A speed-channel trajectory in the LQ coordinates: poses ``(..., N, K+1, 3)`` and the game's controls
    ``(..., N, K, 2)`` of ``(ω_k, v_k)`` give the 4-states ``(x, y, θ, v_{k−1})`` ``(..., N, K+1, 4)`` (``v_{−1}``
    ``initial_speed`` ``(..., N)``) and the LQ controls ``(ω_k, a_k)`` ``(..., N, K, 2)``, with ``a_k`` the
    acceleration of :func:`gtpslam_env.dynamics.acceleration_of`."""
    states = np.asarray(states, dtype=float)
    yaw, v = dynamics.split_controls(controls, 0.0, "acceleration")
    v0 = np.broadcast_to(np.asarray(initial_speed, dtype=float), v.shape[:-1])[..., None]
    v_prev = np.concatenate([v0, v], axis=-1)  # v_{k−1} of every state k = 0..K
    x4 = np.concatenate([states, v_prev[..., None]], axis=-1)
    u2 = np.stack([yaw, dynamics.acceleration_of(v_prev[..., :-1], v, dt)], axis=-1)
    return x4, u2


def _speed_channel_terms(game: Game, m: int) -> dict:
    """The keyword arguments of :func:`speed_channel_lq_batch` for ``m`` copies of ``game``'s objectives."""

    def rep(a):
        return np.broadcast_to(np.asarray(a, dtype=float), (m, *np.shape(a)))

    return {
        "lane_targets": rep(game.lane_targets),
        "sigma_lane": rep(game.sigma_lane),
        "sigma_heading": rep(game.sigma_heading),
        "sigma_control": rep(game.sigma_control),
        "preferred_speed": rep(game.speed),
        "sigma_speed": float(game.sigma_speed),
        "sigma_accel": float(game.sigma_accel),
        "dt": float(game.dt),
        "sigma_interaction": game.sigma_interaction if game.interactions else None,
        "road": game_terms.road_tuple(game, rep(game.road_low), rep(game.road_high)) if game.road else None,
        "proximity": stage_proximity(game),
        "frames": None if game.road_frames is None else rep(game.road_frames),
        "control_ref": None if game.control_ref is None else rep(game.control_ref),
    }


def speed_channel_lq_batch(
    states: np.ndarray,
    controls: np.ndarray,
    *,
    lane_targets: np.ndarray,
    sigma_lane: np.ndarray,
    sigma_heading: np.ndarray,
    sigma_control: np.ndarray,
    preferred_speed: np.ndarray,
    sigma_speed: float,
    sigma_accel: float,
    dt: float,
    sigma_interaction: float | None,
    road: tuple | None = None,
    proximity: tuple[float, ...] | None = None,
    frames: np.ndarray | None = None,
    control_ref: np.ndarray | None = None,
) -> LQGame:
    """The LQ approximation of ``M`` speed-channel games along 4-state trajectories ``(M, N, K+1, 4)`` of
    ``(x, y, θ, v_{k−1})`` under LQ controls ``(M, N, K, 2)`` of ``(ω_k, a_k)`` (:func:`speed_channel_nominal`).

    The motion is :func:`gtpslam_env.dynamics.step_with_speed` (``v_k = v_{k−1} + a_k·dt``, then the pose step
    at ``v_k``), so ``A``, ``B`` come from :func:`gtpslam_env.dynamics.step_jacobians` (at ``v_k``) and
    :func:`gtpslam_env.dynamics.speed_jacobian`. The pose terms are :func:`lq_approximation_batch`'s (at each
    step's speed ``v_k``); the speed tracking :func:`gtpslam_env.game.speed_residual` of ``v_k`` is a state term
    of ``x_{k+1}`` (its ``v`` entry) and the acceleration :func:`gtpslam_env.game.acceleration_residual` a
    control term of ``a_k``, so the objectives stay quadratic in both. Players own control columns
    ``2i`` (ω) and ``2i+1`` (a); the state has ``n = 4N`` entries, player ``i``'s at ``4i … 4i+3``.
    ``preferred_speed`` ``(M, N)``; the other arguments as :func:`lq_approximation_batch`'s."""
    states = np.asarray(states, dtype=float)
    controls = np.asarray(controls, dtype=float)
    m, n_players, k1 = states.shape[:3]
    k_max = k1 - 1
    if states.shape[-1] != 4 or controls.shape != (m, n_players, k_max, 2):
        raise ValueError(
            f"speed-channel states {states.shape} / controls {controls.shape}: expected (M, N, K+1, 4) / (M, N, K, 2)"
        )
    poses, v_prev = states[..., :3], states[..., 3]
    yaw, accel = controls[..., 0], controls[..., 1]
    v = dynamics.speed_after(v_prev[..., :-1], accel, dt)  # (M, N, K): the speed over each step
    pose = lq_approximation_batch(
        poses,
        yaw,
        lane_targets,
        sigma_lane,
        sigma_heading,
        sigma_control,
        v,
        dt,
        sigma_interaction,
        road=road,
        proximity=proximity,
        frames=frames,
        control_ref=control_ref,
    )
    n = 4 * n_players
    cols = (4 * np.arange(n_players)[:, None] + np.arange(3)).reshape(-1)  # the pose entries in the 4-state
    vcol = 4 * np.arange(n_players) + 3
    A = np.zeros((k_max, m, n, n)).transpose(1, 0, 2, 3)
    B = np.zeros((k_max, m, n, 2 * n_players)).transpose(1, 0, 2, 3)
    A[:, :, cols[:, None], cols] = pose.A
    B[:, :, cols, 0::2] = pose.B
    dpos = dynamics.speed_jacobian(poses[..., :-1, :], dt)[..., :2, 0]  # (M, N, K, 2): ∂p_{k+1}/∂v_k

    def speed_of(a):
        return dynamics.speed_after(v_prev[..., :-1], a[..., 0], dt)[..., None]

    dv_da = _unary_jacobian(speed_of, accel[..., None])[..., 0, 0]  # ∂v_k/∂a_k (M, N, K); ∂v_k/∂v_{k−1} = 1
    for i in range(n_players):
        for c in range(2):
            A[:, :, 4 * i + c, vcol[i]] = dpos[:, i, :, c]
            B[:, :, 4 * i + c, 2 * i + 1] = dpos[:, i, :, c] * dv_da[:, i]
        A[:, :, vcol[i], vcol[i]] = 1.0
        B[:, :, vcol[i], 2 * i + 1] = dv_da[:, i]
    Q = np.zeros((k1, m, n_players, n, n)).transpose(1, 2, 0, 3, 4)
    q = np.zeros((k1, m, n_players, n)).transpose(1, 2, 0, 3)
    Q[..., cols[:, None], cols] = pose.Q
    q[..., cols] = pose.q
    # speed tracking of v_k, the v entry of x_{k+1}
    preferred = np.asarray(preferred_speed, dtype=float)[..., None]
    v_next = v_prev[..., 1:, None]
    j_speed = _unary_jacobian(lambda s: game_terms.speed_residual(s[..., 0], preferred, sigma_speed), v_next)[..., 0, 0]
    r_speed = game_terms.speed_residual(v_next[..., 0], preferred, sigma_speed)[..., 0]
    for i in range(n_players):
        Q[:, i, 1:, vcol[i], vcol[i]] += j_speed[:, i] ** 2
        q[:, i, 1:, vcol[i]] += j_speed[:, i] * r_speed[:, i]

    # the acceleration term of a_k: one step of acceleration_residual (v_{k-1}, v_k) with v_k = speed_after(a_k)
    def accel_residual(a):
        speeds = dynamics.speed_after(v_prev[..., :-1], a[..., 0], dt)[..., None]
        return game_terms.acceleration_residual(speeds, v_prev[..., :-1], dt, sigma_accel)[..., 0, :]

    j_accel = _unary_jacobian(accel_residual, accel[..., None])[..., 0, 0]  # (M, N, K)
    r_accel = accel_residual(accel[..., None])[..., 0]
    R = np.empty((m, 2 * n_players, k_max))
    r = np.empty((m, 2 * n_players, k_max))
    R[:, 0::2], r[:, 0::2] = pose.R, pose.r
    R[:, 1::2], r[:, 1::2] = j_accel**2, j_accel * r_accel
    return LQGame(
        A=A,
        B=B,
        Q=Q,
        R=R,
        states=states,
        controls=controls,
        q=q,
        r=r,
        control_players=np.repeat(np.arange(n_players), 2),
    )


def _kernel_terms(
    states: np.ndarray,
    controls: np.ndarray,
    lane_targets: np.ndarray,
    sigmas: tuple[np.ndarray, np.ndarray, np.ndarray],
    speed: np.ndarray,
    dt: float,
    sigma_interaction: float | None,
    road: tuple | None,
    proximity: tuple[float, ...] | None,
    frames: np.ndarray | None,
    control_ref: np.ndarray | None,
) -> tuple:
    """The arguments of :func:`_lq_stage_loops` up to ``use_ref`` from :func:`lq_approximation_batch`'s (``speed``
    broadcastable to ``(M, N, K)``): every array contiguous, the terms that are off passed as flags with placeholder
    arrays (one compiled signature whatever the game)."""
    m, n_players, k1 = states.shape[:3]
    k_max = k1 - 1

    def contiguous(a, shape):  # C-contiguous and writable: one compiled signature, however the caller's arrays are
        return np.require(np.broadcast_to(np.asarray(a, dtype=float), shape), requirements=["C", "W"])

    placeholder = np.zeros((1, 1, 1))
    use_road = road is not None
    road_constants = np.array([1.0, 0.0, 0.0, 1.0, 0.0])  # σ_road, then the barrier's (w, inset, σ_rb, δ); w = 0: off
    if use_road:
        road_constants[: len(road) - 2] = road[2:]
    use_pairs = sigma_interaction is not None
    close = np.zeros(6)
    use_hinge = use_contact = False
    if use_pairs and proximity is not None:
        close[: len(proximity)] = proximity
        use_hinge = bool(proximity[0] > 0.0 and proximity[1] > 0.0)
        use_contact = len(proximity) > 3
    return (
        np.require(states, requirements=["C", "W"]),
        np.require(controls, requirements=["C", "W"]),
        contiguous(lane_targets, (m, n_players, k1)),
        *(contiguous(s, (m, n_players)) for s in sigmas),
        contiguous(speed, (m, n_players, k_max)),
        float(dt),
        float(sigma_interaction) if use_pairs else 1.0,
        use_pairs,
        contiguous(road[0], (m, n_players, k1)) if use_road else placeholder,
        contiguous(road[1], (m, n_players, k1)) if use_road else placeholder,
        road_constants,
        use_road,
        close,
        use_hinge,
        use_contact,
        contiguous(frames, (m, n_players, k1, 3)) if frames is not None else np.zeros((1, 1, 1, 3)),
        frames is not None,
        contiguous(control_ref, (m, n_players, k_max)) if control_ref is not None else placeholder,
        control_ref is not None,
    )


def _compiled_lq(states: np.ndarray, controls: np.ndarray, *terms) -> LQGame:
    """:func:`lq_approximation_batch` by the compiled kernel :func:`_lq_terms_loops` (``terms``: the arguments of
    :func:`_kernel_terms` after the trajectory), ``A``, ``B``, ``Q``, ``q`` in step-major buffers as the NumPy
    path's."""
    m, n_players, k1 = states.shape[:3]
    k_max = k1 - 1
    n = 3 * n_players
    A = np.empty((k_max, m, n, n))
    B = np.empty((k_max, m, n, n_players))
    Q = np.empty((k1, m, n_players, n, n))
    q = np.empty((k1, m, n_players, n))
    R = np.empty((m, n_players, k_max))
    r = np.empty((m, n_players, k_max))
    _lq_terms_kernel(_kernel_terms(states, controls, *terms), A, B, Q, q, R, r)
    return LQGame(
        A=A.transpose(1, 0, 2, 3),
        B=B.transpose(1, 0, 2, 3),
        Q=Q.transpose(1, 2, 0, 3, 4),
        R=R,
        states=states,
        controls=controls,
        q=q.transpose(1, 2, 0, 3),
        r=r,
    )


def _wrap(angle: float) -> float:
    """:func:`gtpslam_env.angles.wrap_angle` of one angle (the modulo only off ``[0, 2π)``, where it is the
    identity)."""
    shifted = angle + np.pi
    two_pi = 2.0 * np.pi
    return (shifted if 0.0 <= shifted < two_pi else shifted % two_pi) - np.pi


_wrap_kernel = jit.kernel(_wrap, inline=True)
# what the LQ terms' loops call: compiled when numba is there, else plain Python (as in the tests)
_wrap_one = _wrap_kernel if _wrap_kernel is not None else _wrap


def _lq_stage_loops(terms, w, k, A_k, Bt_k, Q_k, q_k, R_k, r_k, hi, res, jac):
    """Stage ``k`` of world ``w`` of :func:`lq_approximation_batch` as loops (compiled: :data:`_lq_stage_one`):
    writes ``A_k`` ``(n, n)``, ``Bt_k`` ``(N, n)`` (row ``i`` is ``B_k^i``), ``R_k``, ``r_k`` ``(N,)`` (when
    ``k < K``) and ``Q_k`` ``(N, n, n)``, ``q_k`` ``(N, n)``, all overwritten; ``hi`` ``(3, 3)``, ``res`` ``(3,)``,
    ``jac`` ``(2, 3)`` scratch; ``terms``: :func:`_kernel_terms`'s tuple (see :func:`_lq_terms_loops`). The formulas are
    :mod:`gtpslam_env.game`'s residuals and :func:`gtpslam_env.dynamics.step_jacobians`, one scalar at a time,
    with the unary terms' Jacobians analytic (the NumPy path takes them by central differences: they are affine,
    so the two agree to round-off):

    - lane ``(d − d*)/σ_lane``, ``d`` :func:`~gtpslam_env.game.lateral_offset` (``∂d/∂p = (−sin ψ, cos ψ)`` in a
      road frame, ``(0, 1)`` on the straight road); heading ``wrap(θ − ψ)/σ_heading``; the road hinge
      and, if on, the road barrier (:func:`~gtpslam_env.game.road_residual_jacobian`); effort ``(u − u_ref)/σ_control``;
    - each pair ``i < j``: the interaction ``1/(d σ_b)`` (:func:`~gtpslam_env.game.interaction_residual_jacobians`)
      and, with it, the close-range rows (:func:`~gtpslam_env.game.close_range_residual_jacobians`: the proximity
      hinge and the contact barrier, the ellipse turned by :func:`~gtpslam_env.game.pair_angle` on a curved road),
      their ``JᵀJ`` and ``Jᵀr`` blocks added to both players' objectives (the interaction's first, then the
      close-range rows', then each player's own terms, as the NumPy path sums them)."""
    (
        states,
        controls,
        lane,
        sig_lane,
        sig_heading,
        sig_control,
        speed,
        dt,
        sigma_interaction,
        use_pairs,
        low,
        high,
        road_constants,
        use_road,
        close,
        use_hinge,
        use_contact,
        frames,
        curved,
        control_ref,
        use_ref,
    ) = terms
    n_players = states.shape[1]
    k_max = lane.shape[2] - 1
    n = 3 * n_players
    for p in range(n_players):
        for a in range(n):
            q_k[p, a] = 0.0
            for b in range(n):
                Q_k[p, a, b] = 0.0
    if k < k_max:
        for a in range(n):
            for b in range(n):
                A_k[a, b] = 0.0
        for p in range(n_players):
            for a in range(n):
                Bt_k[p, a] = 0.0
        for i in range(n_players):
            o = 3 * i
            theta = states[w, i, k, 2]
            v = speed[w, i, k]
            A_k[o, o] = 1.0
            A_k[o + 1, o + 1] = 1.0
            A_k[o + 2, o + 2] = 1.0
            A_k[o, o + 2] = -v * dt * math.sin(theta)
            A_k[o + 1, o + 2] = v * dt * math.cos(theta)
            Bt_k[i, o + 2] = dt
            jc = 1.0 / sig_control[w, i]
            u = controls[w, i, k] - control_ref[w, i, k] if use_ref else controls[w, i, k]
            R_k[i] = jc * jc
            r_k[i] = jc * (u / sig_control[w, i])
    if use_pairs:
        for part in range(2):  # the interaction rows of every pair, then the close-range rows
            if part == 1 and not (use_hinge or use_contact):
                break
            for i in range(n_players):
                for j in range(i + 1, n_players):
                    dx = states[w, i, k, 0] - states[w, j, k, 0]
                    dy = states[w, i, k, 1] - states[w, j, k, 1]
                    rows = 0
                    if part == 0:
                        d = math.hypot(dx, dy)
                        d3 = d**3 * sigma_interaction
                        res[0] = 1.0 / (d * sigma_interaction) if d != 0.0 else np.inf
                        hi[0, 0] = -dx / d3 if d3 != 0.0 else np.nan
                        hi[0, 1] = -dy / d3 if d3 != 0.0 else np.nan
                        hi[0, 2] = 0.0
                        rows = 1
                    else:
                        along, across = dx, dy
                        c = 1.0
                        s = 0.0
                        if curved:
                            a = frames[w, i, k, 2]
                            angle = a + _wrap_one(frames[w, j, k, 2] - a) / 2.0
                            c, s = math.cos(angle), math.sin(angle)
                            along, across = c * dx + s * dy, c * dy - s * dx
                        for term in range(2):
                            if (term == 0 and not use_hinge) or (term == 1 and not use_contact):
                                continue
                            length, width, sigma = close[3 * term], close[3 * term + 1], close[3 * term + 2]
                            ex, ey = along / length, across / width
                            e = math.hypot(ex, ey)
                            if term == 0:  # the proximity hinge max(0, 1 − e)/σ_p
                                res[rows] = max(0.0, 1.0 - e) / sigma
                                scale = -1.0 / (max(e, 1e-9) * sigma) if e < 1.0 else 0.0
                            else:  # the contact barrier max(0, 1/c − 1)/σ_c, c floored
                                floored = max(e, CONTACT_FLOOR)
                                res[rows] = max(0.0, 1.0 / floored - 1.0) / sigma
                                inside = e < 1.0 and e > CONTACT_FLOOR
                                scale = -1.0 / (floored**3 * sigma) if inside else 0.0
                            g_along, g_across = scale * ex / length, scale * ey / width
                            if curved:
                                hi[rows, 0] = c * g_along - s * g_across
                                hi[rows, 1] = s * g_along + c * g_across
                            else:
                                hi[rows, 0] = g_along
                                hi[rows, 1] = g_across
                            hi[rows, 2] = 0.0
                            rows += 1
                    oi, oj = 3 * i, 3 * j  # ∂r/∂x_j = −∂r/∂x_i: the blocks are ±(hiᵀhi), ±hiᵀr
                    for a in range(3):
                        gi = 0.0
                        for row in range(rows):
                            gi += hi[row, a] * res[row]
                        for side in range(2):
                            player = i if side == 0 else j
                            q_k[player, oi + a] += gi
                            q_k[player, oj + a] -= gi
                        for b in range(3):
                            ii = 0.0
                            for row in range(rows):
                                ii += hi[row, a] * hi[row, b]
                            for side in range(2):
                                player = i if side == 0 else j
                                Q_k[player, oi + a, oi + b] += ii
                                Q_k[player, oi + a, oj + b] -= ii
                                Q_k[player, oj + b, oi + a] -= ii
                                Q_k[player, oj + a, oj + b] += ii
    for i in range(n_players):
        o = 3 * i
        x, y, theta = states[w, i, k, 0], states[w, i, k, 1], states[w, i, k, 2]
        gx, gy = 0.0, 1.0  # ∂d/∂p of the lateral offset d
        if curved:
            psi = frames[w, i, k, 2]
            gx, gy = -math.sin(psi), math.cos(psi)
            lateral = gy * (y - frames[w, i, k, 1]) + gx * (x - frames[w, i, k, 0])
            heading = theta - psi
        else:
            lateral = y
            heading = theta
        jl = 1.0 / sig_lane[w, i]
        jh = 1.0 / sig_heading[w, i]
        r_lane = (lateral - lane[w, i, k]) / sig_lane[w, i]
        r_heading = _wrap_one(heading) / sig_heading[w, i]
        jac[0, 0], jac[0, 1] = jl * gx, jl * gy
        r_road = 0.0
        if use_road:
            lo, up, sigma_road = low[w, i, k], high[w, i, k], road_constants[0]
            r_road = (max(0.0, lo - lateral) + max(0.0, lateral - up)) / sigma_road
            side = ((1.0 if lateral > up else 0.0) - (1.0 if lateral < lo else 0.0)) / sigma_road
            reach = road_constants[1]
            if reach > 0.0:  # the road barrier max(0, w/e − 1)/σ_rb, e the distance to the nearer edge, relaxed at δ
                sigma_barrier, relax = road_constants[3], road_constants[4]
                lower = lateral - lo <= up - lateral
                edge = (lateral - lo if lower else up - lateral) + road_constants[2]
                clamped = max(edge, relax)
                tangent = reach / (relax * relax * sigma_barrier) * (relax - edge) if edge < relax else 0.0
                r_road += max(0.0, reach / clamped - 1.0) / sigma_barrier + tangent
                if edge < reach:
                    side += -reach * (1.0 if lower else -1.0) / (clamped * clamped * sigma_barrier)
            jac[1, 0], jac[1, 1] = side * gx, side * gy
        for a in range(3):
            grad = jac[0, a] * r_lane + (jh * r_heading if a == 2 else 0.0)
            if use_road:
                grad += jac[1, a] * r_road
            q_k[i, o + a] += grad
            for b in range(3):
                h = jac[0, a] * jac[0, b] + (jh * jh if a == 2 and b == 2 else 0.0)
                if use_road:
                    h += jac[1, a] * jac[1, b]
                Q_k[i, o + a, o + b] += h


_lq_stage_kernel = jit.kernel(_lq_stage_loops, inline=True)
# what the compiled loops call: compiled when numba is there, else plain Python (as in the tests)
_lq_stage_one = _lq_stage_kernel if _lq_stage_kernel is not None else _lq_stage_loops


def _lq_terms_loops(terms, A, B, Q, q, R, r):
    """:func:`lq_approximation_batch` as loops (numba compiles it: :data:`_lq_terms_kernel`): each stage of each
    world by :func:`_lq_stage_loops`, written into step-major ``A`` ``(K, M, n, n)``, ``B`` ``(K, M, n, N)``,
    ``Q`` ``(K+1, M, N, n, n)``, ``q`` ``(K+1, M, N, n)`` and ``R``, ``r`` ``(M, N, K)``. States ``(M, N, K+1, 3)``,
    controls, ``speed`` and ``control_ref`` ``(M, N, K)``, lane targets, road ``low``/``high`` ``(M, N, K+1)``,
    the σ's ``(M, N)``, ``frames`` ``(M, N, K+1, 3)`` (placeholders where their flag is off); ``close``:
    :func:`~gtpslam_env.game.stage_proximity`'s constants padded to 6, ``use_hinge``/``use_contact`` which of
    its terms are on (with ``use_pairs``, the interaction's flag, only)."""
    m, n_players, k1 = terms[2].shape  # the lane targets (M, N, K+1)
    n = 3 * n_players
    hi = np.zeros((3, 3))
    res = np.zeros(3)
    jac = np.zeros((2, 3))
    Bt = np.empty((n_players, n))
    Rk = np.empty(n_players)
    rk = np.empty(n_players)
    A_end = np.empty((n, n))
    for w in range(m):
        for k in range(k1):
            A_k = A[k, w] if k < k1 - 1 else A_end
            _lq_stage_one(terms, w, k, A_k, Bt, Q[k, w], q[k, w], Rk, rk, hi, res, jac)
            if k < k1 - 1:
                for i in range(n_players):
                    R[w, i, k] = Rk[i]
                    r[w, i, k] = rk[i]
                    for a in range(n):
                        B[k, w, a, i] = Bt[i, a]


_lq_terms_kernel = jit.kernel(_lq_terms_loops)


def feedback_nash_gains(
    lq: LQGame,
    *,
    affine: bool = False,
    terminal: tuple[np.ndarray, np.ndarray] | None = None,
    max_condition: float = MAX_CONDITION,
) -> FeedbackGains:
    """The feedback Nash gains of the LQ game ``lq`` by the coupled Riccati recursion.

    ``affine=False`` (default): the homogeneous part only (``alpha = 0``), so that the
    strategies reproduce the nominal when nobody deviates. ``affine=True``: also the affine
    terms from the gradients ``lq.q``, ``lq.r`` (one iLQGames step):

        S_k α_k = [B_k^iᵀ ζ_{k+1}^i + r_k^i]_i,   β_k = −Σ_j B_k^j α_k^j
        ζ_k^i = F_kᵀ (ζ_{k+1}^i + Z_{k+1}^i β_k) + P_k^iᵀ (R_k^i α_k^i − r_k^i) + q_k^i,   ζ_K^i = q_K^i

    ``terminal``: ``(Z_K, ζ_K)`` ``(N, n, n)``, ``(N, n)`` replacing ``(Q_K, q_K)`` (a value
    function for what lies beyond the window).

    At each step the ``N × N`` coupled system is solved; if its condition number exceeds
    ``max_condition`` (or the solve fails), ``μ`` (starting at ``1e-8`` × its largest
    diagonal entry, ×10 per retry, at most 8 retries) is added to its diagonal, i.e. to
    every player's ``R_k^i``, and the step is recorded in ``FeedbackGains.regularised``.
    Raises :class:`SingularRiccatiError` naming the step if it stays singular or a value
    Hessian turns non-finite. :func:`feedback_nash_gains_batch` is the same for ``M`` games at once.
    """
    start = time.perf_counter()
    batch = LQGame(
        **{f: v if v is None or f == "control_players" else v[None] for f, v in vars(lq).items()}
    )  # the owners of the control columns are one for the batch
    if terminal is not None:
        terminal = (np.asarray(terminal[0], dtype=float)[None], np.asarray(terminal[1], dtype=float)[None])
    gains = feedback_nash_gains_batch(batch, affine=affine, terminal=terminal, max_condition=max_condition)
    return FeedbackGains(
        P=gains.P[0],
        Z=gains.Z[0],
        alpha=gains.alpha[0],
        zeta=gains.zeta[0],
        regularised=gains.regularised[0],
        mu=gains.mu[0],
        max_condition=float(gains.max_condition[0]),
        wall_time=time.perf_counter() - start,
    )


def feedback_nash_gains_batch(
    lq: LQGame,
    *,
    affine: bool = False,
    terminal: tuple[np.ndarray, np.ndarray] | None = None,
    max_condition: float = MAX_CONDITION,
    exact_condition: bool = True,
    every_stage: bool = True,
) -> FeedbackGains:
    """:func:`feedback_nash_gains` of ``M`` LQ games at once (every field of ``lq`` with a leading
    ``M`` axis, as :func:`lq_approximation_batch` gives; ``terminal`` ``(M, N, n, n)``, ``(M, N, n)``).

    The returned arrays have a leading ``M`` axis; ``regularised`` and ``mu`` hold one tuple per
    game and ``max_condition`` is an ``(M,)`` array. A :class:`SingularRiccatiError` carries the
    index of the game that failed as ``world``.

    ``exact_condition=False`` (the fast path of the re-linearised feedback drivers): each step's
    systems are inverted once and their condition numbers bounded by ``‖S‖_F ‖S⁻¹‖_F`` (at least
    the 2-norm condition number); only where that bound exceeds ``max_condition`` is the exact one
    taken, so the steps regularised are the same as with ``exact_condition=True``, and the gains
    agree to round-off. ``max_condition`` then reports the bound where it sufficed.

    ``every_stage=False``: ``P``, ``Z`` and ``zeta`` keep the first stage only (a stage axis of length 1;
    ``alpha`` stays whole), for callers that need just the first stage's strategy, such as the re-linearised
    drivers' one iLQGames step: the same numbers, without storing the value Hessians of every stage.

    With the compiled kernels (:mod:`gtpslam_env.jit`), ``exact_condition=False`` runs the recursion compiled
    (:func:`_riccati_loops`, the same numbers to round-off); a batch with a step that needs the exact condition
    number or regularisation, or that is singular or not finite, is run on the NumPy path below, whole.

    Players with more than one control (``lq.control_players``, the speed channel) take
    :func:`_multi_control_gains`: the same recursion with one row of the coupled system per control column.
    """
    start = time.perf_counter()
    if lq.control_players is not None:
        gains = _multi_control_gains(lq, affine, terminal, max_condition, every_stage)
        return replace(gains, wall_time=time.perf_counter() - start)
    if _riccati_kernel is not None and not exact_condition:
        gains = _compiled_gains(lq, affine, terminal, max_condition, every_stage)
        if gains is not None:
            return replace(gains, wall_time=time.perf_counter() - start)
    m, n_players, k_max = lq.R.shape
    n = lq.A.shape[-1]
    idx = np.arange(n_players)
    stages = k_max if every_stage else 1  # stored stages of P (Z and zeta: one more, when every stage)
    P = np.empty((m, stages, n_players, n))
    # step-major buffers (one contiguous block per step), returned as (M, N, K+1, …) views
    Zs = np.empty((stages + every_stage, m, n_players, n, n))
    alpha = np.zeros((m, k_max, n_players))
    zetas = np.zeros((stages + every_stage, m, n_players, n))
    if affine and (lq.q is None or lq.r is None):
        raise ValueError("affine=True needs the gradients lq.q and lq.r")
    if terminal is not None:
        Z, zeta = np.array(terminal[0], dtype=float), np.array(terminal[1], dtype=float)
    else:
        Z = lq.Q[:, :, k_max].copy()
        zeta = lq.q[:, :, k_max].copy() if affine else np.zeros((m, n_players, n))
    if every_stage:
        Zs[k_max] = Z
        zetas[k_max] = zeta
    regularised: list[list[int]] = [[] for _ in range(m)]
    mus: list[list[float]] = [[] for _ in range(m)]
    worst = np.zeros(m)
    # matmul takes its fast (BLAS) path on contiguous operands only: transposes are made contiguous first
    fb = np.zeros((m, n, n + 1))  # [F_k | β_k]
    g = np.empty((m, n_players, n + 1, n))  # [F_k ; P_k^i]
    h = np.empty((m, n_players, n + 1, n))  # ½ [Z_{k+1}^i F_k ; R_k^i P_k^i]
    # the per-step products go to buffers made once (fresh temporaries this size fault in new pages each step)
    zfb_buf = np.empty((m, n_players * n, n + 1))
    half = np.empty((m, n_players, n, n))
    z_bufs = (np.empty((m, n_players, n, n)), np.empty((m, n_players, n, n)))
    for k in range(k_max - 1, -1, -1):
        A, B = lq.A[:, k], lq.B[:, k]
        b_rows = np.ascontiguousarray(np.swapaxes(B, -1, -2))[:, :, None, :]  # (M, N, 1, n): B_k^iᵀ
        BZ = (b_rows @ Z)[:, :, 0]  # row i: B_k^iᵀ Z_{k+1}^i, (M, N, n)
        S = BZ @ B  # S[i, j] = B_k^iᵀ Z_{k+1}^i B_k^j
        S[:, idx, idx] += lq.R[:, :, k]
        Y = BZ @ A
        if affine:
            rhs = np.concatenate([Y, (np.einsum("mai,mia->mi", B, zeta) + lq.r[:, :, k])[..., None]], axis=-1)
        else:
            rhs = Y
        inverse = _bounded_inverse(S, max_condition) if not exact_condition else None
        if inverse is not None:
            S_inv, cond = inverse
        else:
            finite = np.isfinite(S).all(axis=(1, 2))
            cond = np.full(m, np.inf)
            if finite.all():
                cond = np.linalg.cond(S)
            elif finite.any():
                cond[finite] = np.linalg.cond(S[finite])
        worst = np.maximum(worst, cond)
        Pk = _coupled_solve(S, rhs, cond, k, max_condition, regularised, mus, S_inv if inverse is not None else None)
        if affine:
            Pk, ak = Pk[..., :n], Pk[..., n]
        F = A - B @ Pk
        # every player's products in one matrix product per game: Z stacked (N·n, n) times [F_k | β_k]
        fb[..., :n] = F
        if affine:  # with Z = Z_{k+1} still
            fb[..., n] = -(B @ ak[..., None])[..., 0]  # β_k
        zfb = np.matmul(Z.reshape(m, n_players * n, n), fb, out=zfb_buf).reshape(m, n_players, n, n + 1)
        if affine:
            zeta = (zeta + zfb[..., n]) @ F + Pk * (lq.R[:, :, k] * ak - lq.r[:, :, k])[..., None]
            zeta = zeta + lq.q[:, :, k]
            alpha[:, k] = ak
            if every_stage or k == 0:
                zetas[k] = zeta
        # F_kᵀ Z_{k+1}^i F_k + P_k^iᵀ R_k^i P_k^i, one product per player: gᵀ h with g = [F_k ; P_k^i] and
        # h = [Z_{k+1}^i F_k ; R_k^i P_k^i], halved so that adding the transpose symmetrises it
        g[:, :, :n] = F[:, None]
        g[:, :, n] = Pk
        np.multiply(zfb[..., :n], 0.5, out=h[:, :, :n])
        h[:, :, n] = (0.5 * lq.R[:, :, k, None]) * Pk
        np.matmul(np.swapaxes(g, -1, -2), h, out=half)
        Z = np.add(half, np.swapaxes(half, -1, -2), out=z_bufs[k % 2])  # not the buffer Z_{k+1} is in
        Z += lq.Q[:, :, k]
        _require_finite_value_hessians(Z, k)
        if every_stage or k == 0:
            P[:, k] = Pk
            Zs[k] = Z
    return _step_major_gains(P, Zs, alpha, zetas, regularised, mus, worst, time.perf_counter() - start)


def _require_finite_value_hessians(Z: np.ndarray, k: int) -> None:
    """Raise :class:`SingularRiccatiError` at step ``k`` naming the first game whose value Hessian ``Z_k^i``
    ``(M, N, n, n)`` is not finite (the sum is tested first: one pass when every entry is finite)."""
    if np.isfinite(Z.sum()) or np.all(np.isfinite(Z)):
        return
    exc = SingularRiccatiError(k, "a value-function Hessian Z_k^i is not finite")
    exc.world = int(np.flatnonzero(~np.isfinite(Z).all(axis=(1, 2, 3)))[0])
    raise exc


def _step_major_gains(P, Zs, alpha, zetas, regularised, mus, worst, wall_time: float) -> FeedbackGains:
    """The recursions' :class:`FeedbackGains` from their step-major buffers (``Zs``, ``zetas`` with the step
    first, the regularised steps and ``μ`` recorded from the last step backwards)."""
    return FeedbackGains(
        P=P,
        Z=np.moveaxis(Zs, 0, 2),
        alpha=alpha,
        zeta=np.moveaxis(zetas, 0, 2),
        regularised=tuple(tuple(r[::-1]) for r in regularised),
        mu=tuple(tuple(u[::-1]) for u in mus),
        max_condition=worst,
        wall_time=wall_time,
    )


def _multi_control_gains(
    lq: LQGame,
    affine: bool,
    terminal: tuple[np.ndarray, np.ndarray] | None,
    max_condition: float,
    every_stage: bool,
) -> FeedbackGains:
    """:func:`feedback_nash_gains_batch` of LQ games whose players own several control columns
    (``lq.control_players`` ``(C,)``, the owner ``o(c)`` of column ``c``), in NumPy. Player ``i``'s stationarity
    in its own controls is one row per column it owns, so the coupled system is ``C × C``:

        (R_k^c + B_k^cᵀ Z^{o(c)} B_k^c) P_k^c + B_k^cᵀ Z^{o(c)} Σ_{d≠c} B_k^d P_k^d = B_k^cᵀ Z^{o(c)} A_k
        (Z^{o(c)} = Z_{k+1}^{o(c)}, the value Hessian of the player that owns column c)
        Z_k^i = F_kᵀ Z_{k+1}^i F_k + Σ_{c: o(c)=i} R_k^c P_k^cᵀ P_k^c + Q_k^i

    (a player's control Hessian is diagonal: each of its controls is charged by its own term), and the affine
    terms likewise, ``α_k`` solved from ``[B_k^cᵀ ζ_{k+1}^{o(c)} + r_k^c]_c``. With one column per player it is
    the recursion of :func:`feedback_nash_gains_batch`. The condition numbers are exact; regularisation as there.
    """
    m, n_controls, k_max = lq.R.shape
    n = lq.A.shape[-1]
    n_players = lq.Q.shape[1]
    owners = np.asarray(lq.control_players, dtype=np.int64)
    if owners.shape != (n_controls,) or owners.min(initial=0) < 0 or owners.max(initial=0) >= n_players:
        raise ValueError(f"control_players must give each of the {n_controls} controls a player 0..{n_players - 1}")
    own = np.zeros((n_players, n_controls))
    own[owners, np.arange(n_controls)] = 1.0  # which player owns which column
    if affine and (lq.q is None or lq.r is None):
        raise ValueError("affine=True needs the gradients lq.q and lq.r")
    stages = k_max if every_stage else 1
    P = np.empty((m, stages, n_controls, n))
    Zs = np.empty((stages + every_stage, m, n_players, n, n))
    zetas = np.zeros((stages + every_stage, m, n_players, n))
    alpha = np.zeros((m, k_max, n_controls))
    if terminal is not None:
        Z, zeta = np.array(terminal[0], dtype=float), np.array(terminal[1], dtype=float)
    else:
        Z = np.array(lq.Q[:, :, k_max])
        zeta = np.array(lq.q[:, :, k_max]) if affine else np.zeros((m, n_players, n))
    if every_stage:
        Zs[k_max] = Z
        zetas[k_max] = zeta
    regularised: list[list[int]] = [[] for _ in range(m)]
    mus: list[list[float]] = [[] for _ in range(m)]
    worst = np.zeros(m)
    diag = np.arange(n_controls)
    for k in range(k_max - 1, -1, -1):
        A, B = lq.A[:, k], lq.B[:, k]  # (M, n, n), (M, n, C)
        BZ = np.einsum("mac,mcab->mcb", B, Z[:, owners])  # row c: B_k^cᵀ Z_{k+1}^{o(c)}
        S = BZ @ B
        S[:, diag, diag] += lq.R[:, :, k]
        rhs = BZ @ A
        if affine:
            rhs = np.concatenate([rhs, (np.einsum("mac,mca->mc", B, zeta[:, owners]) + lq.r[:, :, k])[..., None]], -1)
        finite = np.isfinite(S).all(axis=(1, 2))
        cond = np.full(m, np.inf)
        if finite.any():
            cond[finite] = np.linalg.cond(S[finite])
        worst = np.maximum(worst, cond)
        Pk = _coupled_solve(S, rhs, cond, k, max_condition, regularised, mus)
        if affine:
            Pk, ak = Pk[..., :n], Pk[..., n]
        F = A - B @ Pk
        ZF = Z @ F[:, None]  # (M, N, n, n)
        if affine:
            beta = -(B @ ak[..., None])[..., 0]
            g = lq.R[:, :, k] * ak - lq.r[:, :, k]  # (M, C)
            zeta = np.einsum("mia,mab->mib", zeta + (Z @ beta[:, None, :, None])[..., 0], F)
            zeta = zeta + np.einsum("ic,mc,mcb->mib", own, g, Pk) + lq.q[:, :, k]
            alpha[:, k] = ak
        half = np.swapaxes(F, -1, -2)[:, None] @ (0.5 * ZF)
        Z = half + np.swapaxes(half, -1, -2)
        Z = Z + np.einsum("ic,mc,mca,mcb->miab", own, lq.R[:, :, k], Pk, Pk) + lq.Q[:, :, k]
        _require_finite_value_hessians(Z, k)
        if every_stage or k == 0:
            s = k if every_stage else 0
            P[:, s] = Pk
            Zs[s] = Z
            zetas[s] = zeta
    return _step_major_gains(P, Zs, alpha, zetas, regularised, mus, worst, 0.0)


def _coupled_solve(
    S: np.ndarray,
    rhs: np.ndarray,
    cond: np.ndarray,
    k: int,
    max_condition: float,
    regularised: list[list[int]],
    mus: list[list[float]],
    S_inv: np.ndarray | None = None,
) -> np.ndarray:
    """The coupled systems ``S P = rhs`` of step ``k`` for every game ``(M, …)``: solved directly (by ``S_inv``
    if given) where ``cond`` is at most ``max_condition``, by :func:`_regularised_solve` elsewhere."""
    ok = cond <= max_condition
    if ok.all():
        return S_inv @ rhs if S_inv is not None else np.linalg.solve(S, rhs)
    Pk = np.empty(rhs.shape)
    if ok.any():
        Pk[ok] = np.linalg.solve(S[ok], rhs[ok])
    for w in np.flatnonzero(~ok).tolist():
        Pk[w] = _regularised_solve(S[w], rhs[w], k, w, float(cond[w]), max_condition, regularised, mus)
    return Pk


def _bounded_inverse(S: np.ndarray, max_condition: float) -> tuple[np.ndarray, np.ndarray] | None:
    """``(S⁻¹, cond)`` of the systems ``S`` ``(M, N, N)``: ``cond`` the bound ``‖S‖_F ‖S⁻¹‖_F`` where it is
    at most ``max_condition``, else the exact 2-norm condition number (∞ if not finite); ``None`` when an
    ``S`` is not finite or not invertible (the caller takes the exact path)."""
    if not np.isfinite(S).all():
        return None
    try:
        S_inv = np.linalg.inv(S)
    except np.linalg.LinAlgError:
        return None
    cond = np.sqrt(np.einsum("mij,mij->m", S, S) * np.einsum("mij,mij->m", S_inv, S_inv))
    over = ~(cond <= max_condition)
    if over.any():
        cond[over] = np.linalg.cond(S[over])
    return S_inv, cond


def _regularised_solve(
    S: np.ndarray,
    rhs: np.ndarray,
    k: int,
    world: int,
    cond: float,
    max_condition: float,
    regularised: list[list[int]],
    mus: list[list[float]],
) -> np.ndarray:
    """One game's step ``k`` with ``μ`` added to the diagonal of its coupled system ``S`` (see
    :func:`feedback_nash_gains`)."""
    n_players = S.shape[0]
    scale = float(np.max(np.abs(np.diag(S)))) if np.all(np.isfinite(S)) else 0.0
    mu = 1e-8 * scale
    for _ in range(8):
        if not np.isfinite(mu) or mu <= 0.0:
            break
        Sr = S + mu * np.eye(n_players)
        if float(np.linalg.cond(Sr)) <= max_condition:
            regularised[world].append(k)
            mus[world].append(mu)
            return np.linalg.solve(Sr, rhs)
        mu *= 10.0
    exc = SingularRiccatiError(
        k, f"the coupled {n_players}x{n_players} system is singular (condition number {cond:.3g})"
    )
    exc.world = world
    raise exc


def window_gains_batch(
    states: np.ndarray,
    controls: np.ndarray,
    lane_targets: np.ndarray,
    sigma_lane: np.ndarray,
    sigma_heading: np.ndarray,
    sigma_control: np.ndarray,
    speed: float | np.ndarray,
    dt: float,
    sigma_interaction: float | None,
    *,
    terminal: tuple[np.ndarray, np.ndarray],
    road: tuple | None = None,
    proximity: tuple[float, ...] | None = None,
    frames: np.ndarray | None = None,
    control_ref: np.ndarray | None = None,
    every_stage: bool = True,
    max_condition: float = MAX_CONDITION,
) -> FeedbackGains:
    """One affine iLQGames step of ``M`` games from a terminal value function ``terminal`` ``(Z, ζ)`` ``(M, N, n, n)``,
    ``(M, N, n)``: ``feedback_nash_gains_batch(lq_approximation_batch(...), affine=True, terminal=terminal,
    exact_condition=False, every_stage=every_stage)`` (the re-linearised feedback drivers' windows), the other
    arguments as :func:`lq_approximation_batch`'s.

    With the compiled kernels (:mod:`gtpslam_env.jit`) it is one pass, :func:`_window_gains_loops`: each stage is
    approximated and taken by the Riccati step at once, so the LQ game (``Q`` alone is ``(M, N, K+1, n, n)``) is never
    stored; the same numbers as the composition to round-off. A batch with a game that needs the NumPy path (a step
    to regularise, a singular or non-finite system) runs the composition above, whole: the same numbers,
    regularisation and errors as without the kernels."""
    start = time.perf_counter()
    given_speed = speed  # the NumPy composition below broadcasts it itself
    states, controls, speed = _nominal_arrays(states, controls, speed)
    m, n_players, k1 = states.shape[:3]
    k_max, n = k1 - 1, 3 * n_players
    z_end, zeta_end = (np.asarray(t, dtype=float) for t in terminal)
    if z_end.shape != (m, n_players, n, n) or zeta_end.shape != (m, n_players, n):
        raise ValueError(
            f"terminal value function {z_end.shape} / {zeta_end.shape}: expected {(m, n_players, n, n)} / "
            f"{(m, n_players, n)} for states {states.shape}"
        )
    if controls.shape != (m, n_players, k_max):
        raise ValueError(f"controls {controls.shape}: expected {(m, n_players, k_max)} for states {states.shape}")
    if _window_gains_kernel is not None:
        terms = _kernel_terms(
            states,
            controls,
            lane_targets,
            (sigma_lane, sigma_heading, sigma_control),
            speed,
            dt,
            sigma_interaction,
            road,
            proximity,
            frames,
            control_ref,
        )
        stages = k_max if every_stage else 1
        P = np.empty((m, stages, n_players, n))
        Z = np.empty((m, n_players, stages + every_stage, n, n))
        zeta = np.empty((m, n_players, stages + every_stage, n))
        alpha = np.zeros((m, k_max, n_players))
        worst = np.zeros(m)
        z0, zeta0 = (np.require(t, requirements=["C", "W"]) for t in (z_end, zeta_end))
        if _window_gains_kernel(terms, z0, zeta0, every_stage, max_condition, P, Z, zeta, alpha, worst):
            empty = tuple(() for _ in range(m))
            return FeedbackGains(
                P=P,
                Z=Z,
                alpha=alpha,
                zeta=zeta,
                regularised=empty,
                mu=empty,
                max_condition=worst,
                wall_time=time.perf_counter() - start,
            )
    lq = lq_approximation_batch(
        states,
        controls,
        lane_targets,
        sigma_lane,
        sigma_heading,
        sigma_control,
        given_speed,
        dt,
        sigma_interaction,
        road=road,
        proximity=proximity,
        frames=frames,
        control_ref=control_ref,
    )
    gains = feedback_nash_gains_batch(
        lq,
        affine=True,
        terminal=(z_end, zeta_end),
        exact_condition=False,
        every_stage=every_stage,
        max_condition=max_condition,
    )
    return replace(gains, wall_time=time.perf_counter() - start)


def _compiled_gains(
    lq: LQGame,
    affine: bool,
    terminal: tuple[np.ndarray, np.ndarray] | None,
    max_condition: float,
    every_stage: bool,
) -> FeedbackGains | None:
    """:func:`feedback_nash_gains_batch` (``exact_condition=False``) by the compiled kernel
    :func:`_riccati_loops`, or ``None`` where a game needs what only the NumPy path does (a condition
    bound above ``max_condition``, so the exact condition number and maybe regularisation; a singular or
    non-finite system; a non-finite value Hessian): the caller then runs the NumPy path on the whole batch,
    which gives the same numbers, regularisation and errors as without the kernel."""
    m, n_players, k_max = lq.R.shape
    n = lq.A.shape[-1]
    if affine and (lq.q is None or lq.r is None):
        raise ValueError("affine=True needs the gradients lq.q and lq.r")
    if terminal is not None:
        Z0 = np.ascontiguousarray(terminal[0], dtype=float)
        zeta0 = np.ascontiguousarray(terminal[1], dtype=float)
    else:
        Z0 = np.ascontiguousarray(lq.Q[:, :, k_max])
        zeta0 = np.ascontiguousarray(lq.q[:, :, k_max]) if affine else np.zeros((m, n_players, n))
    # step-major and contiguous (no copies for what lq_approximation_batch gives): one compiled signature
    A = np.ascontiguousarray(lq.A.transpose(1, 0, 2, 3))
    B = np.ascontiguousarray(lq.B.transpose(1, 0, 2, 3))
    Q = np.ascontiguousarray(lq.Q.transpose(2, 0, 1, 3, 4))
    R = np.ascontiguousarray(lq.R, dtype=float)
    q = np.ascontiguousarray(lq.q.transpose(2, 0, 1, 3)) if affine else np.zeros((1, 1, 1, 1))
    r = np.ascontiguousarray(lq.r, dtype=float) if affine else np.zeros((1, 1, 1))
    stages = k_max if every_stage else 1
    P = np.empty((m, stages, n_players, n))
    Z = np.empty((m, n_players, stages + every_stage, n, n))
    zeta = np.zeros((m, n_players, stages + every_stage, n))
    alpha = np.zeros((m, k_max, n_players))
    worst = np.zeros(m)
    ok = _riccati_kernel(A, B, Q, R, q, r, Z0, zeta0, affine, every_stage, max_condition, P, Z, zeta, alpha, worst)
    if not ok:
        return None
    empty = tuple(() for _ in range(m))
    return FeedbackGains(
        P=P, Z=Z, alpha=alpha, zeta=zeta, regularised=empty, mu=empty, max_condition=worst, wall_time=0.0
    )


def _riccati_step_loops(
    Ak, Bt, Qk, qk, Rk, rk, Zc, zc, affine, max_condition, Pk, S, work, rhs, BZ, F, beta, W, zb, T, znew, cols, count, H
):
    """One step ``k`` of the coupled Riccati recursion of :func:`feedback_nash_gains_batch` (``exact_condition=False``)
    for one game, as loops (compiled: :data:`_riccati_step_one`): from ``Z_{k+1}``, ``ζ_{k+1}`` in ``Zc``
    ``(N, n, n)``, ``zc`` ``(N, n)`` (overwritten with ``Z_k``, ``ζ_k``) and the stage's ``A_k`` ``(n, n)``,
    ``Bt`` ``(N, n)`` (row ``j`` is ``B_k^j``), ``Q_k`` ``(N, n, n)``, ``q_k`` ``(N, n)`` (read if ``affine``),
    ``R_k``, ``r_k`` ``(N,)``; writes ``Pk`` ``(N, n+1)`` ``[P_k^i | α_k^i]`` and returns the condition bound
    ``‖S‖_F ‖S⁻¹‖_F`` of the coupled system, or −1 where the NumPy path must take the step (a bound above
    ``max_condition``, a singular or non-finite system, a non-finite value Hessian). The rest are scratch
    (:func:`_riccati_scratch`); ``Zc`` must be C-contiguous (its players are stacked into one product).

    ``S⁻¹`` by Gauss-Jordan elimination with partial pivoting; the products with ``B_k`` and ``A_k`` skip their
    exact zeros (``B_k`` has a column per player, ``A_k`` is block diagonal). ``F_kᵀ Z_{k+1}^i F_k`` of every player
    takes two BLAS products a step (``Z_{k+1}^i F_k`` stacked, then ``F_kᵀ`` times them side by side: the same
    sums as one product per player), symmetrised as in the NumPy path: the same numbers to round-off."""
    n_players, n = Bt.shape
    # the nonzero columns of each row of A_k
    for c in range(n):
        count[c] = 0
        for b in range(n):
            if Ak[c, b] != 0.0:
                cols[c, count[c]] = b
                count[c] += 1
    # S[i, j] = B_k^iᵀ Z_{k+1}^i B_k^j (+ R_k^i on the diagonal), rhs = [B_k^iᵀ Z_{k+1}^i A_k | B_k^iᵀ ζ + r]
    for i in range(n_players):
        for c in range(n):
            BZ[i, c] = 0.0
        for a in range(n):
            ba = Bt[i, a]
            if ba != 0.0:
                for c in range(n):
                    BZ[i, c] += ba * Zc[i, a, c]
        for j in range(n_players):
            acc = 0.0
            for c in range(n):
                acc += BZ[i, c] * Bt[j, c]
            S[i, j] = acc
        S[i, i] += Rk[i]
        for b in range(n + 1):
            rhs[i, b] = 0.0
        for c in range(n):
            bz = BZ[i, c]
            for e in range(count[c]):
                b = cols[c, e]
                rhs[i, b] += bz * Ak[c, b]
        if affine:
            acc = 0.0
            for a in range(n):
                acc += Bt[i, a] * zc[i, a]
            rhs[i, n] = acc + rk[i]
    # S⁻¹ by Gauss-Jordan elimination with partial pivoting on [S | I]
    norm_s = 0.0
    for i in range(n_players):
        for j in range(n_players):
            if not np.isfinite(S[i, j]):
                return -1.0
            norm_s += S[i, j] * S[i, j]
            work[i, j] = S[i, j]
            work[i, n_players + j] = 1.0 if i == j else 0.0
    for col in range(n_players):
        pivot = col
        for i in range(col + 1, n_players):
            if abs(work[i, col]) > abs(work[pivot, col]):
                pivot = i
        if work[pivot, col] == 0.0:
            return -1.0
        if pivot != col:
            for j in range(2 * n_players):
                tmp = work[col, j]
                work[col, j] = work[pivot, j]
                work[pivot, j] = tmp
        inv_p = 1.0 / work[col, col]
        for j in range(2 * n_players):
            work[col, j] *= inv_p
        for i in range(n_players):
            if i != col:
                f = work[i, col]
                if f != 0.0:
                    for j in range(2 * n_players):
                        work[i, j] -= f * work[col, j]
    norm_inv = 0.0
    for i in range(n_players):
        for j in range(n_players):
            norm_inv += work[i, n_players + j] * work[i, n_players + j]
    cond = np.sqrt(norm_s * norm_inv)
    if not cond <= max_condition:
        return -1.0  # the NumPy path takes the exact condition number and may regularise
    for i in range(n_players):
        for b in range(n + 1):
            Pk[i, b] = 0.0
        for j in range(n_players):
            s_inv = work[i, n_players + j]
            for b in range(n + 1):
                Pk[i, b] += s_inv * rhs[j, b]
    # F_k = A_k − Σ_j B_k^j P_k^j, β_k = −Σ_j B_k^j α_k^j, and the nonzero columns of each row of F_k
    for a in range(n):
        for b in range(n):
            F[a, b] = Ak[a, b]
        beta[a] = 0.0
    for j in range(n_players):
        for a in range(n):
            bj = Bt[j, a]
            if bj != 0.0:
                for b in range(n):
                    F[a, b] -= bj * Pk[j, b]
                beta[a] -= bj * Pk[j, n]
    # every player's W_i = Z_{k+1}^i F_k and Z_{k+1}^i β_k in one product each (Zc stacked (N·n, n)), then
    # F_kᵀ [W_1 … W_N] in one: four small BLAS calls a step instead of 3N (their overhead is most of their cost)
    stacked = Zc.reshape((n_players * n, n))
    np.dot(stacked, F, W)
    np.dot(stacked, beta, zb)
    for i in range(n_players):
        for a in range(n):
            for b in range(n):
                H[a, i * n + b] = W[i * n + a, b]
    np.dot(F.T, H, T)
    if affine:
        # ζ_k^i = F_kᵀ (ζ_{k+1}^i + Z_{k+1}^i β_k) + P_k^iᵀ (R_k^i α_k^i − r_k^i) + q_k^i, every player's F_kᵀ v_i
        # in one product (the rows v_i in BZ, free by now)
        for i in range(n_players):
            for c in range(n):
                BZ[i, c] = zc[i, c] + zb[i * n + c]
        np.dot(BZ, F, znew)
        for i in range(n_players):
            g = Rk[i] * Pk[i, n] - rk[i]
            for b in range(n):
                zc[i, b] = znew[i, b] + (Pk[i, b] * g + qk[i, b])
    for i in range(n_players):
        o = i * n
        # Z_k^i = F_kᵀ Z_{k+1}^i F_k + P_k^iᵀ R_k^i P_k^i + Q_k^i, symmetrised
        rr = Rk[i]
        total = 0.0  # finite iff every new entry is (a sum that overflows only sends the step to the NumPy path)
        for a in range(n):
            pa = rr * Pk[i, a]
            for b in range(a, n):
                v = 0.5 * (T[a, o + b] + T[b, o + a]) + pa * Pk[i, b]
                Zc[i, a, b] = v + Qk[i, a, b]
                Zc[i, b, a] = v + Qk[i, b, a]
                total += Zc[i, a, b] + Zc[i, b, a]
        if not np.isfinite(total):
            return -1.0
    return cond


_riccati_step_kernel = jit.kernel(_riccati_step_loops, inline=True)
_riccati_step_one = _riccati_step_kernel if _riccati_step_kernel is not None else _riccati_step_loops


def _riccati_scratch(n_players, n):
    """The scratch arrays of :func:`_riccati_step_loops` (after ``Pk``) for ``N`` players and ``n`` states: ``S``
    ``(N, N)``, ``work`` ``(N, 2N)``, ``rhs`` ``(N, n+1)``, ``BZ`` ``(N, n)``, ``F`` ``(n, n)``, ``beta`` ``(n,)``,
    ``W`` ``(N·n, n)``, ``zb`` ``(N·n,)``, ``T`` ``(n, N·n)``, ``znew`` ``(N, n)``, ``cols`` ``(n, n)`` and ``count``
    ``(n,)`` int, ``H`` ``(n, N·n)``."""
    return (
        np.empty((n_players, n_players)),
        np.empty((n_players, 2 * n_players)),
        np.empty((n_players, n + 1)),
        np.empty((n_players, n)),
        np.empty((n, n)),
        np.empty(n),
        np.empty((n_players * n, n)),
        np.empty(n_players * n),
        np.empty((n, n_players * n)),
        np.empty((n_players, n)),
        np.empty((n, n), dtype=np.int64),
        np.empty(n, dtype=np.int64),
        np.empty((n, n_players * n)),
    )


_riccati_scratch_kernel = jit.kernel(_riccati_scratch)
_riccati_scratch_one = _riccati_scratch_kernel if _riccati_scratch_kernel is not None else _riccati_scratch


def _store_stage(s, w, Pk, Zc, zc, P, Z, zeta, with_gains):
    """Keep game ``w``'s value Hessians ``Zc`` and affine terms ``zc`` as stage ``s`` of ``Z``, ``zeta`` and
    (``with_gains``) its gains ``Pk[:, :n]`` as stage ``s`` of ``P``."""
    n_players, n1 = Pk.shape
    n = n1 - 1
    for i in range(n_players):
        for b in range(n):
            if with_gains:
                P[w, s, i, b] = Pk[i, b]
            zeta[w, i, s, b] = zc[i, b]
            for a in range(n):
                Z[w, i, s, a, b] = Zc[i, a, b]


_store_stage_kernel = jit.kernel(_store_stage, inline=True)
_store_stage_one = _store_stage_kernel if _store_stage_kernel is not None else _store_stage


def _riccati_loops(A, B, Q, R, q, r, Z0, zeta0, affine, every_stage, max_condition, P, Z, zeta, alpha, worst):
    """The coupled Riccati recursion of :func:`feedback_nash_gains_batch` (``exact_condition=False``) as
    plain loops, world by world and step by step (:func:`_riccati_step_loops`; numba compiles it:
    :data:`_riccati_kernel`), on step-major ``A`` ``(K, M, n, n)``, ``B`` ``(K, M, n, N)``, ``Q`` ``(K+1, M, N, n, n)``,
    ``q`` ``(K+1, M, N, n)`` and ``R``, ``r`` ``(M, N, K)``. Writes ``P`` ``(M, S, N, n)``,
    ``Z`` ``(M, N, S', n, n)``, ``zeta`` ``(M, N, S', n)``, ``alpha`` ``(M, K, N)`` and ``worst`` ``(M,)``
    (``S`` = ``K`` or 1, ``S'`` = ``S + every_stage``); returns ``False``, leaving the outputs partial, as
    soon as a game needs the NumPy path (see :func:`_compiled_gains`)."""
    m, n_players, k_max = R.shape
    n = A.shape[-1]
    Pk = np.empty((n_players, n + 1))
    S, work, rhs, BZ, F, beta, W, zb, T, znew, cols, count, H = _riccati_scratch_one(n_players, n)
    Bt = np.empty((n_players, n))  # B_k transposed: row j is B_k^j
    Rk = np.empty(n_players)
    rk = np.zeros(n_players)
    Zc = np.empty((n_players, n, n))  # Z_{k+1}, then Z_k
    zc = np.empty((n_players, n))  # ζ_{k+1}, then ζ_k
    for w in range(m):
        for i in range(n_players):
            for a in range(n):
                zc[i, a] = zeta0[w, i, a]
                for b in range(n):
                    Zc[i, a, b] = Z0[w, i, a, b]
        if every_stage:
            _store_stage_one(k_max, w, Pk, Zc, zc, P, Z, zeta, False)
        cond_max = 0.0
        for k in range(k_max - 1, -1, -1):
            for a in range(n):
                for j in range(n_players):
                    Bt[j, a] = B[k, w, a, j]
            for i in range(n_players):
                Rk[i] = R[w, i, k]
                if affine:
                    rk[i] = r[w, i, k]
            qk = q[k, w] if affine else q[0, 0]
            cond = _riccati_step_one(
                A[k, w], Bt, Q[k, w], qk, Rk, rk, Zc, zc, affine, max_condition, Pk,
                S, work, rhs, BZ, F, beta, W, zb, T, znew, cols, count, H,
            )  # fmt: skip
            if cond < 0.0:
                return False
            cond_max = max(cond_max, cond)
            for i in range(n_players):
                alpha[w, k, i] = Pk[i, n]
            if every_stage or k == 0:
                _store_stage_one(k if every_stage else 0, w, Pk, Zc, zc, P, Z, zeta, True)
        worst[w] = cond_max
    return True


_riccati_kernel = jit.kernel(_riccati_loops)


def _window_gains_loops(terms, Z0, zeta0, every_stage, max_condition, P, Z, zeta, alpha, worst):
    """:func:`window_gains_batch` as loops (numba compiles it: :data:`_window_gains_kernel`): for each world, the
    stages from the last to the first, each approximated (:func:`_lq_stage_loops`, its arguments up to
    ``use_ref``) and at once taken by the affine Riccati step (:func:`_riccati_step_loops`) from the terminal
    value ``Z0`` ``(M, N, n, n)``, ``zeta0`` ``(M, N, n)``: nothing of the LQ game is kept beyond its stage.
    Outputs as :func:`_riccati_loops`'s; ``False`` (outputs partial) where a game needs the NumPy path."""
    m, n_players, k1 = terms[2].shape  # the lane targets (M, N, K+1)
    k_max = k1 - 1
    n = 3 * n_players
    hi = np.zeros((3, 3))
    res = np.zeros(3)
    jac = np.zeros((2, 3))
    Ak = np.empty((n, n))
    Bt = np.empty((n_players, n))
    Qk = np.empty((n_players, n, n))
    qk = np.empty((n_players, n))
    Rk = np.empty(n_players)
    rk = np.empty(n_players)
    Pk = np.empty((n_players, n + 1))
    S, work, rhs, BZ, F, beta, W, zb, T, znew, cols, count, H = _riccati_scratch_one(n_players, n)
    Zc = np.empty((n_players, n, n))
    zc = np.empty((n_players, n))
    for w in range(m):
        for i in range(n_players):
            for a in range(n):
                zc[i, a] = zeta0[w, i, a]
                for b in range(n):
                    Zc[i, a, b] = Z0[w, i, a, b]
        if every_stage:
            _store_stage_one(k_max, w, Pk, Zc, zc, P, Z, zeta, False)
        cond_max = 0.0
        for k in range(k_max - 1, -1, -1):
            _lq_stage_one(terms, w, k, Ak, Bt, Qk, qk, Rk, rk, hi, res, jac)
            cond = _riccati_step_one(
                Ak, Bt, Qk, qk, Rk, rk, Zc, zc, True, max_condition, Pk,
                S, work, rhs, BZ, F, beta, W, zb, T, znew, cols, count, H,
            )  # fmt: skip
            if cond < 0.0:
                return False
            cond_max = max(cond_max, cond)
            for i in range(n_players):
                alpha[w, k, i] = Pk[i, n]
            if every_stage or k == 0:
                _store_stage_one(k if every_stage else 0, w, Pk, Zc, zc, P, Z, zeta, True)
        worst[w] = cond_max
    return True


_window_gains_kernel = jit.kernel(_window_gains_loops)


def compile_kernels() -> float:
    """Compile (or, with numba's on-disk cache, load) the kernels of this module for the argument types the
    re-linearised feedback drivers pass, on a small synthetic window; returns the seconds it took (0 without
    kernels). Kernels compile at their first call otherwise: call this before timing anything, so that the
    compilation does not land in the figures (``gtpslam speed env`` does)."""
    if _riccati_kernel is None and _lq_terms_kernel is None and _window_gains_kernel is None:
        return 0.0
    start = time.perf_counter()
    n_players, k1 = 2, 3
    x = np.zeros((1, n_players, k1, 3))
    x[0, :, :, 0] = np.arange(k1) * 5.0
    x[0, 1, :, 0] += 10.0
    x[0, 1, :, 1] = 3.5
    lq = lq_approximation_batch(
        x,
        np.zeros((1, n_players, k1 - 1)),
        x[..., 1].copy(),
        np.ones((1, n_players)),
        np.ones((1, n_players)),
        np.ones((1, n_players)),
        np.full(n_players, 25.0),
        0.2,
        1.0,
        proximity=(5.0, 2.0, 1.0),
    )
    terminal = (np.ascontiguousarray(lq.Q[:, :, -1]), np.ascontiguousarray(lq.q[:, :, -1]))
    feedback_nash_gains_batch(lq, affine=True, terminal=terminal, exact_condition=False, every_stage=False)
    window_gains_batch(
        x,
        np.zeros((1, n_players, k1 - 1)),
        x[..., 1].copy(),
        np.ones((1, n_players)),
        np.ones((1, n_players)),
        np.ones((1, n_players)),
        np.full(n_players, 25.0),
        0.2,
        1.0,
        proximity=(5.0, 2.0, 1.0),
        terminal=terminal,
        every_stage=False,
    )
    return time.perf_counter() - start
