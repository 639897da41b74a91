"""``model="plan-deviation"`` of ``gtp-slam``, ``potential``, ``motion-priors`` and
``gtp-slam-inverse``: the game acts on the drivers' plans, the process noise is a deviation
from them (:mod:`gtpslam_env.solver.plan_deviation` has the model and its factors).

What is estimated, and how:

1. The plans: an open-loop Nash equilibrium of the told game with every start held at the
   plans' starts (:func:`gtpslam_env.solver.starts.held_starts`), by the joint potential LM
   (``potential``; ``gtp-slam`` then certifies it by IBR from that minimiser, or with
   ``init="cold"`` runs IBR from dead reckoning). For feedback drivers ``gtp-slam`` solves them
   as the drivers do (:mod:`agents.feedback`: IBR from dead reckoning at the nominal starts),
   so they are the world's equilibrium where the joint LM from cold finds another one (in the
   ``overtaking`` scenario it stops at a potential of 3e28, the plans through one another).
   No measurement enters the plans' game, so the plans are an equilibrium of the told game
   exactly (``nash_gap`` on them passes). Their first solve depends on the plans' game alone,
   so it is kept by that game's content (:func:`plan_cache`): feedback drivers' plans, from the
   nominal starts, are solved once per world and process.
2. The actual trajectories, the applied controls and the map: one LM on the deviation
   problem given the plans (process noise, the driver model's applied control, the start
   priors and every measurement on the actual states).
3. The starts. Open-loop drivers plan from where they actually start, so the plans' starts
   are the actual starts' estimate ``s``, fitted by minimising ``J(s)``: the start prior plus
   the deviation problem's minimum with the plans solved from ``s``. Each pass linearises the
   plans' controls in the starts (along the road by secants of the equilibrium, across it and
   in heading by its Gauss–Newton response:
   :func:`gtpslam_env.solver.plan_deviation.secant_start_response`); the deviation problem
   with that linearisation is a Gauss–Newton step of ``J``, backtracked (halved up to 3
   times) until ``J`` decreases; the passes stop when no uncertain start moves more than
   ``start_tol`` prior σ, at most ``start_iterations`` steps. The stop
   (:attr:`PlanDeviationResult.start_stop`, ``diagnostics.extra["start_stop"]``):

   - ``"tolerance"`` (converged): the pass's step is below ``start_tol``: the linearised
     problem's minimum, the model's own prediction of ``J``'s minimum, is within the
     tolerance;
   - ``"iterations"`` (not converged): ``start_iterations`` steps were taken and the next
     one is not below ``start_tol``;
   - ``"no-descent"`` (not converged): no halving of the step lowered ``J``, with every
     column of the response a secant. A step with the Gauss–Newton columns that does not
     lower ``J`` is no evidence of a stationary point: the 2–6 % error of those columns can
     turn a short step away from the minimum. So the same pass is made again with every
     column a secant (``columns="all"`` of
     :func:`~gtpslam_env.solver.plan_deviation.secant_start_response`, the equilibrium's own
     response to secant accuracy; its pass index in ``secant_passes``), and its step is
     judged by the same two rules. Only if it does not lower ``J`` either does the fit stop
     here. A halved trial step below ``start_tol`` never counts as converged: the step's
     length, not the trial's, is the model's distance to the minimum;
   - ``"not-fitted"``: no start is fitted (feedback drivers, or every start known).

   The game exerts no force on a
   start: a start is a parameter of the plans (the role ``starts="conditional"`` plays in the
   default model; the ``starts`` option has no effect here). Feedback drivers plan from the
   nominal starts (:attr:`~gtpslam_env.problem.Problem.nominal_starts`, else the prior
   means) and correct the difference, so 1 runs once.
4. Feedback drivers' law (:func:`feedback_law`): the world's own
   (:class:`agents.feedback.FeedbackNash` on the plans, with the told clip and
   re-linearisation, :attr:`~gtpslam_env.problem.Problem.feedback_law`). Step 2 is repeated:
   the first solve with the linear law, then, at each solution, the probability that each step
   was re-linearised (from the solution's marginals,
   :func:`~gtpslam_env.solver.plan_deviation.trigger_probability`) and the clip are
   re-evaluated and the deviation solved again with them
   (:func:`~gtpslam_env.solver.plan_deviation.feedback_flags`), until no probability moves
   more than :data:`FLAG_TOL`, at most :data:`FLAG_PASSES` solves (``flags_settled`` in
   ``diagnostics.extra``; unsettled is not converged).

The driver model is the problem's (:attr:`~gtpslam_env.problem.Problem.drivers`,
``process_noise_std``, ``planning_dynamics_std``) unless an option overrides it; the plans are
solved with the drivers' planning dynamics σ, not the told game's ``sigma_dynamics`` (which
adds the process noise for the default model).

Approximations, said plainly: the start response is a secant over 0.1 prior σ along the road
and the Gauss–Newton response across it and in heading (which agree with secants within 6 %
there; a secant too in a pass whose step did not lower ``J``); the feedback drivers'
re-linearisation trigger is taken as a probability from the estimate's marginals (each pair's
gap Gaussian, the pair's cross-covariance left out), an uncertain step's applied control as the
moment-matched mixture of both laws, and the re-linearised law's Jacobian is held within one
solve (:mod:`gtpslam_env.solver.plan_deviation`).
The covariances are the deviation problem's Laplace approximation with the plans held: how
sharply the measurements, the start priors and the process noise pin the actual
trajectories and the map around the plans.
"""

