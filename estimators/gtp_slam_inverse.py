"""GTP-SLAM with unknown objectives: each non-ego driver's objective inferred with the SLAM estimate.

GTP-SLAM (:mod:`estimators.gtp_slam`) is told every driver's objective. Here each non-ego
driver ``i`` has unknown objective parameters ``θ_i = (b_i, s_i)``: a lane offset ``b_i``
[m] added to its lane targets, and log-scales ``s_i = (s_lane, s_heading, s_control)`` of
its cost σ's (``σ_lane · e^{s_lane}``, ...), exactly what ``driver_lane_offset_std`` /
``driver_weight_std`` (``--driver-variation``) perturb in :mod:`gtpslam_env.scenario`. The
told (nominal) objective is the prior: ``b_i ~ N(0, σ_b²)``, ``s_i ~ N(0, σ_s² I)`` with
``σ_b``, ``σ_s`` the benchmark's driver-variation σ's (:data:`gtpslam_env.cli.DRIVER_VARIATION`,
options ``lane_offset_prior_std``, ``log_weight_prior_std``).

The trap. Putting ``θ`` into the estimation game's potential and minimising over it makes
the weights collapse: shrinking a weight lowers every cost. The weights therefore enter
through the *equilibrium conditions*, as in Peters, Fridovich-Keil, Rubies-Royo, Tomlin and
Stachniss, "Inferring objectives in continuous dynamic games from noise-corrupted partial
state observations" (RSS 2021): the estimate must satisfy each player's first-order
stationarity (KKT) conditions with respect to its own variables, as soft residuals next to
the measurements.

The KKT residual used here. Player ``i``'s driving-game objective is
``L^i = Σ_k w_lane (y_k − t_k − b)² + w_heading θ_k² + w_control u_k² + interactions`` (the
residuals of :mod:`gtpslam_env.game`, ``w = 1/σ²``), with the dynamics ``x_{k+1} = f(x_k, u_k)``
as constraints with multipliers ``λ_{k+1}`` (Peters et al.'s formulation; the estimation
game's stiff soft dynamics is the same condition with ``λ`` the scaled dynamics defect). Its
own variables are ``x_1 … x_K, u_0 … u_{K−1}`` (a driver does not choose its start).
Eliminating ``λ`` by the backward (costate) recursion ``λ_K = g_K``,
``λ_k = g_k + A_kᵀ λ_{k+1}`` (``g_k = ½∂L^i/∂x_k``, ``A_k, B_k`` the dynamics Jacobians of
:mod:`gtpslam_env.dynamics`) leaves one condition per control, ``w_control u_k + B_kᵀ λ_{k+1} = 0``.
Divided by ``w_control`` it is a control deviation [rad/s] (how far ``u_k`` is from the
player's best response):

    r_k(z; θ) = u_k + ρ_lane F_k^lane − ρ_lane b F_k^offset + ρ_heading F_k^heading + ρ_b F_k^interaction,

with ``ρ_lane = w_lane / w_control``, ``ρ_heading = w_heading / w_control``,
``ρ_b = 1 / w_control`` and ``F`` the costate-propagated gradients of each term at the
trajectory ``z`` (:func:`kkt_features`). For fixed ``z`` it is LINEAR in
``φ = (ρ_lane, ρ_lane b, ρ_heading, ρ_b)``, which is in one-to-one correspondence with
``θ_i``. It cannot be lowered by shrinking every weight: the control term ``u_k`` carries
the scale, and a smaller ``w_control`` makes the fixed 1/d interaction relatively stronger.

The algorithm: alternation (block coordinate descent) between

(a) the estimation game given ``θ`` — GTP-SLAM itself (:class:`estimators.gtp_slam.GTPSLAM`,
    start conditioning and the IBR certificate included) on the told game with each
    driver's objective replaced by ``θ̂_i``; and
(b) for each non-ego driver, at the trajectories ``z`` of (a), the small nonlinear least
    squares in its four parameters ``‖r(z; θ_i)/σ_kkt‖² + (b_i/σ_b)² + ‖s_i/σ_s‖²``
    (Levenberg–Marquardt in ``θ_i``; the residual is linear in ``φ(θ_i)``).

At ``z`` the equilibrium of (a) the driving-game residual ``r`` equals the measurement force
on player ``i``'s controls (divided by ``w_control``); so (b) moves ``θ_i`` until the game's
equilibrium no longer needs the measurements to pull it, i.e. until the equilibrium fits
them. The measurement fit enters through ``z``. (a)–(b) repeat until no parameter moves
more than ``tol`` prior σ, or ``iterations`` times; the estimate is step (a)'s last solve.

``σ_kkt`` (``kkt_std``; default: the player's nominal σ_control, the scale at which the
game itself weighs a control deviation) is how far a real driver's controls may be from an
exact best response.

Range: a parameter is valid while finite and within ``max_prior_sigmas`` prior σ of nominal
(so every weight stays positive and finite). If step (b) leaves that range the alternation
stops, ``θ`` stays at its last valid value (the estimate is finite), and the diagnostics say
``converged=False`` with the reason in ``extra["objective_error"]``.

Diagnostics ``extra`` (besides GTP-SLAM's, from the final solve): ``objectives`` (per
player ``{"lane_offset", "log_weights", "estimated"}``: ``log_weights`` are the log-scales of
``σ_lane, σ_heading, σ_control``; the ego's stay nominal, ``estimated`` False),
``objective_iterations``, ``objective_moves`` (per alternation, the largest parameter move
[prior σ]), ``kkt_rms`` (per player, RMS of ``r`` [rad/s] at the estimate),
``objective_converged`` and ``objective_error``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from estimators.base import Estimate, EstimatorError, OptionsEstimator, check_problem
from estimators.gtp_slam import GTPSLAM
from gtpslam_env import dynamics
from gtpslam_env import game as game_terms
from gtpslam_env.cli import DRIVER_VARIATION
from gtpslam_env.game import Game
from gtpslam_env.log import Problem

# which σ each log-weight scales, in order (the scenario's driver_weight_scales columns)
WEIGHT_TERMS = ("sigma_lane", "sigma_heading", "sigma_control")
PARAMETERS = ("lane_offset", *(f"log_{t}" for t in WEIGHT_TERMS))


def objective_game(game: Game, offsets: np.ndarray, log_scales: np.ndarray) -> Game:
    """``game`` with player ``i``'s lane targets moved by ``offsets[i]`` [m] and its
    ``σ_lane, σ_heading, σ_control`` scaled by ``exp(log_scales[i])`` ``(N, 3)``: the
    driver variation of :func:`gtpslam_env.scenario.make_scenario` with these values."""
    scales = np.exp(np.asarray(log_scales, dtype=float))
    return replace(
        game,
        lane_targets=np.asarray(game.lane_targets, dtype=float) + np.asarray(offsets, dtype=float)[:, None],
        **{name: np.asarray(getattr(game, name), dtype=float) * scales[:, c] for c, name in enumerate(WEIGHT_TERMS)},
    )


def kkt_features(game: Game, i: int, states: np.ndarray, controls: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Player ``i``'s control-normalised KKT residual ``r = u + F φ`` at ``states``/``controls``.

    Returns ``u`` ``(K,)`` and ``F`` ``(K, 4)``: per control ``u_k``, the costate-propagated
    gradient ``B_kᵀ λ_{k+1}`` (module docstring) of, in order, the lane term at unit weight
    ``(y − t)`` with ``t`` = ``game.lane_targets[i]`` (the told targets), the lane offset
    (``−1`` on ``y``), the heading term at unit weight, and the interaction terms of
    :mod:`gtpslam_env.game` (their own σ_b). ``φ = (ρ_lane, ρ_lane·b, ρ_heading, 1/w_control)``.
    """
    x = np.asarray(states[i], dtype=float)
    u = np.asarray(controls[i], dtype=float)
    horizon = u.shape[0]
    grads = np.zeros((4, horizon + 1, 3))  # ½ ∂(term)/∂x_k, world frame; row 0 (x_0) unused
    # lane and heading residuals are linear in p_y and θ (wrap' = 1): their unit-weight
    # gradients are the residuals themselves on that component
    grads[0, :, 1] = game_terms.lane_residual(x, game.lane_targets[i], 1.0)[:, 0]
    grads[1, :, 1] = -1.0
    grads[2, :, 2] = game_terms.heading_residual(x, 1.0)[:, 0]
    if game.interactions:
        for j in range(game.n_players):
            if j != i:
                r = game_terms.interaction_residual(x, states[j], game.sigma_interaction)  # (K+1, 1)
                hi, _ = game_terms.interaction_residual_jacobians(x, states[j], game.sigma_interaction)
                grads[3] += r[:, 0, None] * hi[:, 0, :]
    a, b = dynamics.step_jacobians(x[:-1], u, game.speed, game.dt)  # (K, 3, 3), (K, 3, 1)
    lam = grads[:, horizon].copy()  # λ_K = g_K
    features = np.zeros((horizon, 4))
    for k in range(horizon - 1, -1, -1):
        features[k] = lam @ b[k][:, 0]  # B_kᵀ λ_{k+1}
        if k >= 1:
            lam = grads[:, k] + lam @ a[k]  # λ_k = g_k + A_kᵀ λ_{k+1}
    return game_terms.control_residual(u, 1.0)[:, 0], features


