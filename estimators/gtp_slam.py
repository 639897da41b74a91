"""GTP-SLAM: iterative best response (the paper's Algorithm 1) on the estimation game.

The estimation game is the driving game of :mod:`gtpslam_env.game` told to the estimator
(nominal objectives, the initial-state knowledge) plus the observer's measurements: the
ego's objective L¹ holds its priors, dynamics, every landmark return, its returns of the
other vehicles and its interactions; a non-ego player's Lⁱ its priors, dynamics, the
ego's return of it and its interactions. All solves use :mod:`gtpslam_env.solver`, the
same IBR and joint LM that find the drivers' equilibrium.

What the default does, plainly: ``init="potential"`` first minimises the game's potential
jointly (one LM over every variable; a minimiser of the potential is a Nash equilibrium,
the paper's Lemma 1) and then starts IBR from that minimiser, which certifies it as an
equilibrium in one round (no best response moves it). The paper's Algorithm 1 *as
written* is ``init="cold"``: IBR from dead reckoning. At low noise that stalls far from the
equilibrium (a common rotation of all vehicles and the map is held only by the priors,
and each best response barely moves it), which its diagnostics show.

Starts (``starts``): real drivers cannot choose where they start, so by default
(``"conditional"``) an uncertain start is a *parameter* of the players' best responses,
not one of their decisions: the game's terms exert no force on it, and it is fitted to
its prior and to the measurements through the equilibrium's response
(:mod:`gtpslam_env.solver.starts`). The estimate is an equilibrium of the estimation game
with each uncertain start's prior mean moved to cancel the game's push, found by a short
fixed point (a joint solve, then one LM loop that moves the priors at every step).
``"value"`` cancels instead the push at the measurement-free prediction (the game as a
Laplace-normalised prior ``p(z | x_0)``), an ablation; ``"free"`` is the earlier
behaviour (the starts free under their prior: the 1/d terms then push an unseen
vehicle's start metres along the road), kept for comparison.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

from estimators.base import Covariances, Diagnostics, Estimate, EstimatorError, OptionsEstimator, check_problem
from estimators.estimation_game import (
    condition_starts,
    landmarks_or,
    last_round_cost_drop,
    resolve_start_method,
    start_diagnostics,
    starting_guess,
    with_start_method,
)
from estimators.plan_deviation import check_model_options, plan_deviation_estimate
from gtpslam_env.log import Problem
from gtpslam_env.solver import LMOptions, default_order, solve_ibr
from gtpslam_env.solver.certificate import linearised_certificate
from gtpslam_env.solver.covariance import covariance_diagnostics, potential_covariances
from gtpslam_env.solver.ibr import PotentialSolver


@dataclass(frozen=True)
class GTPSLAMOptions:
    init: Literal["potential", "cold"] = "potential"
    # the joint solves' initial guess (estimators.estimation_game.starting_guess): dead reckoning, or
    # the minimiser without the interaction terms (the interaction terms switched on at it)
    guess: Literal["auto", "dead-reckoning", "without-interactions"] = "auto"
    starts: Literal["conditional", "value", "free"] = "conditional"
    order: tuple[int, ...] | None = None  # 0-based player order; None: (1, 2, 3, 0), the paper's 2, 3, 4, 1
    tol: float = 1e-3  # [m] IBR position/landmark tolerance (see solve_ibr for the whole-state test)
    max_rounds: int = 20  # Q, per IBR run
    max_iterations: int = 100  # per LM solve
    start_tol: float = 0.05  # [prior σ] the start fixed point stops when no start moves more than this
    start_iterations: int = 8  # at most this many start fixed-point iterations
    # how the start fixed point is found: "fixed-point" (a seed prediction, a joint solve, then pushes
    # Anderson-mixed into one LM loop, stopping at a step below start_tol), "newton" (one bilevel Gauss-Newton
    # LM loop from the guess, to the fixed point itself: gtpslam_env.solver.starts; starts="conditional" with
    # model="actual" only) or "auto" (newton where it is supported, else fixed-point; the one run is
    # extra["start_method"])
    start_method: Literal["auto", "fixed-point", "newton"] = "auto"
    newton_tol: float = 1e-3  # [prior σ] start_method="newton" stops at a converged step below this move
    # init="potential": how the joint minimiser is certified: "ibr" (one IBR round of solved best responses),
    # "linearised" (every player's Gauss-Newton best-response step from one joint linearisation,
    # gtpslam_env.solver.certificate; IBR if a step fails the test) or "auto" (linearised when the start
    # fit runs "newton", ibr with "fixed-point")
    certificate: Literal["auto", "ibr", "linearised"] = "auto"
    report_potential_gap: bool = True  # with init="cold", also solve the joint LM to report the gap
    covariances: bool = False  # also recover the estimate's marginal covariances (costs extra time)
    # the estimation model (estimators.plan_deviation): "actual" (the game's costs on the actual
    # trajectories, the dynamics relaxed) or "plan-deviation" (the game on the drivers' plans, the
    # process noise a deviation from them, by the told driver model ``drivers``)
    model: Literal["actual", "plan-deviation"] = "actual"
    # plan-deviation: how the drivers drive their plans; None: the problem's (Problem.drivers), else open loop
    drivers: Literal["open-loop", "feedback"] | None = None
    process_std: tuple[float, float, float] | None = None  # plan-deviation: σ_w per step; None: the world's default

    def __post_init__(self) -> None:
        check_model_options(self)
        if self.model == "plan-deviation" and self.guess == "without-interactions":
            raise ValueError(f"guess={self.guess!r} is for model='actual'; the plan-deviation model has its own start")
        if self.tol <= 0 or self.max_rounds < 1 or self.max_iterations < 1:
            raise ValueError(f"tol must be > 0 and max_rounds, max_iterations >= 1, got {self}")
        if self.start_tol <= 0 or self.start_iterations < 1 or self.newton_tol <= 0:
            raise ValueError(f"start_tol must be > 0, newton_tol > 0 and start_iterations >= 1, got {self}")
        resolve_start_method(self.start_method, self.starts, self.model)


class GTPSLAM(OptionsEstimator):
    """GTP-SLAM: iterative best response on the estimation game (see the module docstring).

    Options: ``init`` (``"potential"``: IBR started from the joint potential minimiser,
    which it certifies in one round; ``"cold"``: IBR from dead reckoning, the paper's
    Algorithm 1 as written), ``starts`` (``"conditional"``, default; ``"value"``;
    ``"free"``),
    ``guess`` (what the joint solves start from, :func:`estimators.estimation_game.starting_guess`:
    ``"auto"``, default, the minimiser of the same problem without the interaction terms when the
    game has close-range terms (the suite's scenarios), else dead reckoning; or either of those
    always, ``"without-interactions"`` or ``"dead-reckoning"``; its LM iterations and time are counted),
    ``order`` (0-based best-response order; default non-ego players then the ego),
    ``tol``/``max_rounds`` (IBR's stopping test and round limit Q), ``max_iterations``
    (per LM solve), ``start_tol``/``start_iterations`` (the start fixed point), ``start_method``
    (``"auto"``, default: ``"newton"`` with ``starts="conditional"`` and ``model="actual"``, else
    ``"fixed-point"``, :func:`estimators.estimation_game.resolve_start_method`; which one ran is
    ``extra["start_method"]``; ``"newton"``: one bilevel Gauss–Newton LM loop from the guess to the
    fixed point itself, :func:`gtpslam_env.solver.starts.newton_start_conditioned`, stopping at a
    converged step below ``newton_tol`` or at a stalled step, ``extra["start_stop"]``, its phases
    ``fixed_point`` and ``certificate`` only, and with other ``starts`` or the plan-deviation model
    an error; ``"fixed-point"``: the seed prediction, a joint solve and Anderson-mixed pushes,
    stopping at a step below ``start_tol``, the default before 2026-12-18, about twice the time),
    ``certificate`` (with ``init="potential"``: ``"ibr"``, one IBR round of solved best responses
    from the joint minimiser; ``"linearised"``, every player's Gauss–Newton best-response step from
    one linearisation of the joint graph, :func:`gtpslam_env.solver.certificate.linearised_certificate`,
    the same test and the estimate left at the joint minimiser, IBR if a step fails; ``"auto"``,
    default: linearised when the start fit runs ``"newton"``, ibr with ``"fixed-point"``; which one
    ran is ``extra["certificate"]``, ``"ibr-fallback"`` when the linearised test failed).

    With ``starts`` other than ``"free"`` the game with moved start priors is found first,
    by the start fixed point on joint solves; then IBR solves that game, from the joint
    minimiser (``init="potential"``) or from dead reckoning (``init="cold"``), so the two
    inits differ only in the IBR algorithm, on the same game.

    Diagnostics: ``ibr_rounds`` (all IBR rounds run), ``potential`` and ``player_costs`` of
    the solved game; ``extra``: ``init``, ``starts``, ``order`` (the best-response order
    used), ``start_method`` (the start fit run: ``"newton"`` or ``"fixed-point"``), ``potential_gap`` (final potential
    minus the joint minimum's; ~0 at the joint minimiser), ``last_round_cost_drop``
    (largest relative cost drop of a best response in IBR's last round; not
    :func:`gtpslam_env.solver.nash_gap`, which re-solves every player's deviation),
    ``joint_iterations``, ``potentials`` (per IBR round of the last run),
    ``guess`` (the one used), ``phase_times`` (wall seconds of each phase: ``guess`` (if
    it was solved), ``prediction``, ``first_solve``, ``fixed_point``
    of the start fixed point, then ``certificate``, IBR from the joint minimiser, or ``ibr``
    with ``init="cold"``),
    ``start_iterations``, ``start_moves``, ``start_prior_shift`` (per player, how far the
    start prior mean was moved, in prior σ) and ``start_prior_means`` (the moved means: with
    them, ``dataclasses.replace(problem.game, initial_states=...)`` is the game solved, the
    one :func:`gtpslam_env.solver.nash_gap` certifies the estimate against).

    Covariances (option ``covariances=True``; off by default, and then nothing more is
    computed): ``estimate.covariances`` is the inverse Gauss–Newton Hessian of the solved
    game's potential at the estimate (GTSAM ``Marginals`` on the joint potential graph
    linearised there, :mod:`gtpslam_env.solver.covariance`), in the world frame; a known
    ``x_0`` is zero. What it approximates: the estimate minimises the potential (IBR
    certifies the minimiser as an equilibrium), and ``exp(−potential / 2)`` is a density
    over the trajectories and the map whose factors are the measurement likelihoods, each
    counted once, *and* the game's terms: the players' lane, heading, effort and dynamics
    priors, their 1/d interaction terms and the start priors (moved, with
    ``starts="conditional"``). The covariance is the Laplace approximation of that
    "game-prior posterior" at its mode. It is not the Bayesian posterior of the
    measurements: the game terms are the players' objectives, not a calibrated model of how
    the world moves (the true drivers' costs and starts differ from the nominal ones, the
    simulator's process noise is far larger than the dynamics weights, the 1/d terms are
    costs, not likelihoods), so it states how sharply the game plus the measurements pin
    the estimate, which can be far over-confident against the truth (measure it with
    :func:`gtpslam_env.metrics.nees`).
    With ``init="cold"`` the estimate need not be the minimiser and the Hessian is taken
    wherever IBR stopped. ``extra`` then also holds ``covariance_time`` [s] (not in
    ``wall_time``) and ``covariance_issue`` (``""``, or why it is not positive definite).
    """

    name = "gtp-slam"
    Options = GTPSLAMOptions

    def _start_method(self) -> str:
        o = self._options
        return resolve_start_method(o.start_method, o.starts, o.model)

    def _certificate(self) -> str:
        o = self._options
        if o.certificate == "auto":
            return "linearised" if self._start_method() == "newton" else "ibr"
        return o.certificate

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        o = self._options
        if o.order is not None and sorted(o.order) != list(range(problem.n_players)):
            raise EstimatorError(
                f"estimator 'gtp-slam': order={o.order!r} is not a permutation of the players "
                f"0..{problem.n_players - 1}"
            )
        if o.model == "plan-deviation":
            est = plan_deviation_estimate(
                problem,
                o,
                plan_solver="certified" if o.init == "potential" else "ibr",
                order=o.order,
                tol=o.tol,
                max_rounds=o.max_rounds,
                default_order=default_order(problem.n_players),
            )
            return with_start_method(est, "fixed-point")
        start = time.perf_counter()
        warm = starting_guess(problem, o.guess, o.max_iterations)
        guess = warm.values
        obs = problem.measurements
        lm = LMOptions(max_iterations=o.max_iterations, extend_steps=True)
        rounds: list[int] = []

        joint = PotentialSolver(obs, lm)  # the joint solves share one factor graph

        def ibr(game, initial):
            sol = solve_ibr(
                game,
                initial=initial,
                order=o.order,
                tol=o.tol,
                max_rounds=o.max_rounds,
                measurements=obs,
                lm_options=lm,
            )
            rounds.append(sol.rounds)
            return sol

        joint_sol = None
        game = problem.game
        method = self._start_method()
        # the game with moved start priors, by the joint fixed point
        cond = condition_starts(
            problem,
            joint,
            guess,
            o.starts,
            o.start_tol if method == "fixed-point" else o.newton_tol,
            o.start_iterations,
            lm,
            method,
        )
        if cond is not None:
            game, joint_sol = cond.game, cond.solution
        lm_its = (cond.lm_iterations if cond is not None else 0) + warm.lm_iterations
        certificate = ""
        if o.init == "potential":
            if joint_sol is None:
                joint_sol = joint(game, guess)
                lm_its += joint_sol.iterations
            certificate = self._certificate()
            final = None
            if certificate == "linearised":
                final = linearised_certificate(game, joint_sol, joint, order=o.order, tol=o.tol)
                if final is not None:
                    rounds.append(final.rounds)
                else:
                    certificate = "ibr-fallback"
            if final is None:
                final = ibr(game, joint_sol)  # the certificate: IBR from the joint minimiser
        else:
            final = ibr(game, guess)  # the paper's Algorithm 1 as written: IBR from the guess (dead reckoning there)
            if joint_sol is None and o.report_potential_gap:
                joint_sol = joint(game, guess)
                lm_its += joint_sol.iterations
        lm_its += final.iterations
        wall = time.perf_counter() - start
        phases = ({"guess": warm.wall_time} if warm.kind != "dead-reckoning" else {}) | (
            dict(cond.phase_times) if cond is not None else {}
        )
        if cond is None and joint_sol is not None:
            phases["first_solve"] = joint_sol.wall_time
        phases["certificate" if o.init == "potential" else "ibr"] = final.wall_time
        cov = None
        if o.covariances:
            cov = potential_covariances(game, final.states, final.controls, final.landmarks, obs, problem.n_landmarks)
        potential = final.potentials[-1] if final.potentials else float("nan")
        joint_min = joint_sol.potentials[-1] if joint_sol is not None else float("nan")
        converged = final.converged and (cond is None or cond.converged) and warm.converged
        if o.init == "potential":
            converged = converged and joint_sol.converged
        diagnostics = Diagnostics(
            converged=bool(converged),
            wall_time=wall,
            lm_iterations=int(lm_its),
            ibr_rounds=int(sum(rounds)),
            potential=float(potential),
            player_costs=tuple(float(c) for c in final.costs),
            extra={
                "init": o.init,
                "guess": warm.kind,
                "starts": o.starts,
                "start_method": method,
                "order": list(o.order) if o.order is not None else list(default_order(problem.n_players)),
                "potential_gap": float(potential - joint_min),
                "last_round_cost_drop": last_round_cost_drop(final),
                "joint_iterations": int(joint_sol.iterations) if joint_sol is not None else 0,
                "potentials": [float(p) for p in final.potentials],
                "phase_times": phases,
                **({"certificate": certificate} if certificate else {}),
                **start_diagnostics(problem.game, cond),
                **(covariance_diagnostics(cov) if cov is not None else {}),
            },
        )
        covariances = Covariances(cov.states, cov.landmarks) if cov is not None else None
        return Estimate(final.states, final.controls, landmarks_or(final, guess[2]), diagnostics, covariances).check(
            problem
        )