from __future__ import annotations

import hashlib
import time
from collections import OrderedDict
from dataclasses import dataclass, fields, replace

import numpy as np

from estimators.base import Covariances, Diagnostics, Estimate, EstimatorError
from estimators.initial import landmark_guess
from gtpslam_env.angles import wrap_angle
from gtpslam_env.config import default_config
from gtpslam_env.game import Game
from gtpslam_env.log import Problem
from gtpslam_env.solver import GameSolution, LMOptions, solve_ibr, solve_potential
from gtpslam_env.solver.covariance import MarginalCovariances, covariance_diagnostics, marginal_covariances
from gtpslam_env.solver.lm import LMResult, levenberg_marquardt
from gtpslam_env.solver.lq import state_deviation
from gtpslam_env.solver.plan_deviation import (
    DRIVER_MODELS,
    DriverModelError,
    Plan,
    build_deviation_problem,
    check_driver_model,
    feedback_flags,
    process_std,
    secant_start_response,
    with_law_jacobian,
)
from gtpslam_env.solver.starts import held_starts

MODELS = ("actual", "plan-deviation")  # the estimator option ``model``: the default first
WARM_LAMBDA = 1e-6  # LM's initial damping for a warm-started plan solve
SECANT_STEP = 0.1  # [prior σ] the along-road secant's step (gtpslam_env.solver.plan_deviation)
LINE_SEARCH_STEPS = 4  # the start fit's backtracking: the step, then halved up to 3 times
FLAG_PASSES = 6  # feedback drivers: the most deviation solves with the law's flags re-evaluated
FLAG_TOL = 0.1  # feedback drivers: the flags settle when no step's trigger probability moves more (so no
# mixture mean moves more than a tenth of the two laws' difference)


PLAN_CACHE_SIZE = 16  # plans' solves kept by content (plan_cache)
_PLAN_CACHE: OrderedDict[str, GameSolution] = OrderedDict()


def game_content_key(game: Game, *extra) -> str:
    """A digest of every field of ``game`` (arrays by dtype, shape and bytes, the rest by ``repr``)
    and of ``extra`` (``repr``): two games with the same key are the same game."""
    h = hashlib.sha1()
    for f in fields(game):
        v = getattr(game, f.name)
        h.update(f.name.encode())
        if isinstance(v, np.ndarray):
            a = np.ascontiguousarray(v)
            h.update(repr((a.dtype.str, a.shape)).encode())
            h.update(a.tobytes())
        else:
            h.update(repr(v).encode())
    h.update(repr(extra).encode())
    return h.hexdigest()