def phi(theta: np.ndarray, sigma_nominal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``φ(θ)`` (4,) and ``∂φ/∂θ`` (4, 4) for ``θ = (b, s_lane, s_heading, s_control)`` and the
    told ``(σ_lane, σ_heading, σ_control)``: ``(ρ_lane, ρ_lane·b, ρ_heading, 1/w_control)``."""
    b, s_lane, s_head, s_ctrl = (float(v) for v in theta)
    sl, sh, sc = (float(v) for v in sigma_nominal)
    rho_l = (sc / sl) ** 2 * math.exp(2 * (s_ctrl - s_lane))
    rho_h = (sc / sh) ** 2 * math.exp(2 * (s_ctrl - s_head))
    rho_b = sc**2 * math.exp(2 * s_ctrl)
    value = np.array([rho_l, rho_l * b, rho_h, rho_b])
    jac = np.array(
        [
            [0.0, -2 * rho_l, 0.0, 2 * rho_l],
            [rho_l, -2 * rho_l * b, 0.0, 2 * rho_l * b],
            [0.0, 0.0, -2 * rho_h, 2 * rho_h],
            [0.0, 0.0, 0.0, 2 * rho_b],
        ]
    )
    return value, jac


def residual_scale(r: np.ndarray) -> float:
    """σ_kkt from the residuals ``r`` themselves: their RMS, inflated by ``√(K / K_eff)`` with
    ``K_eff = K (1 − ρ₁)/(1 + ρ₁)`` the effective count of an AR(1) sequence of lag-1
    autocorrelation ``ρ₁`` (the costate sums make neighbouring residuals strongly correlated)."""
    r = np.asarray(r, dtype=float)
    rms = float(np.sqrt(np.mean(r**2)))
    if r.size < 3 or rms == 0.0:
        return rms
    rho = float(np.clip(np.dot(r[1:], r[:-1]) / np.dot(r, r), 0.0, 0.999))
    return rms * math.sqrt((1.0 + rho) / (1.0 - rho))


@dataclass(frozen=True)
class ObjectiveFit:
    theta: np.ndarray  # (4,)
    cost: float
    kkt_std: float  # [rad/s] σ_kkt used
    kkt_rms: float  # [rad/s] RMS of the KKT residual at theta
    iterations: int


def fit_objective(
    u: np.ndarray,
    features: np.ndarray,
    sigma_nominal: np.ndarray,
    prior_std: np.ndarray,
    theta0: np.ndarray,
    kkt_std: float | None = None,
    max_iterations: int = 50,
) -> ObjectiveFit:
    """Step (b) for one driver: minimise ``‖(u + F φ(θ))/σ_kkt‖² + ‖θ/prior_std‖²`` by
    Levenberg–Marquardt from ``theta0`` (4 parameters). ``kkt_std`` None: :func:`residual_scale`
    of the residual at ``theta0``. Never raises; may return a non-finite ``θ`` (the caller
    diagnoses it)."""
    mask = np.all(np.isfinite(features), axis=1) & np.isfinite(u)
    u, features = u[mask], features[mask]
    if kkt_std is None:
        kkt_std = residual_scale(u + features @ phi(theta0, sigma_nominal)[0])
    if not (math.isfinite(kkt_std) and kkt_std > 0):
        return ObjectiveFit(np.array(theta0, dtype=float), float("nan"), float(kkt_std), float("nan"), 0)

    def residual(theta):
        value, jac = phi(theta, sigma_nominal)
        r = np.concatenate([(u + features @ value) / kkt_std, theta / prior_std])
        return r, np.vstack([features @ jac / kkt_std, np.diag(1.0 / prior_std)])

    theta = np.array(theta0, dtype=float)
    r, j = residual(theta)
    cost = float(r @ r)
    lam = 1e-3
    iterations = 0
    while iterations < max_iterations and lam <= 1e10:
        iterations += 1
        h = j.T @ j
        step = np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), -(j.T @ r))
        cand = theta + step
        try:
            r_c, j_c = residual(cand)
            cost_c = float(r_c @ r_c)
        except OverflowError:
            cost_c = math.inf
        if math.isfinite(cost_c) and cost_c < cost:
            done = cost - cost_c <= 1e-10 * cost or np.max(np.abs(step) / prior_std) < 1e-6
            theta, r, j, cost = cand, r_c, j_c, cost_c
            lam = max(lam / 10.0, 1e-9)
            if done:
                break
        else:
            lam *= 10.0
    kkt = u + features @ phi(theta, sigma_nominal)[0]
    return ObjectiveFit(theta, cost, float(kkt_std), float(np.sqrt(np.mean(kkt**2))), iterations)


@dataclass(frozen=True)
class GTPSLAMInverseOptions:
    iterations: int = 2  # at most this many (a)–(b) alternations (then one last solve (a))
    tol: float = 0.05  # [prior σ] stop when no parameter moves more than this in a step (b)
    kkt_std: float | None = None  # [rad/s] σ of the KKT residual; None: from the residuals (residual_scale)
    lane_offset_prior_std: float = DRIVER_VARIATION["driver_lane_offset_std"]  # [m]
    log_weight_prior_std: float = DRIVER_VARIATION["driver_weight_std"]
    max_prior_sigmas: float = 6.0  # a parameter further than this from nominal [prior σ] is out of range
    players: Literal["others", "all"] = "others"  # whose objectives are inferred (the ego's too with "all")
    init: Literal["potential", "cold"] = "potential"  # step (a)'s GTP-SLAM options
    starts: Literal["conditional", "value", "free"] = "conditional"
    max_iterations: int = 100  # per LM solve of step (a)

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.max_iterations < 1:
            raise ValueError(f"iterations and max_iterations must be >= 1, got {self}")
        for name in ("tol", "lane_offset_prior_std", "log_weight_prior_std", "max_prior_sigmas"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value!r} is invalid: expected a finite number > 0")
        if self.kkt_std is not None and not (math.isfinite(self.kkt_std) and self.kkt_std > 0):
            raise ValueError(f"kkt_std = {self.kkt_std!r} is invalid: expected None or a finite number > 0")


class GTPSLAMInverse(OptionsEstimator):
    """GTP-SLAM that infers each non-ego driver's objective (lane offset and log-scale weights)
    from the KKT residuals of its equilibrium conditions (see the module docstring).

    Options: ``iterations``/``tol`` (the (a)–(b) alternation), ``kkt_std`` (σ of the
    control-normalised KKT residual [rad/s]; None: the player's nominal σ_control),
    ``lane_offset_prior_std`` [m] and ``log_weight_prior_std`` (the prior; defaults: the
    benchmark's ``--driver-variation``), ``max_prior_sigmas`` (the valid range),
    ``players`` (``"others"``: the non-ego drivers; ``"all"``: the ego's own objective too),
    and ``init``/``starts``/``max_iterations`` passed to each GTP-SLAM solve.
    """

    name = "gtp-slam-inverse"
    Options = GTPSLAMInverseOptions

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        o = self._options
        start = time.perf_counter()
        game = problem.game
        n = problem.n_players
        sigma_nominal = np.stack([np.asarray(getattr(game, t), dtype=float) for t in WEIGHT_TERMS], axis=1)
        if not np.all(np.isfinite(sigma_nominal) & (sigma_nominal > 0)):
            raise EstimatorError(f"estimator {self.name!r}: the told game holds a non-positive or non-finite cost σ")
        inferred = [i for i in range(n) if o.players == "all" or i != problem.observer]
        prior_std = np.array([o.lane_offset_prior_std] + [o.log_weight_prior_std] * 3)
        theta = np.zeros((n, 4))
        solver = GTPSLAM(init=o.init, starts=o.starts, max_iterations=o.max_iterations)
        moves: list[float] = []
        error = ""
        converged_theta = False
        kkt_std = [float("nan")] * n
        estimate = solver.estimate(replace(problem, game=objective_game(game, theta[:, 0], theta[:, 1:])))
        for _ in range(o.iterations):
            new = theta.copy()
            for i in inferred:
                u, features = kkt_features(game, i, estimate.states, estimate.controls)
                fit = fit_objective(u, features, sigma_nominal[i], prior_std, theta[i], o.kkt_std)
                new[i], kkt_std[i] = fit.theta, fit.kkt_std
            bad = ~np.all(np.isfinite(new), axis=1) | np.any(np.abs(new) > o.max_prior_sigmas * prior_std, axis=1)
            if np.any(bad):
                i = int(np.flatnonzero(bad)[0])
                error = (
                    f"driver {i}'s objective left its valid range (finite, within {o.max_prior_sigmas:g} prior σ "
                    f"of nominal, so every weight positive): {dict(zip(PARAMETERS, new[i].tolist(), strict=True))}; "
                    "kept the last valid objectives"
                )
                break
            moves.append(float(np.max(np.abs(new - theta) / prior_std)))
            theta = new
            estimate = solver.estimate(replace(problem, game=objective_game(game, theta[:, 0], theta[:, 1:])))
            if moves[-1] < o.tol:
                converged_theta = True
                break
        kkt_rms = [float("nan")] * n
        for i in inferred:  # the KKT residual at the estimate
            u, features = kkt_features(game, i, estimate.states, estimate.controls)
            kkt_rms[i] = float(np.sqrt(np.mean((u + features @ phi(theta[i], sigma_nominal[i])[0]) ** 2)))
        d = estimate.diagnostics
        objectives = [
            {
                "lane_offset": float(theta[i, 0]),
                "log_weights": [float(v) for v in theta[i, 1:]],
                "estimated": i in inferred,
            }
            for i in range(n)
        ]
        extra = {
            **d.extra,
            "objectives": objectives,
            "objective_iterations": len(moves) + (1 if error else 0),
            "objective_moves": moves,
            "kkt_rms": kkt_rms,
            "kkt_std": kkt_std,
            "objective_converged": bool(converged_theta and not error),
            "objective_error": error,
        }
        diagnostics = replace(
            d,
            converged=bool(d.converged and not error),
            wall_time=time.perf_counter() - start,
            extra=extra,
        )
        return Estimate(estimate.states, estimate.controls, estimate.landmarks, diagnostics).check(problem)
