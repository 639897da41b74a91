"""Levenberg–Marquardt driven from Python on GTSAM's linearisation and linear solver.

Not GTSAM's LevenbergMarquardtOptimizer: inside GTSAM's C++ optimizers every CustomFactor
callback receives a deep copy of the whole ``Values`` (measured: ~150 µs per call at 1.4k
variables), while ``graph.linearize`` on a ``Values`` Python owns passes it without a copy.

Each iteration: prime the custom terms with the current arrays, let GTSAM linearise the
graph, add the damping ``λ‖δ‖²`` (unit-weight unary factors), let GTSAM eliminate and
solve, retract, and evaluate the objective of :mod:`gtpslam_env.game` at the candidate;
Python accepts the step if the objective decreased and adapts λ from the ratio of actual
to predicted decrease (Nielsen's rule). :func:`gtsam_levenberg_marquardt` runs GTSAM's
stock optimizer on the same problem, for comparison (see the solver benchmark).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from functools import lru_cache

import gtsam
import numpy as np
import scipy.sparse

from gtpslam_env.solver.factors import Arrays, LeastSquaresProblem, PairTerm
from gtpslam_env.solver.variables import Layout

EXTEND_RULES = ("auto", "double", "parabola")  # LMOptions.extend_rule


@dataclass(frozen=True)
class LMOptions:
    """Levenberg–Marquardt settings (costs are ``‖r‖²`` of the whitened residuals).

    λ moves on the grid ``lambda_initial · 10^e``: down one decade after a step that
    the linear model predicted well, up one, two, three… decades after consecutive
    rejections. Stops (converged) when an accepted step decreases the cost by less than
    ``relative_tol · cost + absolute_tol`` or its largest component (tangent units:
    metres, radians, rad/s) is below ``step_tol``; gives up (not converged) after
    ``max_iterations`` linearisations or when λ exceeds ``lambda_max``.

    ``extend_steps`` (off by default): after an accepted step that decreased the cost by
    more than ``extend_ratio`` times the linear model's prediction (the Gauss–Newton model
    overestimates the curvature along the step, as the 1/d interaction terms of a crowded
    road do, and undamped steps then shrink geometrically instead of converging), try the
    step scaled by 2, 4, … (at most ``max_step_scale``) while the cost keeps decreasing, and
    keep the best. Each try costs one objective evaluation, no linearisation.

    ``extend_rule`` picks the scales tried: ``"double"`` the sequence above;
    ``"parabola"`` a line search along the step that fits ``φ(t) = cost(x ⊕ tδ)`` by the
    parabola through ``φ(0)``, its exact slope ``φ'(0) = 2gᵀδ`` (``g`` the linearisation's
    gradient, which the Gauss–Newton model has right even where its curvature is wrong) and
    the last tried ``φ(t)``, tries its minimiser (at most ``max_step_scale``) and refits, at
    most ``max_extensions`` times while the cost keeps decreasing. On a quadratic whose
    curvature the model overestimates it lands on the minimum along the step in one try,
    where doubling stops at the last power of two below it. ``"auto"`` (default):
    :func:`levenberg_marquardt` takes ``"parabola"`` on a problem with a compressed pair term
    (:class:`~gtpslam_env.solver.factors.PairTerm`: the joint solves of a game with close-range
    terms, whose pair terms' neglected second-order part, negative across each pair's
    separation, makes the model overestimate the curvature along the step, see
    ``docs/speed.md``) and ``"double"`` on every other (the default world never builds a
    ``PairTerm``, so its iterations are unchanged); :func:`lm_step` called directly takes
    ``"double"`` for ``"auto"``.

    ``shrink_steps`` (off by default): the other side of ``extend_steps``. After an accepted
    step that decreased the cost by less than ``shrink_ratio`` times the linear model's
    prediction (the model underestimates the curvature along the step and the step
    overshoots, as it does along each pair's separation of the 1/d interaction terms, whose
    curvature there the Gauss–Newton model leaves out: the iterates then converge linearly
    at that overshoot), try the minimiser ``t`` in ``[0.1, 0.95)`` of the parabola through
    ``φ(0)``, the exact slope ``φ'(0) = 2gᵀδ`` and ``φ(1)`` (as ``"parabola"`` fits it) and
    keep ``x ⊕ tδ`` if its cost is lower. One objective evaluation, no linearisation; λ adapts
    from the unit step's ratio as without it.
    """

    max_iterations: int = 100
    relative_tol: float = 1e-8
    absolute_tol: float = 1e-10
    step_tol: float = 1e-6
    lambda_initial: float = 1.0
    lambda_min: float = 1e-9
    lambda_max: float = 1e12
    extend_steps: bool = False
    extend_ratio: float = 1.25
    max_step_scale: float = 64.0
    extend_rule: str = "auto"
    max_extensions: int = 3
    shrink_steps: bool = False
    shrink_ratio: float = 0.75

    def __post_init__(self) -> None:
        if self.extend_rule not in EXTEND_RULES:
            raise ValueError(f"LMOptions.extend_rule must be one of {EXTEND_RULES}, got {self.extend_rule!r}")
        if self.max_extensions < 1:
            raise ValueError(f"LMOptions.max_extensions must be >= 1, got {self.max_extensions!r}")
        if not 0.0 < self.shrink_ratio <= 1.0:
            raise ValueError(f"LMOptions.shrink_ratio must be in (0, 1], got {self.shrink_ratio!r}")


@dataclass(frozen=True)
class LMResult:
    """The best iterate of one LM run."""

    values: gtsam.Values
    arrays: Arrays
    cost: float
    initial_cost: float
    iterations: int  # linearisations
    converged: bool


@lru_cache(maxsize=1024)
def _unit_blocks(keys_dims: tuple[tuple[int, int], ...], lam: float) -> gtsam.GaussianFactorGraph:
    damp = gtsam.GaussianFactorGraph()
    scale = math.sqrt(lam)
    blocks = {d: np.eye(d) * scale for d in {d for _, d in keys_dims}}
    zeros = {d: np.zeros(d) for d in blocks}
    for key, d in keys_dims:
        damp.add(key, blocks[d], zeros[d])
    return damp


@lru_cache(maxsize=256)
def _damping(layout: Layout, lam: float) -> gtsam.GaussianFactorGraph:
    """The unary factors ``√λ·I δ = 0`` on every variable, assembled from per-player pieces
    (cached: IBR's best responses and the joint solves share them)."""
    damp = gtsam.GaussianFactorGraph()
    for i in layout.players:
        piece = Layout(
            players=(i,), free_initial=layout.free_initial, horizon=layout.horizon, control_dim=layout.control_dim
        )
        damp.push_back(_unit_blocks(tuple(piece.keys_with_dims()), lam))
    rest = Layout(
        players=(),
        free_initial=layout.free_initial,
        horizon=layout.horizon,
        landmarks=layout.landmarks,
        positions=layout.positions,
    )
    damp.push_back(_unit_blocks(tuple(rest.keys_with_dims()), lam))
    return damp


@dataclass
class LMState:
    """The iterate of a Python-driven LM loop: ``values``/``arrays`` at ``cost``; λ is
    ``lambda_initial · 10^exponent``."""

    values: gtsam.Values
    arrays: Arrays
    cost: float
    exponent: int = 0
    converged: bool = False
    gave_up: bool = False


def lm_step(
    state: LMState,
    linear: gtsam.GaussianFactorGraph,
    cost: Callable[[np.ndarray, np.ndarray, np.ndarray | None], float],
    arrays_of: Callable[[gtsam.Values], Arrays],
    layout: Layout,
    ordering: gtsam.Ordering,
    opts: LMOptions,
) -> None:
    """One LM iteration on the linearisation ``linear`` at ``state.values``: damp, solve,
    accept the first step that decreases ``cost`` (raising λ after each rejection), adapt λ;
    updates ``state`` (``converged``: the accepted step's decrease or size is below the
    tolerances, or the model predicts next to no decrease; ``gave_up``: λ above its maximum)."""
    gradient = linear.gradientAtZero().vector()  # one pass per linearisation (see model_decrease)
    raise_by = 1
    while True:
        damped, lam = damped_system(state, linear, layout, opts)
        if damped is None:
            return
        try:
            # Sequential elimination, not optimize()'s multifrontal: on these chain-and-step
            # graphs it is about a quarter faster, the same δ to round-off (docs/speed.md).
            delta = damped.eliminateSequential(ordering).optimize()
        except RuntimeError:  # indeterminant linear system: damp harder
            delta = None
        if delta is not None and try_step(state, delta, gradient, lam, cost, arrays_of, opts):
            return
        state.exponent += raise_by
        raise_by += 1


def damped_system(
    state: LMState, linear: gtsam.GaussianFactorGraph, layout: Layout, opts: LMOptions
) -> tuple[gtsam.GaussianFactorGraph | None, float]:
    """``linear`` with the LM's damping at ``state``'s λ (``lambda_initial · 10^exponent``, at least
    ``lambda_min``) and that λ; ``(None, λ)`` with ``state.gave_up`` set when λ is above ``lambda_max``.
    :func:`lm_step` and the start Newton loop (:mod:`gtpslam_env.solver.starts`) both damp by it."""
    lam = max(opts.lambda_initial * 10.0**state.exponent, opts.lambda_min)
    if lam > opts.lambda_max:
        state.gave_up = True
        return None, lam
    damped = gtsam.GaussianFactorGraph()
    damped.push_back(linear)
    damped.push_back(_damping(layout, lam))
    return damped, lam


def try_step(
    state: LMState,
    delta: gtsam.VectorValues,
    gradient: np.ndarray,
    lam: float,
    cost: Callable[[np.ndarray, np.ndarray, np.ndarray | None], float],
    arrays_of: Callable[[gtsam.Values], Arrays],
    opts: LMOptions,
) -> bool:
    """The LM's acceptance of the damped step ``delta`` (solved at λ = ``lam``; ``gradient`` the
    linearisation's gradient at zero, in ``delta.vector()``'s order) from ``state`` at ``state.cost``:
    True if it decreases ``cost`` (``state`` moves there, λ adapts, the step is extended if
    ``opts.extend_steps``) or if no decrease is left while the model predicts next to none
    (``state.converged``); False if rejected (raise λ and solve again). :func:`lm_step` and the
    start Newton loop (:mod:`gtpslam_env.solver.starts`) both accept steps by it."""
    step_vector = delta.vector()  # one copy out of GTSAM per tried step (0.3 ms on the default world's joint problem)
    predicted = model_decrease(gradient, step_vector, lam)
    candidate = state.values.retract(delta)
    cand_arrays = arrays_of(candidate)
    cand_cost = cost(*cand_arrays)
    actual = state.cost - cand_cost
    if actual > 0.0 and math.isfinite(cand_cost):
        rho = actual / predicted if predicted > 0.0 else 1.0
        if lam > opts.lambda_min:
            state.exponent -= 2 if rho > 0.75 else 1 if rho > 0.25 else 0
        if rho < 0.1:
            state.exponent += 1
        step = float(np.max(np.abs(step_vector))) if step_vector.size else 0.0
        if opts.extend_steps and rho > opts.extend_ratio:
            if opts.extend_rule == "parabola":
                slope = 2.0 * float(gradient @ step_vector)  # dφ/dt at t = 0 of φ(t) = cost(x ⊕ tδ)
                candidate, cand_arrays, cand_cost, scale = _line_search(
                    state.values, state.cost, slope, delta, candidate, cand_arrays, cand_cost, cost, arrays_of, opts
                )
            else:
                candidate, cand_arrays, cand_cost, scale = _extend(
                    state.values, delta, candidate, cand_arrays, cand_cost, cost, arrays_of, opts.max_step_scale
                )
            step *= scale
            actual = state.cost - cand_cost
        elif opts.shrink_steps and rho < opts.shrink_ratio:
            slope = 2.0 * float(gradient @ step_vector)
            candidate, cand_arrays, cand_cost, scale = _shrink(
                state.values, state.cost, slope, delta, candidate, cand_arrays, cand_cost, cost, arrays_of
            )
            step *= scale
            actual = state.cost - cand_cost
        state.values, state.arrays, state.cost = candidate, cand_arrays, cand_cost
        state.converged = actual <= opts.relative_tol * cand_cost + opts.absolute_tol or step <= opts.step_tol
        return True
    # No decrease while the model predicts next to none: at the optimum.
    if predicted <= opts.relative_tol * state.cost + opts.absolute_tol:
        state.converged = True
        return True
    return False


def model_decrease(gradient: np.ndarray, step: np.ndarray, lam: float) -> float:
    """The decrease ``‖b‖² − ‖Aδ − b‖²`` the linearisation ``Aδ ≈ b`` predicts for the damped
    Gauss–Newton step ``δ`` = ``step`` solving ``(AᵀA + λI)δ = −g``, ``g = −Aᵀb`` = ``gradient``
    (``VectorValues.vector()`` of ``gradientAtZero``, the same key order): ``−gᵀδ + λ‖δ‖²``.
    One gradient pass per linearisation instead of two error passes per tried step; the
    same figure to round-off."""
    return float(-(gradient @ step) + lam * (step @ step))


def _extend(values, delta, candidate, cand_arrays, cand_cost, cost, arrays_of, max_scale):
    """The best of ``values`` retracted by ``s·delta``, ``s`` = 1 (``candidate``), 2, 4, … ≤ ``max_scale``,
    stopping at the first ``s`` that does not decrease the cost; returns it and its ``s``."""
    best = (candidate, cand_arrays, cand_cost, 1.0)
    scale = 2.0
    while scale <= max_scale:
        trial = _trial(values, delta, scale, cost, arrays_of)
        if not _decreases(trial, best):
            break
        best = (*trial, scale)
        scale *= 2.0
    return best


def _shrink(values, cost0, slope, delta, candidate, cand_arrays, cand_cost, cost, arrays_of):
    """``shrink_steps``: ``values`` retracted by ``t·delta``, ``t`` the minimiser of the parabola
    through ``(0, cost0)`` with ``slope`` there and ``(1, cand_cost)`` if it is in ``[0.1, 0.95)``
    and its cost is below ``cand_cost``, else the unit step ``candidate``; returns it and its ``t``."""
    t = parabola_minimiser(cost0, slope, 1.0, cand_cost)
    if 0.1 <= t < 0.95:
        trial = _trial(values, delta, t, cost, arrays_of)
        if math.isfinite(trial[2]) and trial[2] < cand_cost:
            return (*trial, t)
    return candidate, cand_arrays, cand_cost, 1.0


def _trial(values, delta, scale, cost, arrays_of):
    """``values`` retracted by ``scale·delta``, its arrays and its cost."""
    trial = values.retract(delta.scale(scale))
    trial_arrays = arrays_of(trial)
    return trial, trial_arrays, cost(*trial_arrays)


def _decreases(trial, best) -> bool:
    return math.isfinite(trial[2]) and trial[2] < best[2]


def parabola_minimiser(cost0: float, slope: float, t: float, cost_t: float) -> float:
    """The minimiser of the parabola through ``(0, cost0)`` with slope ``slope`` (< 0) there and through
    ``(t, cost_t)``; ``inf`` if that parabola opens downwards or is a line (no minimum)."""
    curvature = (cost_t - cost0 - slope * t) / (t * t)
    return -slope / (2.0 * curvature) if curvature > 0.0 else math.inf


def _line_search(values, cost0, slope, delta, candidate, cand_arrays, cand_cost, cost, arrays_of, opts):
    """``extend_rule="parabola"``: the best of ``values`` retracted by ``t·delta``, ``t`` = 1
    (``candidate``, at ``cand_cost``) and the minimisers of the parabolas fitted to ``cost0``, the
    ``slope`` there and the last accepted ``t`` (at most ``opts.max_step_scale``, at most
    ``opts.max_extensions`` tries, stopping at the first that does not decrease the cost or is no
    longer than the best by 5 %); returns it and its ``t``."""
    best = (candidate, cand_arrays, cand_cost, 1.0)
    for _ in range(opts.max_extensions):
        scale = min(parabola_minimiser(cost0, slope, best[3], best[2]), opts.max_step_scale)
        if not scale > 1.05 * best[3]:
            break
        trial = _trial(values, delta, scale, cost, arrays_of)
        if not _decreases(trial, best):
            break
        best = (*trial, scale)
    return best


def sparse_jacobian(linear: gtsam.GaussianFactorGraph, n_cols: int) -> tuple[scipy.sparse.csr_matrix, np.ndarray]:
    """``A`` (CSR, ``n_cols`` columns, sorted-key order) and ``b`` of a whitened linear graph."""
    ijs = linear.sparseJacobian_()
    i, j, v = ijs[0].astype(np.int64) - 1, ijs[1].astype(np.int64) - 1, ijs[2]
    m = int(i.max()) + 1 if i.size else 0
    rhs = j == n_cols
    b = np.zeros(m)
    np.add.at(b, i[rhs], v[rhs])
    a = scipy.sparse.csr_matrix((v[~rhs], (i[~rhs], j[~rhs])), shape=(m, n_cols))
    return a, b


def linearize(problem: LeastSquaresProblem, values: gtsam.Values, arrays: Arrays) -> gtsam.GaussianFactorGraph:
    """``problem.graph`` linearised at ``values`` (whose full arrays are ``arrays``), its custom terms primed."""
    problem.prime(*arrays)
    try:
        return problem.graph.linearize(values)
    finally:
        problem.unprime()


def extend_rule_for(problem: LeastSquaresProblem) -> str:
    """What ``extend_rule="auto"`` resolves to on ``problem``: ``"parabola"`` if it has a
    :class:`~gtpslam_env.solver.factors.PairTerm`, else ``"double"``."""
    return "parabola" if any(isinstance(term, PairTerm) for term in problem.terms) else "double"


def levenberg_marquardt(problem: LeastSquaresProblem, options: LMOptions | None = None) -> LMResult:
    """Minimise ``problem.cost`` from ``problem.base`` with the Python-driven LM loop.

    Every accepted step decreases the cost, so the result is never worse than the start.
    """
    opts = options or LMOptions()
    values = problem.initial_values()
    arrays = problem.arrays(values)
    cost = initial_cost = problem.cost(*arrays)
    if values.size() == 0:
        return LMResult(values, arrays, cost, initial_cost, 0, True)
    ordering = problem.ordering if problem.ordering is not None else problem.graph.orderingCOLAMD()
    if opts.extend_rule == "auto":
        opts = replace(opts, extend_rule=extend_rule_for(problem))
    state = LMState(values, arrays, cost)
    iterations = 0
    while iterations < opts.max_iterations and not (state.converged or state.gave_up):
        linear = linearize(problem, state.values, state.arrays)
        iterations += 1
        lm_step(state, linear, problem.cost, problem.arrays, problem.layout, ordering, opts)
    return LMResult(state.values, state.arrays, state.cost, initial_cost, iterations, state.converged)


def gtsam_levenberg_marquardt(problem: LeastSquaresProblem, options: LMOptions | None = None) -> LMResult:
    """The same problem with GTSAM's stock C++ ``LevenbergMarquardtOptimizer`` (for comparison).

    GTSAM's relative/absolute error tolerances are set from ``options`` (its error is
    half our cost); the custom terms are evaluated unprimed, in their callbacks.
    """
    opts = options or LMOptions()
    values = problem.initial_values()
    initial_cost = problem.cost(*problem.arrays(values))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(opts.max_iterations)
    params.setRelativeErrorTol(opts.relative_tol)
    params.setAbsoluteErrorTol(0.5 * opts.absolute_tol)
    params.setlambdaInitial(opts.lambda_initial)
    params.setlambdaFactor(10.0)
    params.setlambdaLowerBound(opts.lambda_min)
    params.setlambdaUpperBound(opts.lambda_max)
    optimizer = gtsam.LevenbergMarquardtOptimizer(problem.graph, values, params)
    result = optimizer.optimize()
    arrays = problem.arrays(result)
    iterations = optimizer.iterations()
    return LMResult(result, arrays, problem.cost(*arrays), initial_cost, iterations, iterations < opts.max_iterations)