def _copied(sol: GameSolution) -> GameSolution:
    lms = None if sol.landmarks is None else np.array(sol.landmarks)
    return replace(
        sol, states=np.array(sol.states), controls=np.array(sol.controls), landmarks=lms, costs=np.array(sol.costs)
    )


def plan_cache(key: str, solve) -> GameSolution:
    """``solve()`` memoised by ``key`` (:func:`game_content_key` of the plans' game and the solver's
    settings; a copy each time, so a caller cannot change the kept one). The plans' first solve
    depends on the told game alone, not on the measurements: for feedback drivers the equilibrium
    from the nominal starts, for open-loop drivers the one from the prior means, the same for every
    episode of a world (``overtaking``: IBR from dead reckoning, most of an estimate's time). The
    last :data:`PLAN_CACHE_SIZE` are kept; :func:`clear_plan_cache` forgets them."""
    sol = _PLAN_CACHE.get(key)
    if sol is None:
        sol = solve()
        _PLAN_CACHE[key] = _copied(sol)
        while len(_PLAN_CACHE) > PLAN_CACHE_SIZE:
            _PLAN_CACHE.popitem(last=False)
    else:
        _PLAN_CACHE.move_to_end(key)
    return _copied(sol)


def clear_plan_cache() -> None:
    """Forget every plan kept by :func:`plan_cache` (the next estimate solves its plans again)."""
    _PLAN_CACHE.clear()


def default_planning_dynamics_std() -> np.ndarray:
    """The drivers' documented planning dynamics σ (config ``sigma_dynamics``), the default of the
    plans' game when the problem does not tell it."""
    return np.asarray(default_config()["sigma_dynamics"], dtype=float)


def planning_game(game: Game, planning_dynamics_std) -> Game:
    """``game`` with the drivers' planning dynamics σ: the game the drivers solved. The told game's
    ``sigma_dynamics`` adds the process noise to it (the default model's relaxed dynamics factor,
    :mod:`gtpslam_env.scenario`); the plans are noise-free, so they are solved with the drivers' own.
    :class:`EstimatorError` unless three finite numbers > 0."""
    s = np.asarray(planning_dynamics_std, dtype=float)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s <= 0):
        raise EstimatorError(
            "model 'plan-deviation': the planning dynamics σ must be three finite numbers > 0, "
            f"got {planning_dynamics_std!r}"
        )
    return replace(game, sigma_dynamics=s)


def default_process_std() -> np.ndarray:
    """The world's documented per-step process noise σ (config ``process_noise_std``), the
    deviation model's default."""
    return np.asarray(default_config()["process_noise_std"], dtype=float)


@dataclass(frozen=True)
class PlanDeviationResult:
    """A plan-deviation estimate.

    ``states``/``controls``/``landmarks``: the actual trajectories, the applied controls and
    the map. ``plan``: the drivers' plans (and feedback gains); ``plan_game``: the told game
    held at the plans' starts, of which ``plan_solution`` is an open-loop Nash equilibrium
    (``nash_gap(plan_solution, plan_game)``). ``deviation``: the last deviation LM.
    ``start_moves``: per start-fit pass, the largest start move of its step [prior σ] (a
    pass repeated with every column a secant counts twice). ``start_stop``: which stop of the
    start fit fired (module docstring: ``"tolerance"``, ``"iterations"``, ``"no-descent"``,
    ``"not-fitted"``); ``secant_passes``: the indices into ``start_moves`` of the passes with
    every column a secant.
    """

    states: np.ndarray
    controls: np.ndarray
    landmarks: np.ndarray
    plan: Plan
    plan_game: Game
    plan_solution: GameSolution
    deviation: LMResult
    converged: bool
    start_moves: tuple[float, ...]
    lm_iterations: int
    ibr_rounds: int
    wall_time: float
    covariances: MarginalCovariances | None = None
    gain_issue: str = ""
    start_stop: str = "not-fitted"
    secant_passes: tuple[int, ...] = ()
    flag_passes: int = 0
    flags_settled: bool = True
    flag_moves: tuple[float, ...] = ()

    @property
    def deviation_rms(self) -> float:
        """RMS [m] over every vehicle and step of the actual position's distance from the plan."""
        d = state_deviation(self.states, self.plan.states)
        return float(np.sqrt(np.mean(d[..., 0] ** 2 + d[..., 1] ** 2)))


