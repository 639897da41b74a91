"""The bundle-adjustment baseline: one joint MAP solve without the other players' game terms."""

from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np

from estimators.base import Covariances, Diagnostics, Estimate, OptionsEstimator, check_problem
from estimators.initial import initial_guess
from gtpslam_env import game as game_terms
from gtpslam_env.angles import wrap_angle
from gtpslam_env.game import Measurements
from gtpslam_env.log import Problem
from gtpslam_env.solver.covariance import covariance_diagnostics, marginal_covariances
from gtpslam_env.solver.factors import (
    CustomTerm,
    DynamicsTerm,
    FixedPoseLandmarkTerm,
    LeastSquaresProblem,
    add_control_effort,
    add_heading,
    add_initial_prior,
    add_landmark_returns,
    add_lane_tracking,
    add_odometry,
    observed_landmarks,
)
from gtpslam_env.solver.lm import LMOptions, levenberg_marquardt
from gtpslam_env.solver.point_factors import PointRelativeTerm
from gtpslam_env.solver.variables import Layout


@dataclass(frozen=True)
class BundleAdjustmentOptions:
    max_iterations: int = 100  # LM linearisations
    heading_window: int = 3  # w: non-ego headings from the 2w positions around each step (w = 1: p_{k+1} − p_k)
    covariances: bool = False  # also recover the estimate's marginal covariances (costs extra time)

    def __post_init__(self) -> None:
        if self.max_iterations < 1 or self.heading_window < 1:
            raise ValueError(f"max_iterations and heading_window must be >= 1, got {self}")


class BundleAdjustment(OptionsEstimator):
    """Bundle adjustment: one joint MAP solve of the ego's trajectory, the map and where the
    other vehicles were, with no game prior on the other vehicles (the paper's §V baseline).

    The objective is the ego's objective ``L¹`` of :mod:`gtpslam_env.game` without its
    interaction terms: the ego's lane-tracking, heading and control-effort priors, its
    dynamics and its initial prior (only if its ``x_0`` is not known exactly; usually it
    is, and ``x_0`` is then held fixed), every landmark return and every inter-vehicle
    return. The non-ego players' priors, dynamics and initial-state priors and all
    interaction terms are left out.

    Without those terms a non-ego vehicle's heading enters no term (the inter-vehicle
    return ``R(θ_ego)ᵀ(p_j − p_ego)`` reads only its position), so the problem is made
    well posed by estimating only the non-ego vehicles' planar positions: one Point2
    variable per vehicle and step with at least one return. A non-ego vehicle whose
    initial state is known exactly (``known_initial_states="all"``) has its ``k = 0``
    position held fixed at that state instead. Landmarks never measured are not
    variables and stay at the common initial guess. The solve is the package's
    Python-driven Levenberg–Marquardt from the common initial guess
    (:func:`estimators.initial.initial_guess`).

    The rest of each non-ego trajectory is derived from the estimated positions:

    - steps with no return (and no known ``x_0``): positions linearly interpolated
      between the nearest estimated steps before and after; before the first (after the
      last) estimated step, the initial guess's track (dead reckoning from what is
      known of the initial state) shifted to meet the first (last) estimated position;
    - headings: ``θ_k = atan2`` of the least-squares direction of the ``2w`` positions
      ``p_{k−w+1} … p_{k+w}`` centred on the step ``k → k+1`` (``w = heading_window``,
      default 3; ``w = 1`` is ``p_{k+1} − p_k``, which under the Euler Dubins step points
      exactly along ``θ_k``), the window shifted inside ``0 … K`` at the ends; a known
      ``x_0``'s heading is kept;
    - controls: ``u_k = wrap(θ_{k+1} − θ_k) / dt``.

    A non-ego vehicle with no return at all and no known initial state has nothing to
    estimate it from: it keeps the initial guess (dead reckoning), and is listed in
    ``diagnostics.extra["unobserved_vehicles"]``. A solve that does not converge returns
    its best iterate with ``diagnostics.converged`` False.

    Diagnostics: ``lm_iterations``, ``converged``, ``wall_time``; ``potential`` is NaN
    (bundle adjustment has no game potential) and ``player_costs`` empty; ``extra`` holds
    ``map_cost`` and ``initial_cost`` (the objective above, ``‖r‖²`` of the whitened
    residuals, at the estimate and at the initial guess), ``unobserved_vehicles`` and
    ``interpolated_steps`` (per vehicle, the steps whose position was filled in).

    Covariances (option ``covariances=True``; off by default, and then nothing more is
    computed): ``estimate.covariances`` holds the Laplace approximation of the MAP
    posterior, the inverse Gauss–Newton Hessian of the objective above at the estimate
    (GTSAM ``Marginals`` on the graph linearised there; :mod:`gtpslam_env.solver.covariance`),
    in the world frame. The ego's states and the landmarks get their marginals; a non-ego
    vehicle's estimated positions get their 2×2 position block with the heading row and
    column NaN (its heading is derived from the track, not estimated); filled-in positions
    and everything of an unobserved vehicle are NaN; a known ``x_0`` is zero. ``extra``
    then also holds ``covariance_time`` [s] (not in ``wall_time``, which stays the
    estimate's own time) and ``covariance_issue`` (``""``, or why a covariance is not
    positive definite).
    """

    name = "bundle-adjustment"
    Options = BundleAdjustmentOptions

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        start = time.perf_counter()
        states, controls, landmarks = initial_guess(problem)
        ls = build_bundle_adjustment(problem, states, controls, landmarks)
        result = levenberg_marquardt(ls, LMOptions(max_iterations=self._options.max_iterations))
        states, controls, landmarks = result.arrays
        # at the LM result, before the non-ego tracks are filled in (that writes into these arrays)
        cov = marginal_covariances(ls, result.arrays) if self._options.covariances else None
        estimated = set(ls.layout.positions)
        guess = ls.base[0]
        unobserved, filled = [], {}
        g = problem.game
        for j in range(problem.n_players):
            if j == problem.observer:
                continue
            known = np.array([(j, k) in estimated for k in range(g.horizon + 1)])
            if g.fixed_initial(j):
                known[0] = True
            if not known.any():
                unobserved.append(j)
                continue
            positions = fill_positions(states[j, :, :2], guess[j, :, :2], known)
            headings = headings_from_track(positions, self._options.heading_window)
            if g.fixed_initial(j):
                headings[0] = g.initial_states[j, 2]
            states[j, :, :2] = positions
            states[j, :, 2] = headings
            controls[j] = wrap_angle(np.diff(headings)) / g.dt
            filled[j] = [int(k) for k in np.flatnonzero(~known)]
        diagnostics = Diagnostics(
            converged=bool(result.converged),
            wall_time=time.perf_counter() - start - (cov.wall_time if cov is not None else 0.0),
            lm_iterations=int(result.iterations),
            potential=float("nan"),
            player_costs=(),
            extra={
                "map_cost": float(result.cost),
                "initial_cost": float(result.initial_cost),
                "unobserved_vehicles": unobserved,
                "interpolated_steps": filled,
                **(covariance_diagnostics(cov) if cov is not None else {}),
            },
        )
        covariances = Covariances(cov.states, cov.landmarks) if cov is not None else None
        return Estimate(states, controls, landmarks, diagnostics, covariances).check(problem)


