"""GTP-SLAM with unknown objectives: each non-ego driver's objective inferred with the SLAM estimate.

GTP-SLAM (:mod:`estimators.gtp_slam`) is told every driver's objective. Here each non-ego
driver ``i`` has unknown objective parameters ``θ_i = (b_i, s_i)``: a lane offset ``b_i``
[m] added to its lane targets, and log-scales ``s_i = (s_lane, s_heading, s_control)`` of
its cost σ's (``σ_lane · e^{s_lane}``, ...), exactly what ``driver_lane_offset_std`` /
``driver_weight_std`` (``--driver-variation``) perturb in :mod:`gtpslam_env.scenario`. The
told (nominal) objective is the prior: ``b_i ~ N(0, σ_b²)``, ``s_i ~ N(0, σ_s² I)`` with
``σ_b``, ``σ_s`` the benchmark's driver-variation σ's (:data:`gtpslam_env.benchmark.presets.DRIVER_VARIATION`;
options ``lane_offset_prior_std``, ``log_weight_prior_std``).

The trap. Putting ``θ`` into the estimation game's potential and minimising over it makes
the weights collapse: shrinking a weight lowers every cost. Here ``θ`` never enters a cost
that is minimised over it: it enters only through the drivers' *equilibrium conditions*,
following Peters, Fridovich-Keil, Rubies-Royo, Tomlin and Stachniss, "Inferring objectives
in continuous dynamic games from noise-corrupted partial state measurements" (RSS 2021):
minimise the observation error over ``θ`` and trajectories that satisfy each player's
first-order (KKT) stationarity conditions for ``θ``. Their formulation is the constrained one
(the KKT conditions hold exactly) and so is this one; it adds the world's process noise,
which the benchmark's drivers do not correct.

Why not the soft KKT residuals at the estimate. The benchmark's drivers replay their Nash
plan open loop while the process noise (σ_θ 1e-4 rad per step) integrates to ~0.6 m of
lateral drift over the horizon, more than the offsets (σ 0.3 m). Measured (σ = 0.3,
driver variation on): on seeds 101 and 102 the stationarity residual of the *true*
trajectories with the *true* objectives (the costate-eliminated ``∇_u L^i / w_control``) has
an RMS of 0.09–6 rad/s per driver, against σ_control = 0.03; on seeds 101–103 the mean
lateral offset of the true trajectory from its nominal target differs from ``b`` by up to
0.6 m; and fitting ``θ`` to those residuals (alternating with GTP-SLAM) gave lane offsets
further from the truth than the prior on seeds 101–103. The drift has to be modelled as
noise, not read as the drivers' choice.

The formulation: for driver ``i``, with the others' plans and every start held,

    min_θi  ‖r_returns(x)‖² + ‖w(x, u*(θ))‖² + ‖x_0 prior‖²  +  (b_i/σ_b)² + ‖s_i/σ_s‖²,
            x = argmin of the same returns/defect/prior terms with u = u*(θ_i) (a smoother),

where ``u*(θ_i)`` are the controls of driver ``i``'s plan: its best response in the drivers'
game with objective ``θ_i`` and the drivers' planning dynamics σ (an exact solution of its
stationarity conditions ``∇_{z_i} L^i(z; θ_i) = 0``; :func:`plan_fit_residuals`), and ``x`` the
trajectory those controls produce under the process noise ``w`` (the defects of the told
dynamics σ, which include the process noise) that best explains the ego's returns of it.
The weights' common scale, unidentifiable from one driver's behaviour alone, is fixed by the
fixed interaction and dynamics terms and the prior. Solved by Levenberg–Marquardt in the four
parameters with forward-difference Jacobians (:func:`fit_objective`).

The algorithm: (a) GTP-SLAM with the drivers' lane-tracking terms off (``first_solve=
"free-lanes"``, the default; ``"nominal"``: told the nominal objectives); the drivers' joint
plan from its estimated starts (the potential minimiser of the drivers' game, nominal
objectives); (b) each driver's fit above, against the others' plans; (c) GTP-SLAM told the
fitted objectives — the estimate. ``iterations`` > 1 repeats (b)–(c) from (c)'s estimate
(until no parameter moves more than ``tol`` prior σ). A driver the ego never sensed keeps
the prior (nominal) objective.

Why (a) frees the drivers' lanes. Every return of a driver is relative to the ego, so what a
fit can learn of the offsets is their position relative to the ego's estimate; the absolute
lateral reference they share has to come from the ego's estimate. Told the nominal lanes,
that estimate is itself pulled towards them (hundreds of lane terms, σ_lane 1 m), so a fit
against it learns offsets shrunk towards nominal, and the final solve, told them, keeps the
error. Measured on the 20 benchmark episodes at σ 0.5 with ``--driver-variation``
(``python examples/diagnostics/objective_gain.py --noise 0.5 --runs 20 --first-solve nominal``):
the inverse with a nominal first solve gets 0.240 m median vehicle RMSE (GTP-SLAM told the
nominal objectives 0.236 m, the oracle 0.215 m); removing only the offsets' error shared by an
episode's drivers (RMS 0.089 m) brings it to 0.211 m, removing only the rest (RMS 0.125 m) to
0.236 m. With the lanes free in (a), nothing in the estimate the offsets are fitted against
assumes them: the shared error falls to 0.077 m and the median to 0.214 m. A joint fit of
the offsets with every trajectory (one smoother of the ego, the drivers and the map under the
plans) was tried and did not help (lane-offset RMSE 0.215 against 0.202 m on 3 episodes), nor
did the offsets as variables of the potential (0.43 m: the lane term reads the open-loop drift
as offset), nor freeing the ego's own lanes too (shared error 0.19 m: the ego's own objective
is the best lateral reference it has).

The ego's own objective is not inferred: the ego knows the plan it drives, and the problem
tells it its own objective (:class:`gtpslam_env.log.Problem`), as it tells it its own start.

Range: a parameter is valid while finite and within ``max_prior_sigmas`` prior σ of nominal
(so every weight is positive and finite). If step (b) leaves that range the alternation
stops, ``θ`` stays at its last valid value (the estimate is GTP-SLAM's at it, finite), and
the diagnostics say ``converged=False`` with the reason in ``extra["objective_error"]``.

Diagnostics ``extra`` (besides GTP-SLAM's, from the final solve): ``objectives`` (per
player ``{"lane_offset", "log_weights", "estimated"}``: ``log_weights`` are the log-scales of
``σ_lane, σ_heading, σ_control``; the ego's stay its told (its own) objective, ``estimated`` False),
``objective_iterations``, ``objective_moves`` (per alternation, the largest parameter move
[prior σ]), ``objective_converged`` (the last move was below ``tol``; ``None`` when the
single fit of ``iterations=1``, the default, moved θ: nothing then tests convergence), ``objective_error``
and ``plan_fits`` (evaluations of :func:`plan_fit_residuals`, two best responses each, not
in ``lm_iterations``, which counts the GTP-SLAM solves and the joint plans; ``ibr_rounds``
sums the GTP-SLAM solves').
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from estimators.base import Estimate, EstimatorError, OptionsEstimator, check_problem
from estimators.estimation_game import resolve_start_method
from estimators.gtp_slam import GTPSLAM
from estimators.plan_deviation import check_model_options
from gtpslam_env import game as game_terms
from gtpslam_env.benchmark.presets import DRIVER_VARIATION
from gtpslam_env.config import default_config
from gtpslam_env.game import WEIGHT_FIELDS, Game, Measurements, with_objectives
from gtpslam_env.measurements import OdometryReturns
from gtpslam_env.problem import Problem
from gtpslam_env.solver import LMOptions, best_response, solve_potential
from gtpslam_env.solver.starts import held_starts

# θ_i: the lane offset, then the log-scales of the σ's in game.WEIGHT_FIELDS (the scenario's driver_weight_scales)
PARAMETERS = ("lane_offset", *(f"log_{t}" for t in WEIGHT_FIELDS))
FD_STEPS = np.array([1e-3, 1e-3, 1e-3, 1e-3])  # forward-difference steps of (b [m], s_lane, s_heading, s_control)
HOLD_STD = 1e-4  # [rad/s] σ of the factors holding a driver's controls at its plan in the smoother
FREE_STD = 1e6  # σ of the objective terms switched off in tracking_game


def plan_game(game: Game, theta: np.ndarray, starts: np.ndarray, plan_dynamics_std: np.ndarray) -> Game:
    """The game the drivers plan in: ``game``'s objectives moved by ``theta`` ``(N, 4)``, the
    drivers' planning dynamics σ ``plan_dynamics_std`` (not the estimator's, which adds the
    process noise) and every start held at ``starts`` ``(N, 3)``."""
    moved = with_objectives(game, theta[:, 0], theta[:, 1:])
    return held_starts(replace(moved, sigma_dynamics=np.asarray(plan_dynamics_std, dtype=float)), starts)


def planning_dynamics_std(problem: Problem, option: tuple[float, float, float] | None) -> np.ndarray:
    """The dynamics σ ``(3,)`` the drivers planned with: the option ``plan_dynamics_std`` if given,
    else what the problem tells (:attr:`~gtpslam_env.problem.Problem.planning_dynamics_std`, the
    episode's config ``sigma_dynamics``), else the config default. Step (a)'s plan-deviation
    solve reads the same problem field (:func:`estimators.plan_deviation.solve_plan_deviation`)."""
    if option is not None:
        return np.asarray(option, dtype=float)
    if problem.planning_dynamics_std is not None:
        return np.asarray(problem.planning_dynamics_std, dtype=float)
    return np.asarray(default_config()["sigma_dynamics"], dtype=float)


FIRST_SOLVES = ("free-lanes", "nominal")


def first_solve_game(game: Game, inferred: list[int], first_solve: str) -> Game:
    """Step (a)'s game, the estimate the objectives are fitted against: with ``"free-lanes"``
    the ``inferred`` drivers' lane-tracking terms are off (σ_lane :data:`FREE_STD`), as their
    offsets are what is unknown; ``"nominal"``: ``game`` as told."""
    if first_solve == "nominal":
        return game
    sigma_lane = np.array(game.sigma_lane, dtype=float)
    sigma_lane[inferred] = FREE_STD
    return replace(game, sigma_lane=sigma_lane)


def tracking_game(game: Game) -> Game:
    """``game`` with the objective terms switched off (σ_lane, σ_heading, σ_control
    :data:`FREE_STD`, no interactions): left are the start priors and the dynamics with the
    told σ, the process-noise model. With a player's controls held at its plan it is the
    smoother of :func:`plan_fit_residuals`."""
    free = np.full(game.n_players, FREE_STD)
    return replace(game, sigma_lane=free, sigma_heading=free, sigma_control=free.copy(), interactions=False)


@dataclass(frozen=True)
class PlanFit:
    """:func:`plan_fit_residuals`'s result: the whitened residuals (returns, dynamics defects,
    start prior, the held controls) and the plan and smoothed arrays (warm starts)."""

    residuals: np.ndarray
    plan: tuple[np.ndarray, np.ndarray]
    smoothed: tuple[np.ndarray, np.ndarray]


def plan_fit_residuals(
    i: int,
    game: Game,
    theta: np.ndarray,
    starts: np.ndarray,
    plan: tuple[np.ndarray, np.ndarray],
    smoothed: tuple[np.ndarray, np.ndarray, np.ndarray | None],
    measurements: Measurements,
    plan_dynamics_std: np.ndarray,
    lm: LMOptions,
) -> PlanFit:
    """Driver ``i``'s fit residuals for objectives ``theta`` ``(N, 4)``.

    (1) Its plan: its best response in :func:`plan_game` (from ``starts``) to the others'
    planned trajectories ``plan`` — a trajectory that satisfies its stationarity (KKT)
    conditions exactly. (2) The world drives those controls through the process noise: the
    trajectory that best explains the ``measurements`` of it (the ego's returns of it) given the plan's controls
    (held by odometry factors of σ :data:`HOLD_STD`) and the told dynamics σ, from its start
    prior (:func:`tracking_game`). Returns that smoother's whitened residuals
    (:func:`gtpslam_env.game.player_residuals`), warm-started from ``smoothed``
    ``(states, controls, landmarks)``.
    """
    br = best_response(i, plan_game(game, theta, starts, plan_dynamics_std), plan[0], plan[1], lm_options=lm)
    u = br.controls[i]
    k = u.shape[0]
    od = measurements.odometry
    held = OdometryReturns(
        np.concatenate([od.step, np.arange(k)]),
        np.concatenate([od.observer, np.full(k, i)]),
        np.concatenate([od.values, u]),
        np.concatenate([od.std, np.full(k, HOLD_STD)]),
    )
    measurements = replace(measurements, odometry=held)
    tracking = tracking_game(game)
    controls = np.array(smoothed[1], dtype=float)
    controls[i] = u
    sm = best_response(i, tracking, smoothed[0], controls, smoothed[2], measurements, lm_options=lm)
    r = game_terms.player_residuals(
        i, sm.states, sm.controls, tracking, landmarks=sm.landmarks, measurements=measurements
    )
    return PlanFit(r, (br.states, br.controls), (sm.states, sm.controls, sm.landmarks))


@dataclass(frozen=True)
class ObjectiveFit:
    theta: np.ndarray  # (4,) the driver's fitted (b, s_lane, s_heading, s_control)
    cost: float
    evaluations: int  # plan fits run
    smoothed: tuple[np.ndarray, np.ndarray, np.ndarray | None]


def fit_objective(
    i: int,
    game: Game,
    theta: np.ndarray,
    starts: np.ndarray,
    plan: tuple[np.ndarray, np.ndarray],
    smoothed: tuple[np.ndarray, np.ndarray, np.ndarray | None],
    measurements: Measurements,
    prior_std: np.ndarray,
    plan_dynamics_std: np.ndarray,
    lm: LMOptions,
    iterations: int = 2,
) -> ObjectiveFit:
    """Step (b) for driver ``i``: minimise ``‖plan_fit_residuals(θ)‖² + ‖θ_i/prior_std‖²`` over its
    four parameters ``θ_i = theta[i]`` (the others' held) by Levenberg–Marquardt with
    forward-difference Jacobians (steps :data:`FD_STEPS`), at most ``iterations`` Jacobians.
    Never raises; the caller checks the range of the result."""

    def evaluate(t_i, warm_plan, warm_smoothed):
        full = np.array(theta, dtype=float)
        full[i] = t_i
        fit = plan_fit_residuals(i, game, full, starts, warm_plan, warm_smoothed, measurements, plan_dynamics_std, lm)
        return np.concatenate([fit.residuals, t_i / prior_std]), fit

    t = np.array(theta[i], dtype=float)
    r, fit = evaluate(t, plan, smoothed)
    cost = float(r @ r)
    evaluations = 1
    lam = 1e-2
    for _ in range(iterations):
        jac = np.empty((r.size, 4))
        for c in range(4):
            tc = t.copy()
            tc[c] += FD_STEPS[c]
            jac[:, c] = (evaluate(tc, fit.plan, fit.smoothed)[0] - r) / FD_STEPS[c]
            evaluations += 1
        h, g = jac.T @ jac, jac.T @ r
        accepted = False
        while lam <= 1e6:
            step = np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), -g)
            cand = t + step
            if not np.all(np.isfinite(cand)):
                lam *= 10.0
                continue
            r_c, fit_c = evaluate(cand, fit.plan, fit.smoothed)
            evaluations += 1
            cost_c = float(r_c @ r_c)
            if math.isfinite(cost_c) and cost_c < cost:
                accepted = True
                small = bool(np.max(np.abs(step) / prior_std) < 1e-3)
                t, r, cost, fit = cand, r_c, cost_c, fit_c
                lam = max(lam / 10.0, 1e-6)
                break
            lam *= 10.0
        if not accepted or small:
            break
    return ObjectiveFit(t, cost, evaluations, fit.smoothed)


@dataclass(frozen=True)
class GTPSLAMInverseOptions:
    iterations: int = 1  # (b)–(a) alternations after the first GTP-SLAM solve
    tol: float = 0.05  # [prior σ] stop alternating when no parameter moved more than this
    # Levenberg–Marquardt Jacobians per driver in each step (b). Measured (gtpslam benchmark --noise 0.5 --runs 25
    # --driver-variation, fit_iterations 2 / 3 / 1): median vehicle RMSE 0.216 / 0.216 / 0.221 m
    fit_iterations: int = 2
    # [m, m, rad] the drivers' planning dynamics σ; None: the problem's (Problem.planning_dynamics_std), else the
    # config default (default_config()["sigma_dynamics"]); step (a)'s plan-deviation solves use it too
    plan_dynamics_std: tuple[float, float, float] | None = None
    lane_offset_prior_std: float = DRIVER_VARIATION["driver_lane_offset_std"]  # [m]
    log_weight_prior_std: float = DRIVER_VARIATION["driver_weight_std"]
    max_prior_sigmas: float = 6.0  # a parameter further than this from nominal [prior σ] is out of range
    # step (a)'s first solve: the drivers' lane terms off ("free-lanes": their offsets are unknown) or nominal;
    # None: "free-lanes" with model="actual", "nominal" with "plan-deviation" (whose plans without lane
    # terms keep their lanes, leaving every lane change to the process noise: 7 m RMSE on seed 1 at σ 0.5)
    first_solve: Literal["free-lanes", "nominal"] | None = None
    init: Literal["potential", "cold"] = "potential"  # step (a)'s GTP-SLAM options
    starts: Literal["conditional", "value", "free"] = "conditional"
    start_method: Literal["auto", "fixed-point", "newton"] = "auto"  # step (a)'s start fit (see gtp-slam)
    max_iterations: int = 100  # per LM solve of step (a)
    model: Literal["actual", "plan-deviation"] = "actual"  # step (a)'s estimation model (see gtp-slam)
    drivers: Literal["open-loop", "feedback"] | None = None  # plan-deviation: the driver model; None: the problem's
    process_std: tuple[float, float, float] | None = None  # plan-deviation: σ_w per step; None: the world's default

    def __post_init__(self) -> None:
        check_model_options(self)
        resolve_start_method(self.start_method, self.starts, self.model)
        if self.iterations < 1 or self.max_iterations < 1:
            raise ValueError(f"iterations and max_iterations must be >= 1, got {self}")
        for name in ("tol", "lane_offset_prior_std", "log_weight_prior_std", "max_prior_sigmas"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} = {value!r} is invalid: expected a finite number > 0")
        if self.first_solve is not None and self.first_solve not in FIRST_SOLVES:
            raise ValueError(f"first_solve = {self.first_solve!r} is invalid: expected one of {FIRST_SOLVES}")
        if self.fit_iterations < 1:
            raise ValueError(f"fit_iterations must be >= 1, got {self.fit_iterations}")
        plan = self.plan_dynamics_std
        if plan is not None and (len(plan) != 3 or not all(math.isfinite(v) and v > 0 for v in plan)):
            raise ValueError(f"plan_dynamics_std = {plan!r} is invalid: expected None or 3 finite numbers > 0")


class GTPSLAMInverse(OptionsEstimator):
    """GTP-SLAM that infers each non-ego driver's objective (lane offset and log-scale weights)
    through its equilibrium conditions: the plan it would play must explain the returns of it
    (see the module docstring).

    Options: ``iterations``/``tol`` (the (b)–(a) alternation), ``fit_iterations`` (LM Jacobians
    per driver fit), ``plan_dynamics_std`` (the drivers' planning dynamics σ; None: the problem's
    :attr:`~gtpslam_env.problem.Problem.planning_dynamics_std`, else the config default; step
    (a)'s plan-deviation solves use the same), ``lane_offset_prior_std`` [m] and
    ``log_weight_prior_std`` (the prior; defaults: the benchmark's ``--driver-variation``),
    ``max_prior_sigmas`` (the valid range),
    ``first_solve`` (``"free-lanes"``: step (a) without the drivers' lane terms; ``"nominal"``;
    default ``None``: ``"free-lanes"``, or ``"nominal"`` with ``model="plan-deviation"``),
    and ``init``/``starts``/``start_method``/``max_iterations``/``model``/``drivers``/``process_std``
    passed to each GTP-SLAM solve (``model="plan-deviation"``: :mod:`estimators.plan_deviation`).
    """

    name = "gtp-slam-inverse"
    Options = GTPSLAMInverseOptions

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        o = self._options
        start = time.perf_counter()
        game = problem.game
        n = problem.n_players
        sigma_nominal = np.stack([np.asarray(getattr(game, t), dtype=float) for t in WEIGHT_FIELDS], axis=1)
        if not np.all(np.isfinite(sigma_nominal) & (sigma_nominal > 0)):
            raise EstimatorError(f"estimator {self.name!r}: the told game holds a non-positive or non-finite cost σ")
        inferred = [i for i in range(n) if i != problem.observer]
        prior_std = np.array([o.lane_offset_prior_std] + [o.log_weight_prior_std] * 3)
        theta = np.zeros((n, 4))
        solver = GTPSLAM(
            init=o.init,
            starts=o.starts,
            start_method=o.start_method,
            max_iterations=o.max_iterations,
            model=o.model,
            drivers=o.drivers,
            process_std=o.process_std,
        )
        plan_std = planning_dynamics_std(problem, o.plan_dynamics_std)
        # one planning σ for the fits and for step (a)'s plan-deviation solves (the default model ignores it)
        told = replace(problem, planning_dynamics_std=plan_std)
        lm = LMOptions(max_iterations=o.max_iterations)
        rel = problem.measurements.relative_returns
        moves: list[float] = []
        error = ""
        converged_theta = False
        evaluations = 0
        first = o.first_solve or ("nominal" if o.model == "plan-deviation" else "free-lanes")
        estimate = solver.estimate(replace(told, game=first_solve_game(game, inferred, first)))
        lm_iterations, ibr_rounds = estimate.diagnostics.lm_iterations, estimate.diagnostics.ibr_rounds
        for _ in range(o.iterations):
            starts = np.array(estimate.states[:, 0], dtype=float)
            # the drivers' joint plan at the current objectives, from the estimated starts
            joint = solve_potential(
                plan_game(game, theta, starts, plan_std), initial=(estimate.states, estimate.controls), lm_options=lm
            )
            plan = (joint.states, joint.controls)
            lm_iterations += joint.iterations
            new = theta.copy()
            smoothed = (estimate.states, estimate.controls, estimate.landmarks)
            for i in inferred:
                measurements = Measurements(relative_returns=rel.select(rel.target == i))
                if not len(measurements.relative_returns):
                    continue  # never sensed: nothing to infer its objective from, it keeps the prior's
                fit = fit_objective(
                    i, game, theta, starts, plan, smoothed, measurements, prior_std, plan_std, lm,
                    iterations=o.fit_iterations,
                )  # fmt: skip
                new[i] = fit.theta
                evaluations += fit.evaluations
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
            estimate = solver.estimate(replace(told, game=with_objectives(game, theta[:, 0], theta[:, 1:])))
            lm_iterations += estimate.diagnostics.lm_iterations
            ibr_rounds += estimate.diagnostics.ibr_rounds
            if moves[-1] < o.tol:
                converged_theta = True
                break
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
            "plan_fits": evaluations,
            # a single fit (the default) that moved θ tests nothing: None, not False
            "objective_converged": (
                None
                if (o.iterations == 1 and not converged_theta and not error)
                else bool(converged_theta and not error)
            ),
            "objective_error": error,
        }
        diagnostics = replace(
            d,
            converged=bool(d.converged and not error),
            wall_time=time.perf_counter() - start,
            lm_iterations=int(lm_iterations),
            ibr_rounds=int(ibr_rounds),
            extra=extra,
        )
        return Estimate(estimate.states, estimate.controls, estimate.landmarks, diagnostics).check(problem)