def solve_plan_deviation(
    problem: Problem,
    *,
    drivers: str = "open-loop",
    process_noise_std=None,
    planning_dynamics_std=None,
    plan_solver: str = "potential",
    order: tuple[int, ...] | None = None,
    tol: float = 1e-3,
    max_rounds: int = 20,
    lm: LMOptions | None = None,
    start_tol: float = 0.05,
    start_iterations: int = 8,
    covariances: bool = False,
) -> PlanDeviationResult:
    """The plan-deviation estimate of ``problem`` (module docstring).

    ``drivers``: the driver model (``"open-loop"``, ``"feedback"``; anything else raises
    :class:`EstimatorError` naming it). ``process_noise_std``: σ_w ``(3,)`` per step (default:
    the problem's :attr:`~gtpslam_env.problem.Problem.process_noise_std`, else
    :func:`default_process_std`). ``planning_dynamics_std``: the dynamics σ ``(3,)`` the drivers
    planned with (default: the problem's :attr:`~gtpslam_env.problem.Problem.planning_dynamics_std`,
    else :func:`default_planning_dynamics_std`); the plans' game uses it, not the told game's
    ``sigma_dynamics`` (which adds the process noise to it for the default model).
    ``plan_solver``: ``"potential"`` (joint LM),
    ``"certified"`` (joint LM, then IBR from it) or ``"ibr"`` (IBR from dead reckoning, the
    paper's Algorithm 1 as written); ``order``/``tol``/``max_rounds`` are IBR's.
    """
    try:
        drivers = check_driver_model(drivers)
    except DriverModelError as exc:
        raise EstimatorError(str(exc)) from exc
    if plan_solver not in ("potential", "certified", "ibr"):
        raise ValueError(f"plan_solver must be 'potential', 'certified' or 'ibr', got {plan_solver!r}")
    start = time.perf_counter()
    if planning_dynamics_std is None:
        planning_dynamics_std = problem.planning_dynamics_std
    if planning_dynamics_std is None:
        planning_dynamics_std = default_planning_dynamics_std()
    if process_noise_std is None:
        process_noise_std = problem.process_noise_std
    game = planning_game(problem.game, planning_dynamics_std)
    lm = lm or LMOptions()
    try:
        sigma_w = process_std(game, default_process_std() if process_noise_std is None else process_noise_std)
    except ValueError as exc:
        raise EstimatorError(f"model 'plan-deviation': {exc}") from exc
    uncertain = np.array([not game.fixed_initial(i) for i in range(game.n_players)])
    std = np.where(game.initial_std > 0, game.initial_std, 1.0)
    counts = {"lm": 0, "rounds": 0}

    def plan_of(held: Game, warm: GameSolution | None, last: bool) -> GameSolution:
        if plan_solver == "ibr":
            sol = solve_ibr(held, initial=warm, order=order, tol=tol, max_rounds=max_rounds, lm_options=lm)
            counts["rounds"] += sol.rounds
        else:
            # warm-started near the answer: start LM with little damping (from 1 it takes ~5 steps to fall off)
            options = lm if warm is None else replace(lm, lambda_initial=min(lm.lambda_initial, WARM_LAMBDA))
            sol = solve_potential(held, initial=warm, lm_options=options)
            if plan_solver == "certified" and last:
                counts["lm"] += sol.iterations
                sol = solve_ibr(held, initial=sol, order=order, tol=tol, max_rounds=max_rounds, lm_options=lm)
                counts["rounds"] += sol.rounds
        counts["lm"] += sol.iterations
        return sol

    feedback = drivers == "feedback"
    fit_starts = not feedback and bool(uncertain.any())
    responders = tuple(int(j) for j in np.flatnonzero(uncertain)) if fit_starts else ()
    prior_means = np.array(game.initial_states, dtype=float)

    def deviation_of(plan: Plan, at: Game, guess) -> tuple:
        states0 = np.array(guess[0], dtype=float)
        for i in range(game.n_players):
            if at.fixed_initial(i):
                states0[i, 0] = at.initial_states[i]
        dp = build_deviation_problem(at, plan, sigma_w, states0, guess[1], guess[2], problem.measurements)
        d = levenberg_marquardt(dp, lm)
        counts["lm"] += d.iterations
        return dp, d

    def objective(s: np.ndarray, sol: GameSolution, guess) -> tuple[float, LMResult]:
        """J(s): the start prior at s plus the deviation problem's minimum with the uncertain starts
        held at s, the plans' starts (the open-loop model's negative log posterior of the starts)."""
        at = replace(game, initial_states=s, initial_std=np.zeros_like(game.initial_std))
        _, d = deviation_of(Plan(sol.states, sol.controls), at, guess)
        r = state_deviation(s, prior_means)[uncertain] / std[uncertain]
        return float(d.cost + np.sum(r**2)), d

    tight_lm = replace(
        lm, lambda_initial=WARM_LAMBDA, relative_tol=1e-12, absolute_tol=1e-14, step_tol=1e-10, max_iterations=50
    )

    def tight(held_game: Game, warm) -> GameSolution:
        """The equilibrium from ``warm``, converged far enough to difference (the secant response)."""
        sol = solve_potential(held_game, initial=warm, lm_options=tight_lm)
        counts["lm"] += sol.iterations
        return sol

    starts = prior_means.copy()
    if feedback and problem.nominal_starts is not None:
        # the world's feedback drivers plan from the nominal starts, the observer's included
        starts = np.array(problem.nominal_starts, dtype=float)
    held = held_starts(game, starts)
    settings = (plan_solver, feedback, order, tol, max_rounds, lm)
    if feedback and plan_solver == "certified":
        # the drivers' own solve (agents.feedback: IBR from the nominal starts), so the plans are the
        # world's equilibrium when the joint LM from cold would find another (the overtaking scenario)
        plan_sol = plan_cache(
            game_content_key(held, "drivers' IBR", settings),
            lambda: solve_ibr(held, initial=None, order=order, tol=tol, max_rounds=max_rounds, lm_options=lm),
        )
        counts["rounds"] += plan_sol.rounds
        counts["lm"] += plan_sol.iterations
    else:

        def first_plans() -> GameSolution:  # plan_of(held, None, last=False), its counts taken below
            if plan_solver == "ibr":
                return solve_ibr(held, initial=None, order=order, tol=tol, max_rounds=max_rounds, lm_options=lm)
            return solve_potential(held, initial=None, lm_options=lm)

        plan_sol = plan_cache(game_content_key(held, "first plans", settings), first_plans)
        counts["rounds"] += plan_sol.rounds if plan_solver == "ibr" else 0
        counts["lm"] += plan_sol.iterations
    gains = law = flags = None
    if feedback:
        law = feedback_law(held, plan_sol, problem.feedback_law)
        gains = law.gains.P
    arrays = (
        plan_sol.states.copy(),
        plan_sol.controls.copy(),
        landmark_guess(problem, plan_sol.states[problem.observer]),
    )
    if fit_starts:
        # the plans the secants difference against: converged as tightly as the secant solves (the
        # line search's plans below are solved tightly too, so a pass needs no base re-solve)
        first = plan_sol
        plan_sol = plan_cache(
            game_content_key(held, "tight plans", settings),
            lambda: solve_potential(held, initial=(first.states, first.controls), lm_options=tight_lm),
        )
        counts["lm"] += plan_sol.iterations
        value, held_dev = objective(starts, plan_sol, arrays)
        arrays = held_dev.arrays
    moves: list[float] = []
    secant_passes: list[int] = []  # indices into moves of the all-secant (safeguard) passes
    stop = "tolerance" if fit_starts else "not-fitted"
    response = None
    columns = "along"
    accepted = 0  # accepted start steps
    flag_passes, settled = 0, True  # feedback drivers: the deviation solves with the flags re-evaluated
    flag_moves: list[float] = []  # per flag pass after the first: the largest move of a trigger probability
    flag_cov = None  # the last flag pass's marginals (of dev_problem at dev.arrays)
    while True:
        # the deviation problem with the plans' controls linearised in the starts, at the current plans
        if fit_starts:
            response = secant_start_response(
                held,
                plan_sol.states,
                plan_sol.controls,
                responders,
                SECANT_STEP * std[list(responders)],
                tight,
                previous=response,
                columns=columns,
            )
        plan = Plan(
            plan_sol.states,
            plan_sol.controls,
            gains,
            None if response is None else response.controls,
            responders,
            law=law,
            flags=flags,
        )
        dev_problem, dev = deviation_of(plan, game, arrays)
        if feedback:
            # the flags where the drivers leave the linear law, at the solution: solved again with
            # them until they stop changing (at most FLAG_PASSES solves)
            flag_passes += 1
            flag_cov = marginal_covariances(dev_problem, dev.arrays, n_landmarks=problem.n_landmarks)
            position_cov = flag_cov.states
            # the Jacobian only once the flags are to be solved with (the last pass's is never used)
            found = feedback_flags(law, dev.arrays[0], position_cov[..., :2, :2], jacobian=False)
            settled = found.settled(flags, FLAG_TOL)
            if flags is not None:
                flag_moves.append(float(np.max(np.abs(found.relinearise - flags.relinearise), initial=0.0)))
            if not settled and flags is None:  # the first solve (linear law) flagged nothing: done
                settled = not found.relinearise.any() and not found.clipped.any()
            if settled or flag_passes == FLAG_PASSES:
                arrays = dev.arrays
                # (nothing flagged at the first pass: its flags, the Jacobian zero, cost nothing)
                flags = flags if flags is not None else with_law_jacobian(law, found, dev.arrays[0])
                break
            flags, arrays = with_law_jacobian(law, found, dev.arrays[0]), dev.arrays
            continue
        if not fit_starts:
            arrays = dev.arrays
            break
        # its starts are the Gauss-Newton step of J from the plans' starts
        step = np.where(uncertain[:, None], state_deviation(dev.arrays[0][:, 0], starts), 0.0)
        move = float(np.max(np.abs(step[uncertain] / std[uncertain])))
        moves.append(move)
        if columns == "all":
            secant_passes.append(len(moves) - 1)
        if move < start_tol:
            stop = "tolerance"
            arrays = dev.arrays
            break
        if accepted == start_iterations:
            stop = "iterations"
            arrays = dev.arrays
            break
        # backtracking: the plans re-solved from the moved starts (warm: their linear response to the
        # move), accepted when J decreases
        for _ in range(LINE_SEARCH_STEPS):
            moved = starts + step
            moved[:, 2] = wrap_angle(moved[:, 2])
            ds = step[list(responders)]
            warm = (
                plan_sol.states + np.einsum("sc,scikd->ikd", ds, response.states),
                plan_sol.controls + np.einsum("sc,scik->ik", ds, response.controls),
            )
            moved_held = held_starts(game, moved)
            moved_sol = tight(moved_held, warm)
            moved_value, moved_dev = objective(moved, moved_sol, dev.arrays)
            if moved_value < value:
                break
            step = 0.5 * step
        else:
            if columns == "along":
                # no descent along the step: the Gauss-Newton columns may be what is off; the same pass
                # with every column a secant (the step then comes from the equilibrium's own response)
                columns = "all"
                continue
            stop = "no-descent"  # not even the secant step lowers J: the fit stops unconverged
            arrays = dev.arrays
            break
        starts, held, plan_sol, value, arrays = moved, moved_held, moved_sol, moved_value, moved_dev.arrays
        accepted += 1
        columns = "along"
    fixed_point = stop in ("tolerance", "not-fitted") and settled
    if plan_solver == "certified" and not feedback:  # the certificate on the final plans (feedback: IBR's own)
        plan_sol = plan_of(held, plan_sol, last=True)
    states, controls, lms = arrays
    if not (np.all(np.isfinite(states)) and np.all(np.isfinite(controls)) and np.all(np.isfinite(lms))):
        raise EstimatorError(
            "model 'plan-deviation': the deviation solve produced non-finite values "
            f"(plan converged: {plan_sol.converged}, deviation LM converged: {dev.converged})"
        )
    cov = None
    if covariances:
        # feedback drivers: the last flag pass's marginals are of this problem at these arrays already
        same = flag_cov is not None and arrays is dev.arrays
        cov = flag_cov if same else marginal_covariances(dev_problem, arrays, n_landmarks=problem.n_landmarks)
    return PlanDeviationResult(
        states=np.array(states),
        controls=np.array(controls),
        landmarks=np.array(lms if lms is not None else np.zeros((problem.n_landmarks, 2))),
        plan=Plan(plan_sol.states, plan_sol.controls, plan.gains, law=law, flags=flags),
        plan_game=held,
        plan_solution=plan_sol,
        deviation=dev,
        converged=bool(plan_sol.converged and dev.converged and fixed_point),
        start_moves=tuple(moves),
        start_stop=stop,
        secant_passes=tuple(secant_passes),
        lm_iterations=int(counts["lm"]),
        ibr_rounds=int(counts["rounds"]),
        wall_time=time.perf_counter() - start,
        covariances=cov,
        flag_passes=flag_passes,
        flags_settled=settled,
        flag_moves=tuple(flag_moves),
    )