def build_bundle_adjustment(
    problem: Problem, states: np.ndarray, controls: np.ndarray, landmarks: np.ndarray
) -> LeastSquaresProblem:
    """The bundle-adjustment least-squares problem (see :class:`BundleAdjustment`) at the
    initial guess ``states`` ``(N, K+1, 3)``, ``controls`` ``(N, K)``, ``landmarks`` ``(L, 2)``.

    Its ``cost`` is ``game.player_cost(observer, …)`` of the game without interactions:
    the ego's objective, which holds every return of the observer.
    """
    g, ego, obs = problem.game, problem.observer, problem.measurements
    n, horizon = g.n_players, g.horizon
    rel = obs.relative_returns
    fixed = np.array([g.fixed_initial(i) for i in range(n)])
    free_position = ~((rel.step == 0) & fixed[rel.target])
    targets, steps = rel.target[free_position].tolist(), rel.step[free_position].tolist()
    positions = tuple(sorted(set(zip(targets, steps, strict=True))))
    layout = Layout(
        players=(ego,),
        free_initial=tuple(bool(not f) for f in fixed),
        horizon=horizon,
        landmarks=observed_landmarks(obs, ego),
        positions=positions,
    )
    states = np.array(states, dtype=float)
    for i in np.flatnonzero(fixed):
        states[i, 0] = g.initial_states[i]
    base = (states, np.array(controls, dtype=float), np.array(landmarks, dtype=float))

    graph = gtsam.NonlinearFactorGraph()
    first = layout.first_step(ego)
    if first == 0:
        add_initial_prior(graph, ego, g)
    add_lane_tracking(graph, ego, g, range(first, horizon + 1))
    add_heading(graph, ego, g, range(first, horizon + 1))
    add_control_effort(graph, ego, g)
    add_odometry(graph, obs.odometry.select(obs.odometry.observer == ego))
    terms: list[CustomTerm] = [DynamicsTerm(ego, g, layout, states)]
    lm = obs.landmark_returns
    pose_var = lm.step >= first
    add_landmark_returns(graph, lm.select(pose_var))
    if not pose_var.all():
        terms.append(FixedPoseLandmarkTerm(lm.select(~pose_var), states))
    if len(rel):
        terms.append(PointRelativeTerm(rel, layout, states))
    for term in terms:
        for factor in term.factors:
            graph.add(factor)

    game = g.without_interactions()
    measurements = Measurements(landmark_returns=lm, relative_returns=rel, odometry=obs.odometry)

    def cost(s, u, lms):
        return game_terms.player_cost_value(ego, s, u, game, landmarks=lms, measurements=measurements)

    return LeastSquaresProblem(graph=graph, layout=layout, terms=terms, base=base, cost=cost)


def fill_positions(estimated: np.ndarray, guess: np.ndarray, known: np.ndarray) -> np.ndarray:
    """Positions ``(K+1, 2)``: ``estimated`` where ``known``, linear interpolation between known
    steps, and before the first (after the last) known step ``guess`` shifted to meet it."""
    out = np.array(estimated, dtype=float)
    steps = np.arange(len(out))
    idx = np.flatnonzero(known)
    for c in range(2):
        out[:, c] = np.interp(steps, idx, out[idx, c])
    lo, hi = idx[0], idx[-1]
    out[:lo] = guess[:lo] + (out[lo] - guess[lo])
    out[hi + 1 :] = guess[hi + 1 :] + (out[hi] - guess[hi])
    return out


def headings_from_track(positions: np.ndarray, window: int) -> np.ndarray:
    """Headings ``(K+1,)`` of a track ``(K+1, 2)``: for each step ``k`` the direction of the
    least-squares line through the ``2·window`` positions centred on ``k → k+1``."""
    k1 = len(positions)
    m = min(2 * window, k1)
    lo = np.clip(np.arange(k1) - window + 1, 0, k1 - m)
    idx = lo[:, None] + np.arange(m)[None, :]  # (K+1, m)
    t = np.arange(m) - 0.5 * (m - 1)
    slope = np.einsum("j,kjc->kc", t, positions[idx])
    return np.arctan2(slope[:, 1], slope[:, 0])