def feedback_law(held: Game, plan: GameSolution, told: dict | None):
    """The feedback drivers' law as the world's drivers play it: an :class:`agents.feedback.FeedbackNash`
    of the plans ``plan`` (an equilibrium of ``held``, the planning game held at the nominal starts,
    not solved again), with the told law parameters ``told`` (:attr:`Problem.feedback_law
    <gtpslam_env.problem.Problem.feedback_law>`: the clip and the re-linearisation; a key left out,
    or ``None``, is the drivers' default, the clip the config default's). :class:`EstimatorError`
    naming a told parameter the drivers refuse, or gains that cannot be computed."""
    from agents.feedback import FeedbackNash, FeedbackNashError

    told = dict(told or {})
    max_yaw_rate = float(told.pop("max_yaw_rate", default_config()["max_yaw_rate"]))
    try:
        return FeedbackNash(held, held.initial_states, max_yaw_rate=max_yaw_rate, solution=plan, **told)
    except (TypeError, ValueError) as exc:
        raise EstimatorError(f"model 'plan-deviation', feedback drivers: the told law {told!r}: {exc}") from exc
    except FeedbackNashError as exc:
        raise EstimatorError(f"model 'plan-deviation', feedback drivers: {exc}") from exc


def plan_deviation_extra(result: PlanDeviationResult, drivers: str) -> dict:
    """The ``diagnostics.extra`` entries of a plan-deviation estimate (with feedback drivers also
    ``relinearised_steps``, ``clipped_controls``, ``flag_passes``, ``flags_settled``)."""
    extra = {
        "model": "plan-deviation",
        "drivers": drivers,
        "plan_converged": bool(result.plan_solution.converged),
        "deviation_converged": bool(result.deviation.converged),
        "deviation_rms": result.deviation_rms,
        "deviation_cost": float(result.deviation.cost),
        "start_iterations": len(result.start_moves) if result.start_moves else 1,
        "start_moves": [float(m) for m in result.start_moves],
        "start_stop": result.start_stop,
        "start_secant_passes": list(result.secant_passes),
        "start_prior_means": result.plan_game.initial_states.tolist(),
    }
    flags = result.plan.flags
    if flags is not None:
        extra["relinearised_steps"] = flags.relinearised_steps
        extra["uncertain_steps"] = flags.uncertain_steps
        extra["clipped_controls"] = flags.clipped_count
        extra["flag_passes"] = result.flag_passes
        extra["flags_settled"] = bool(result.flags_settled)
        extra["flag_moves"] = [float(m) for m in result.flag_moves]
    return extra


def check_model_options(options) -> None:
    """:class:`ValueError` unless an estimator's ``model``/``drivers``/``process_std`` options are
    valid (the option dataclasses' ``__post_init__`` calls it; the estimator turns it into an
    :class:`EstimatorError` naming the value)."""
    if options.model not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, got {options.model!r}")
    if options.drivers is not None:
        try:
            check_driver_model(options.drivers)
        except DriverModelError as exc:
            raise ValueError(str(exc)) from exc
    if options.process_std is not None:
        s = np.asarray(options.process_std, dtype=float)
        if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s < 0):
            raise ValueError(f"process_std must be three finite numbers >= 0 (x, y, θ), got {options.process_std!r}")


def told_driver_model(problem: Problem, drivers: str | None, process_noise_std) -> tuple[str, np.ndarray]:
    """The driver model the estimate assumes: ``drivers`` and ``process_noise_std`` if given (an
    estimator option), else what ``problem`` tells (:attr:`Problem.drivers`,
    :attr:`Problem.process_noise_std`), else open loop and :func:`default_process_std`.
    :class:`EstimatorError` naming a drivers kind the model cannot represent."""
    kind = drivers if drivers is not None else problem.drivers if problem.drivers is not None else DRIVER_MODELS[0]
    try:
        kind = check_driver_model(kind)
    except DriverModelError as exc:
        told = "the estimator's option" if drivers is not None else "the problem's drivers"
        raise EstimatorError(f"model 'plan-deviation': {told}: {exc}") from exc
    if process_noise_std is None:
        process_noise_std = problem.process_noise_std
    std = default_process_std() if process_noise_std is None else np.asarray(process_noise_std, dtype=float)
    return kind, std


def plan_deviation_estimate(problem: Problem, options, *, plan_solver: str, default_order=None, **ibr) -> Estimate:
    """The :class:`~estimators.base.Estimate` of ``model="plan-deviation"`` for an estimator with
    ``options`` (``drivers``, ``process_std``, ``max_iterations``, ``start_tol``,
    ``start_iterations``, ``covariances``). Diagnostics: ``converged`` (the plans' solve, the
    deviation LM and the start fixed point), ``potential``/``player_costs`` of the plans in the
    told game from their starts, ``ibr_rounds`` (the certificate's), and
    :func:`plan_deviation_extra` in ``extra`` (with ``covariance_time``/``covariance_issue``
    when ``covariances``)."""
    drivers, process_noise_std = told_driver_model(problem, options.drivers, options.process_std)
    result = solve_plan_deviation(
        problem,
        drivers=drivers,
        process_noise_std=process_noise_std,
        plan_solver=plan_solver,
        lm=LMOptions(max_iterations=options.max_iterations),
        start_tol=options.start_tol,
        start_iterations=options.start_iterations,
        covariances=options.covariances,
        **ibr,
    )
    extra = plan_deviation_extra(result, drivers)
    extra["process_std"] = [float(v) for v in process_noise_std]
    if default_order is not None:
        order = ibr.get("order")
        extra["order"] = list(order) if order is not None else list(default_order)
    if result.covariances is not None:
        extra.update(covariance_diagnostics(result.covariances))
    diagnostics = Diagnostics(
        converged=result.converged,
        wall_time=result.wall_time,
        lm_iterations=result.lm_iterations,
        ibr_rounds=result.ibr_rounds,
        potential=float(result.plan_solution.potential),
        player_costs=tuple(float(c) for c in result.plan_solution.costs),
        extra=extra,
    )
    cov = result.covariances
    covariances = Covariances(cov.states, cov.landmarks) if cov is not None else None
    return Estimate(result.states, result.controls, result.landmarks, diagnostics, covariances).check(problem)
