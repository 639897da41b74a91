"""Online GTP-SLAM: the estimation game's potential grown step by step with GTSAM's ISAM2,
its equilibrium certified by iterative best response on a schedule.

At step ``k`` the estimator adds to one ``gtsam.ISAM2`` only the factors and values that
are new at ``k`` (never the graph so far again: that would count factors twice):

- every growing player's game terms at ``k``: the dynamics step ``x_{k−1}, u_{k−1} → x_k``,
  the control effort on ``u_{k−1}``, lane tracking and heading at ``x_k`` and the 1/d
  interactions between the growing players at ``k`` (at ``k = 0`` the start priors);
- the observer's returns at ``k``: landmark returns (``BearingRangeFactor2D``),
  inter-vehicle returns and odometry.

The factors are the solver's own (:mod:`gtpslam_env.solver.factors`): native GTSAM factors
where one fits (priors, lane, heading, effort, odometry, landmark returns), its
``CustomTerm`` groups for the dynamics, the interactions and the inter-vehicle returns. ISAM2
never calls a custom factor (inside GTSAM each callback receives a deep copy of the whole
``Values``): each is linearised from Python, its term evaluated vectorised at the
variables' linearisation point, and handed to ISAM2 as a native ``LinearContainerFactor``.
When a variable's estimate leaves its linearisation point by more than
``relinearize_threshold`` (checked every ``relinearize_skip`` steps), the custom factors on
it are linearised again there and swapped in (``removeFactorIndices``): ISAM2's own
relinearisation rule, run in Python for these factors; ISAM2 relinearises the native ones
with the same threshold. New variables start at the prediction from the current estimate
(the dynamics step with the measured or the last estimated yaw rate); a landmark first
returned at ``k`` starts where that return places it from the predicted observer pose; keys
stay (landmarks are keyed by the log's ids).

Because the potential's minimiser is a Nash equilibrium of the estimation game (the paper's
Lemma 1), ISAM2's estimate is the equilibrium's candidate. It is *certified* at steps
``certify_every, 2·certify_every, …`` and at the last step: IBR
(:func:`gtpslam_env.solver.solve_ibr`) runs on the problem so far (the game cut to steps
``0 … k`` and the returns so far), warm-started from the ISAM2 estimate; the estimate
answered at a certified step is IBR's. Before IBR, polishing ISAM2 iterations relinearise
every variable that moved more than ``polish_threshold`` until an iteration moves no
variable more than ``polish_tol`` (at most ``polish_iterations``; Gauss–Newton converges
quadratically: measured, one iteration that moves less than 1 cm leaves the estimate
within 0.2 mm of the minimiser): IBR's best
responses are ill-conditioned (a weakly held common mode) and, measured, move metres from an
estimate a centimetre off the minimiser, but not from a polished one. ``extra`` records
which steps were certified, IBR's rounds and ``last_round_cost_drop``.

Starts (``starts="conditional"``, as the batch ``gtp-slam``): each uncertain start's prior
mean is moved to cancel the game's push on it (:mod:`gtpslam_env.solver.starts`). Online
the batch's fixed point is spread over the certifications: at an intermediate certified
step, after IBR, one fixed-point iteration at IBR's equilibrium
(:func:`~gtpslam_env.solver.starts.equilibrium_push` on the problem so far) moves the
priors, swapped inside ISAM2 (``removeFactorIndices``) for the steps that follow; at the
last step the fixed point (push, swap, polish) runs until the start estimate moves less
than ``start_tol`` prior σ (at most ``start_iterations`` times; warm, it takes one or two)
and IBR certifies that game, the batch's. If the polish there does not converge, or the fixed
point does not, the last step instead runs the batch's fixed point on joint LM solves,
warm-started at the online estimate (``extra["start_fallback"]``): with vehicles nothing
measures (sparse sensing) ISAM2's undamped Gauss–Newton stalls on their weak modes, and the
online fixed point on an unconverged estimate had ended 1.6 m from the batch's (seed 0, 60
steps, σ 0.5; with the fallback 1 mm). With every vehicle in view it is not needed.
``starts="free"`` leaves the priors unmoved.

A vehicle that is no longer returned (returned before, then ``finish_after`` consecutive
steps without an inter-vehicle return of it; for the observer, without any return of its
own) has finished
(crashed, left the road): its variables stop growing, its later states are the coasting
prediction (zero yaw rate), and returns of it that still arrive are dropped (counted in
``extra["dropped_returns"]``). ``finish_after=None`` keeps every vehicle growing with the game's
terms (as the batch estimators do); the default ``"auto"`` is 1 when the start says every vehicle
is always in view (:attr:`~estimators.online.OnlineStart.vehicles_always_in_view`) and None
when it is not (a limited ``vehicle_sensing_range`` or field of view: vehicles leave and
re-enter view, and going unreturned does not mean finished). The
certification's IBR runs on the batch formulation of the problem so far (every player over
every step), so past a finish it also predicts the finished vehicle's tail by the game.

An update that fails (GTSAM raises or the estimate is not finite) keeps the last estimate
extended by the prediction, answers ``converged=False`` with the reason in
``extra["failure"]``, and the next update rebuilds ISAM2 from every factor so far.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields, replace
from typing import Any, Literal

import gtsam
import numpy as np

from estimators.base import EstimatorError, OptionsEstimator
from estimators.estimation_game import last_round_cost_drop
from estimators.online import OnlineEstimate, OnlineStart, StepReturns
from gtpslam_env import dynamics, sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.game import Game, Observations
from gtpslam_env.measurements import (
    LandmarkReturns,
    OdometryReturns,
    RelativeReturns,
    empty_landmark_returns,
    empty_odometry_returns,
    empty_relative_returns,
)
from gtpslam_env.solver import LMOptions, default_order, solve_ibr, solve_potential
from gtpslam_env.solver.factors import (
    CustomTerm,
    DynamicsTerm,
    FixedPoseLandmarkTerm,
    InteractionTerm,
    RelativeTerm,
    add_control_effort,
    add_heading,
    add_initial_prior,
    add_landmark_returns,
    add_lane_tracking,
    add_odometry,
)
from gtpslam_env.solver.starts import (
    anderson_step,
    equilibrium_push,
    shifted_push,
    shifted_start_priors,
    solve_start_conditioned,
)
from gtpslam_env.solver.variables import STRIDE, Layout, control_key, landmark_key, state_key

ANDERSON_MEMORY = 3  # iterations the last step's start fixed point mixes (as the batch's)


@dataclass(frozen=True)
class GTPSLAMOnlineOptions:
    certify_every: int = 50  # IBR certification every this many steps (and at the last); 0: last step only
    starts: Literal["conditional", "free"] = "conditional"
    relinearize_threshold: float = 0.05  # [m, rad, rad/s] relinearise a variable that moved more than this
    relinearize_skip: int = 1  # ISAM2: check for relinearisation every this many updates
    polish_iterations: int = 10  # at most this many polishing ISAM2 iterations (no new factors) per solve
    polish_tol: float = 0.01  # [m, rad, rad/s] polishing stops after an iteration that moved nothing more
    polish_threshold: float = 1e-4  # [m, rad, rad/s] a polishing iteration relinearises what moved more
    # steps without a return after which a vehicle has finished; None: never; "auto": 1 if the
    # start says every vehicle is always in view (OnlineStart.vehicles_always_in_view), else None
    finish_after: int | None | Literal["auto"] = "auto"
    order: tuple[int, ...] | None = None  # IBR's 0-based player order; None: non-ego players, then the ego
    tol: float = 1e-3  # [m] IBR position/landmark tolerance
    max_rounds: int = 20  # IBR rounds per certification
    max_iterations: int = 100  # per LM solve inside IBR
    start_tol: float = 0.05  # [prior σ] the last step's start fixed point stops below this move
    start_iterations: int = 8  # at most this many start fixed-point iterations at the last step

    def __post_init__(self) -> None:
        if self.certify_every < 0 or self.relinearize_skip < 1 or self.polish_iterations < 0:
            raise ValueError(f"certify_every, polish_iterations must be >= 0 and relinearize_skip >= 1, got {self}")
        if self.polish_threshold <= 0 or self.polish_tol <= 0:
            raise ValueError(f"polish_threshold and polish_tol must be > 0, got {self}")
        if self.relinearize_threshold <= 0 or self.tol <= 0 or self.max_rounds < 1 or self.max_iterations < 1:
            raise ValueError(f"relinearize_threshold, tol must be > 0, max_rounds, max_iterations >= 1, got {self}")
        f = self.finish_after
        if not (f is None or f == "auto" or (isinstance(f, int) and not isinstance(f, bool) and f >= 1)):
            raise ValueError(f"finish_after = {f!r} is invalid: expected an integer >= 1, None or 'auto'")
        if self.start_tol <= 0 or self.start_iterations < 1:
            raise ValueError(f"start_tol must be > 0 and start_iterations >= 1, got {self}")


def _cut(game: Game, k: int) -> Game:
    """``game`` over steps ``0 … k`` (its lane targets cut)."""
    return game.window(0, k)


class GTPSLAMOnline(OptionsEstimator):
    """Online GTP-SLAM (see the module docstring): ``start``, then ``update`` once per step.

    Options: ``certify_every`` (IBR certification every this many steps and at the last;
    0: the last step only), ``starts`` (``"conditional"``, default, or ``"free"``),
    ``relinearize_threshold``/``relinearize_skip`` (relinearisation), ``polish_threshold``/
    ``polish_iterations``/``polish_tol`` (the polishing ISAM2 iterations before a certification),
    ``finish_after`` (steps without a return after which a vehicle seen before has
    finished; None: never; ``"auto"``, default: 1 with every vehicle always in view, else
    None), ``order``/``tol``/``max_rounds``/``max_iterations`` (IBR's, as for ``gtp-slam``),
    ``start_tol``/``start_iterations``
    (the start fixed point at the last step).

    ``OnlineEstimate.extra`` of each update: ``custom_linearizations`` (custom factors
    linearised from Python this update: new ones and those whose variables moved),
    ``custom_callbacks`` (custom factor evaluations: equal to it, none happens inside ISAM2),
    ``factors_recalculated`` and ``variables_relinearized`` (ISAM2's result: the native and
    ``LinearContainerFactor`` factors it relinearised), ``new_factors``, ``grown_steps`` (per
    player, the last step that is a variable), ``dropped_returns``, ``time_build``/
    ``time_linearise``/``time_isam2``/``time_estimate`` [s] (where the update's time went),
    ``certified`` (whether this step was certified), ``certified_steps`` (so far) and, at a
    certification, ``ibr_rounds``, ``ibr_converged``, ``last_round_cost_drop``,
    ``first_round_change`` [m] (how far IBR's first round moved the polished ISAM2 estimate),
    ``certify_time`` [s], ``start_prior_means``/``start_prior_shift`` (the certified game's
    start prior means, and per player their shift in prior σ), ``start_moves`` (per start
    fixed-point iteration, in prior σ), ``start_fallback`` (the last step ran the batch's fixed
    point), ``polish_iterations``; ``failure`` on a failed update, ``certify_failure``
    when a certification raised (the ISAM2 estimate is answered).

    The answer at a certified step is IBR's equilibrium of the problem so far
    (:func:`estimators.online.cut_problem`) with the start priors ``start_prior_means``.
    """

    name = "gtp-slam-online"
    Options = GTPSLAMOnlineOptions

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self._last: OnlineEstimate | None = None

    # --- the online contract -------------------------------------------------------

    def start(self, start: OnlineStart) -> None:
        """Begin an episode: nothing is estimated yet."""
        o = self._options
        game = start.game
        n = game.n_players
        if o.order is not None and sorted(o.order) != list(range(n)):
            raise EstimatorError(
                f"estimator {self.name!r}: order={o.order!r} is not a permutation of the players 0..{n - 1}"
            )
        self._start = start
        self._game = game  # the nominal game; self._solved has the moved start priors
        self._solved = game
        self._layout = Layout(
            players=tuple(range(n)),
            free_initial=tuple(not game.fixed_initial(i) for i in range(n)),
            horizon=game.horizon,
        )
        k1 = game.horizon + 1
        self._states = np.zeros((n, k1, 3))
        self._states[:, 0] = game.initial_states
        self._controls = np.zeros((n, game.horizon))
        self._base = self._states.copy()  # constants: the known starts
        self._dynamics = [DynamicsTerm(i, game, self._layout, self._base) for i in range(n)]
        self._interactions: dict[tuple[int, ...], InteractionTerm] = {}
        self._terms: list[CustomTerm] = list(self._dynamics)  # the factors hold their terms weakly
        self._grown = np.full(n, -1, dtype=np.int64)
        self._live = np.ones(n, dtype=bool)
        finish = self._options.finish_after
        self._finish_after = (1 if start.vehicles_always_in_view else None) if finish == "auto" else finish
        self._silent = np.zeros(n, dtype=np.int64)
        self._seen = np.zeros(n, dtype=bool)
        self._landmarks: dict[int, np.ndarray] = {}
        self._prior_indices: list[int] = []
        self._prior_factors = gtsam.NonlinearFactorGraph()
        self._all = gtsam.NonlinearFactorGraph()  # every native factor committed but the priors, for a rebuild
        self._custom: dict[tuple, gtsam.CustomFactor] = {}  # every custom factor, by id
        self._term_of: dict[tuple, CustomTerm] = {}  # the term that evaluates it
        self._keys: dict[int, tuple] = {}  # key -> ("x"|"u", player, step) or ("l", id)
        self._custom_index: dict[tuple, int] = {}  # its linearisation's factor index in ISAM2
        self._touch: dict[int, list[tuple]] = {}  # key -> ids of the custom factors on it
        self._relinearise: set[tuple] = set()  # custom factors to (re)linearise at the next commit
        self._lin_states = self._states.copy()  # where the custom factors are linearised
        self._lin_controls = self._controls.copy()
        self._lin_landmarks: dict[int, np.ndarray] = {}
        self._pending = gtsam.NonlinearFactorGraph()  # added but not yet in ISAM2 (after a failure)
        self._pending_values = gtsam.Values()
        self._priors_in = False
        self._broken = False
        self._isam = self._new_isam()
        self._lm_returns: list[LandmarkReturns] = []
        self._rel_returns: list[RelativeReturns] = []
        self._odo_returns: list[OdometryReturns] = []
        self._certified: list[int] = []
        self._dropped = 0
        self._last: OnlineEstimate | None = None

    def update(self, returns: StepReturns) -> OnlineEstimate:
        """Add step ``returns.step``'s factors, update ISAM2, certify on schedule; the estimate."""
        if not hasattr(self, "_start"):
            raise EstimatorError(f"estimator {self.name!r}: update() before start()")
        k = returns.step
        expected = 0 if self._last is None else self._last.step + 1
        if k != expected:
            raise EstimatorError(f"estimator {self.name!r}: returns of step {k} arrived, expected step {expected}")
        self._certificate = None
        self._times = dict.fromkeys(("build", "linearise", "isam2", "estimate"), 0.0)
        t0 = time.perf_counter()
        growing = self._growing(returns)
        graph, values = self._step_factors(k, growing, returns)
        self._pending.push_back(graph)
        self._pending_values.insert(values)
        callbacks = self._callbacks()
        self._linearised = 0
        extra: dict[str, Any] = {"new_factors": int(graph.size()) + len(self._relinearise)}
        if k % self._options.relinearize_skip == 0:
            self._mark_moved(self._options.relinearize_threshold)
        self._times["build"] += time.perf_counter() - t0
        converged = True
        try:
            result = self._commit()
            extra["factors_recalculated"] = int(result.getFactorsRecalculated())
            extra["variables_relinearized"] = int(result.getVariablesRelinearized())
            self._read_estimate()
        except (RuntimeError, ValueError, FloatingPointError) as exc:
            converged = False
            self._broken = True
            extra["failure"] = f"{type(exc).__name__}: {exc}"
        extra["custom_linearizations"] = int(self._linearised)
        extra["custom_callbacks"] = self._callbacks() - callbacks
        last = k == self._game.horizon
        certify = converged and (
            last or (self._options.certify_every and k > 0 and k % self._options.certify_every == 0)
        )
        extra["certified"] = False
        if certify:
            try:
                extra.update(self._certify(k, last))
            except (RuntimeError, ValueError, FloatingPointError, np.linalg.LinAlgError) as exc:
                self._certificate = None
                extra["certify_failure"] = f"{type(exc).__name__}: {exc}"
        extra["certified_steps"] = list(self._certified)
        extra["grown_steps"] = self._grown.tolist()
        extra["dropped_returns"] = int(self._dropped)
        extra.update({f"time_{name}": float(t) for name, t in self._times.items()})
        states, controls = self._extended(k)
        ids = np.array(sorted(self._landmarks), dtype=np.int64)
        lms = np.array([self._landmarks[j] for j in ids.tolist()], dtype=float).reshape(-1, 2)
        if certify and self._certificate is not None:
            states, controls, lms = self._certificate
        self._last = OnlineEstimate(k, states, controls, ids, lms, converged=converged, extra=extra)
        return self._last

    def current(self) -> OnlineEstimate:
        """The estimate after the last update."""
        if self._last is None:
            raise EstimatorError(f"estimator {self.name!r}: no step has been fed yet")
        return self._last

    # --- growing the graph -------------------------------------------------------------

    def _new_isam(self) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self._options.relinearize_threshold)
        params.relinearizeSkip = self._options.relinearize_skip
        return gtsam.ISAM2(params)

    def _growing(self, returns: StepReturns) -> list[int]:
        """The players whose state ``x_k`` becomes a variable (or, at ``k = 0``, is known) now."""
        k, n = returns.step, self._start.n_players
        if k == 0:
            return list(range(n))
        ego = self._start.observer
        returned = np.zeros(n, dtype=bool)
        returned[np.asarray(returns.vehicles.target, dtype=np.int64)] = True
        returned[ego] = bool(len(returns.landmarks) or len(returns.vehicles) or len(returns.odometry))
        self._seen |= returned
        self._silent = np.where(returned, 0, self._silent + 1)
        if self._finish_after is not None:
            self._live &= ~self._seen | (self._silent < self._finish_after)
        return [i for i in range(n) if self._live[i]]

    def _predict(self, i: int, k: int, odometry: OdometryReturns) -> tuple[np.ndarray, float]:
        """Player ``i``'s predicted ``x_k`` and ``u_{k−1}``: the measured yaw rate, else the last estimated one."""
        rows = odometry.select(odometry.observer == i)
        if len(rows):
            u = float(rows.values[0])
        else:
            u = float(self._controls[i, k - 2]) if k >= 2 else 0.0
        g = self._game
        return dynamics.step(self._states[i, k - 1], u, g.speed[i], g.dt), u

    def _callbacks(self) -> int:
        """The custom-factor callbacks answered so far (every term's :attr:`CustomTerm.evaluations`)."""
        return int(sum(t.evaluations for t in self._terms))

    def _interaction(self, players: tuple[int, ...]) -> InteractionTerm:
        term = self._interactions.get(players)
        if term is None:
            pairs = [(a, b) for a in players for b in players if a < b]
            term = InteractionTerm(pairs, self._game, self._layout, self._base)
            self._interactions[players] = term
            self._terms.append(term)
        return term

    def _step_factors(self, k: int, growing: list[int], returns: StepReturns):
        game, graph, values = self._game, gtsam.NonlinearFactorGraph(), gtsam.Values()
        grow = set(growing)
        for i in growing:
            if k == 0:
                if not game.fixed_initial(i):
                    add_initial_prior(self._prior_factors, i, game)
                    x = game.initial_states[i]
                    values.insert(state_key(i, 0), gtsam.Pose2(*map(float, x)))
                    add_lane_tracking(graph, i, game, [0])
                    add_heading(graph, i, game, [0])
            else:
                x, u = self._predict(i, k, returns.odometry)
                self._states[i, k], self._controls[i, k - 1] = x, u
                self._lin_states[i, k], self._lin_controls[i, k - 1] = x, u
                values.insert(state_key(i, k), gtsam.Pose2(*map(float, x)))
                values.insert(control_key(i, k - 1), np.array([u]))
                self._add_custom(("d", i, k - 1), self._dynamics[i], k - 1)
                add_control_effort(graph, i, game, [k - 1])
                add_lane_tracking(graph, i, game, [k])
                add_heading(graph, i, game, [k])
            self._grown[i] = k
        if game.interactions and len(growing) > 1:
            term = self._interaction(tuple(growing))
            m = term.factor_at(k)
            if m is not None:
                self._add_custom(("i", k), term, m)
        ego = self._start.observer
        odo = returns.odometry
        if ego in grow and len(odo):
            add_odometry(graph, odo)
            self._odo_returns.append(odo)
        elif len(odo):
            self._dropped += len(odo)
        rel = returns.vehicles
        keep = np.isin(rel.target, growing) & (ego in grow)
        self._dropped += int((~keep).sum())
        rel = rel.select(keep)
        if len(rel):
            term = RelativeTerm(rel, self._layout, self._base)
            self._terms.append(term)
            for m in range(len(term.factors)):
                self._add_custom(("r", k, m), term, m)
            self._rel_returns.append(rel)
        lm = returns.landmarks
        if len(lm) and ego not in grow:
            self._dropped += len(lm)
        elif len(lm):
            pose = self._states[ego, k]
            for row in range(len(lm)):
                j = int(lm.landmark[row])
                if j not in self._landmarks:
                    self._landmarks[j] = sensors.landmark_from_range_bearing(pose, lm.values[row])
                    self._lin_landmarks[j] = self._landmarks[j].copy()
                    values.insert(landmark_key(j), np.array(self._landmarks[j], dtype=float))
            if k >= self._layout.first_step(ego):
                add_landmark_returns(graph, lm)
            else:  # from the known start: a constant pose
                term = FixedPoseLandmarkTerm(lm, self._base)
                self._terms.append(term)
                for m in range(len(term.factors)):
                    self._add_custom(("l", k, m), term, m)
            self._lm_returns.append(lm)
        return graph, values

    def _add_custom(self, fid: tuple, term: CustomTerm, m: int) -> None:
        factor = term.factors[m]
        self._custom[fid] = factor
        self._term_of[fid] = term
        self._relinearise.add(fid)
        for key in factor.keys():
            self._touch.setdefault(key, []).append(fid)

    def _lin_value(self, key: int, values: gtsam.Values) -> None:
        info = self._keys.get(key)
        if info is None:
            sym = gtsam.Symbol(key)
            kind, index = chr(sym.chr()), sym.index()
            info = self._keys[key] = (kind, index) if kind == "l" else (kind, *divmod(index, STRIDE))
        if info[0] == "l":
            values.insert(key, np.array(self._lin_landmarks[info[1]], dtype=float))
        elif info[0] == "x":
            values.insert(key, gtsam.Pose2(*map(float, self._lin_states[info[1], info[2]])))
        else:
            values.insert(key, np.array([self._lin_controls[info[1], info[2]]]))

    def _mark_moved(self, threshold: float) -> None:
        """Move the linearisation point of every variable whose estimate left it by more than
        ``threshold`` (tangent units) to the estimate; mark the custom factors on it."""
        moved: list[int] = []
        for i in range(self._start.n_players):
            first, last = self._layout.first_step(i), int(self._grown[i])
            if last < first:
                continue
            d = self._states[i, first : last + 1] - self._lin_states[i, first : last + 1]
            d[:, 2] = wrap_angle(d[:, 2])
            for k in (np.flatnonzero(np.abs(d).max(axis=1) > threshold) + first).tolist():
                self._lin_states[i, k] = self._states[i, k]
                moved.append(state_key(i, k))
            du = np.abs(self._controls[i, :last] - self._lin_controls[i, :last])
            for k in np.flatnonzero(du > threshold).tolist():
                self._lin_controls[i, k] = self._controls[i, k]
                moved.append(control_key(i, k))
        for j, lin in self._lin_landmarks.items():
            if np.abs(self._landmarks[j] - lin).max() > threshold:
                self._lin_landmarks[j] = self._landmarks[j].copy()
                moved.append(landmark_key(j))
        for key in moved:
            self._relinearise.update(self._touch.get(key, ()))

    def _linearised_customs(self, fids: list[tuple]) -> gtsam.NonlinearFactorGraph:
        """The custom factors ``fids`` linearised from Python at their variables' linearisation
        points (no ``Values`` copy), each as a native ``LinearContainerFactor``."""
        t0 = time.perf_counter()
        graph, point = gtsam.NonlinearFactorGraph(), gtsam.Values()
        terms: dict[int, CustomTerm] = {}
        for fid in fids:
            factor = self._custom[fid]
            graph.add(factor)
            term = self._term_of[fid]
            terms[id(term)] = term
            for key in factor.keys():
                if not point.exists(key):
                    self._lin_value(key, point)
        # every term evaluated once, vectorised, at the linearisation point; steps not yet
        # grown hold placeholders (their rows are never read)
        ids = list(self._lin_landmarks)
        lms = np.zeros((max(ids, default=-1) + 1, 2))
        for j in ids:
            lms[j] = self._lin_landmarks[j]
        with np.errstate(all="ignore"):
            for term in terms.values():
                term.prime(self._lin_states, self._lin_controls, lms)
        try:
            linear = graph.linearize(point)
        finally:
            for term in terms.values():
                term.unprime()
        self._times["linearise"] += time.perf_counter() - t0
        out = gtsam.NonlinearFactorGraph()
        for m in range(linear.size()):
            out.add(gtsam.LinearContainerFactor(linear.at(m), point))
        return out

    def _commit(self, force: bool = False) -> gtsam.ISAM2Result:
        """Hand the pending factors and values to ISAM2 (rebuilt from everything after a failure),
        with the custom factors marked for relinearisation swapped for new linearisations.

        The start priors are kept apart (:meth:`_shift_priors` swaps them) and enter ISAM2
        first, the first time or after a rebuild."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if self._broken:
            self._isam = self._new_isam()
            self._priors_in = False
            self._custom_index.clear()
            self._relinearise = set(self._custom)
            values = self._current_values()
            graph.push_back(self._all)
        priors = not self._priors_in
        if priors:
            graph.push_back(self._prior_factors)
        graph.push_back(self._pending)
        n_native = graph.size()
        fids = sorted(self._relinearise, key=repr)
        remove = [self._custom_index[f] for f in fids if f in self._custom_index]
        graph.push_back(self._linearised_customs(fids))
        values.insert(self._pending_values)
        self._linearised += len(fids)
        t0 = time.perf_counter()
        result = self._isam.update(graph, values, remove, None, None, None, force)
        self._times["isam2"] += time.perf_counter() - t0
        self._broken = False
        indices = list(result.getNewFactorsIndices())
        if priors:
            start = n_native - self._pending.size() - self._prior_factors.size()
            self._prior_indices = indices[start : start + self._prior_factors.size()]
            self._priors_in = True
        for fid, index in zip(fids, indices[n_native:], strict=True):
            self._custom_index[fid] = index
        self._relinearise = set()
        self._all.push_back(self._pending)
        self._pending, self._pending_values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        return result

    def _current_values(self) -> gtsam.Values:
        """The last estimate of every variable committed so far, as ``Values``."""
        values = gtsam.Values()
        game = self._game
        for i in range(game.n_players):
            first = self._layout.first_step(i)
            for k in range(first, int(self._grown[i]) + 1):
                if self._pending_values.exists(state_key(i, k)):
                    continue
                values.insert(state_key(i, k), gtsam.Pose2(*map(float, self._states[i, k])))
                if k >= 1:
                    values.insert(control_key(i, k - 1), np.array([self._controls[i, k - 1]]))
        for j, pos in self._landmarks.items():
            if not self._pending_values.exists(landmark_key(j)):
                values.insert(landmark_key(j), np.array(pos, dtype=float))
        return values

    def _read_estimate(self) -> None:
        t0 = time.perf_counter()
        est = self._isam.calculateEstimate()
        poses = gtsam.utilities.extractPose2(est)  # key order: player-major, then step
        us = gtsam.utilities.extractVectors(est, "u")
        states, controls = self._states.copy(), self._controls.copy()
        at_pose = at_u = 0
        for i in range(self._start.n_players):
            first, last = self._layout.first_step(i), int(self._grown[i])
            if last < first:
                continue
            states[i, first : last + 1] = poses[at_pose : at_pose + last + 1 - first]
            if last:
                controls[i, :last] = us[at_u : at_u + last, 0]
            at_pose, at_u = at_pose + last + 1 - first, at_u + last
        ids = sorted(self._landmarks)
        ls = gtsam.utilities.extractVectors(est, "l") if ids else np.zeros((0, 2))
        lms = {j: np.array(ls[m], dtype=float) for m, j in enumerate(ids)}
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(controls))):
            raise FloatingPointError("ISAM2's estimate is not finite")
        if any(not np.all(np.isfinite(v)) for v in lms.values()):
            raise FloatingPointError("ISAM2's landmark estimate is not finite")
        self._states, self._controls, self._landmarks = states, controls, lms
        self._times["estimate"] += time.perf_counter() - t0

    def _extended(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The estimate of steps ``0 … k``, each player's beyond its last grown step coasted (zero yaw rate)."""
        states = self._states[:, : k + 1].copy()
        controls = self._controls[:, :k].copy()
        g = self._game
        for i in range(self._start.n_players):
            last = int(self._grown[i])
            if last < k:
                controls[i, last:] = 0.0
                states[i, last:] = dynamics.rollout(states[i, last], controls[i, last:], g.speed[i], g.dt)
        return states, controls

    # --- certification and start conditioning -------------------------------------------

    def _observations(self, ids: np.ndarray) -> Observations:
        """Every return in ISAM2 so far, the landmarks indexed into ``ids`` (as in a batch problem)."""
        lm = _concat(LandmarkReturns, self._lm_returns)
        lm = replace(lm, landmark=np.searchsorted(ids, lm.landmark).astype(np.int64))
        return Observations(
            lm, _concat(RelativeReturns, self._rel_returns), _concat(OdometryReturns, self._odo_returns)
        )

    def _iterate_isam(self) -> tuple[int, bool]:
        """Polish: relinearise what moved more than ``polish_threshold`` and iterate ISAM2 until an
        iteration moves no variable more than ``polish_tol`` (at most ``polish_iterations``); the
        iterations run, and whether that test was met."""
        o = self._options
        for it in range(o.polish_iterations):
            before = self._states.copy(), self._controls.copy(), dict(self._landmarks)
            self._mark_moved(o.polish_threshold)
            self._commit(force=True)
            self._read_estimate()
            d = self._states - before[0]
            d[..., 2] = wrap_angle(d[..., 2])
            moved = max(np.abs(d).max(), np.abs(self._controls - before[1]).max(initial=0.0))
            moved = max([moved] + [float(np.abs(v - before[2][j]).max()) for j, v in self._landmarks.items()])
            if moved < o.polish_tol:
                return it + 1, True
        self._read_estimate()
        return o.polish_iterations, o.polish_iterations == 0

    def _shift_priors(self, game: Game) -> None:
        """Swap the start prior factors in ISAM2 for ``game``'s (moved) ones."""
        priors = gtsam.NonlinearFactorGraph()
        for i in range(game.n_players):
            if not game.fixed_initial(i):
                add_initial_prior(priors, i, game)
        result = self._isam.update(priors, gtsam.Values(), self._prior_indices)
        self._prior_indices = list(result.getNewFactorsIndices())
        self._prior_factors = priors
        self._solved = game

    def _push(self, k: int, ids: np.ndarray, obs: Observations, states, controls, lms, history=None) -> float:
        """One start fixed-point iteration at an equilibrium estimate: move the start priors by
        the game's push there (:func:`equilibrium_push` on the problem so far), Anderson-mixed
        with the iterations in ``history`` (a list this call extends) as the batch's fixed
        point does; the largest change of a prior mean, in prior σ."""
        game = self._game
        free = [i for i in range(game.n_players) if not game.fixed_initial(i)]
        push = equilibrium_push(_cut(game, k), states, controls, lms if len(ids) else None, obs)
        if history is not None:
            history.append((shifted_push(game, self._solved)[free].ravel(), push[free].ravel()))
            del history[: -(ANDERSON_MEMORY + 1)]
            push = push.copy()
            push[free] = anderson_step([x for x, _ in history], [y for _, y in history]).reshape(-1, 3)
        shifted = shifted_start_priors(game, push)
        std = np.where(game.initial_std > 0, game.initial_std, 1.0)
        change = float((np.abs(shifted.initial_states - self._solved.initial_states) / std).max())
        self._shift_priors(shifted)
        return change

    def _arrays(self, k: int, ids: np.ndarray):
        states, controls = self._extended(k)
        lms = np.array([self._landmarks[j] for j in ids.tolist()], dtype=float).reshape(-1, 2)
        return states, controls, lms

    def _certify(self, k: int, last: bool) -> dict[str, Any]:
        """Polish ISAM2's estimate and run IBR on the problem so far from it; condition the starts.

        At an intermediate step IBR certifies the game with the start priors in force, and one
        start fixed-point iteration at IBR's equilibrium moves the priors for the steps that
        follow. At the last step the fixed point runs first (push, swap the priors, polish;
        until the start estimate moves less than ``start_tol`` prior σ, at most
        ``start_iterations`` times) and IBR certifies the final game."""
        o = self._options
        t0 = time.perf_counter()
        iterations, polished = self._iterate_isam()
        polish = [iterations]
        ids = np.array(sorted(self._landmarks), dtype=np.int64)
        obs = self._observations(ids)
        game = self._game
        free = [i for i in range(game.n_players) if not game.fixed_initial(i)]
        conditional = o.starts == "conditional" and bool(free)
        moves: list[float] = []
        if conditional and last and polished:  # (unpolished, the fixed point below falls back at once)
            scale = np.where(game.initial_std[free] > 0, game.initial_std[free], 1.0)
            history: list = []
            for _ in range(o.start_iterations):
                arrays = self._arrays(k, ids)
                self._push(k, ids, obs, *arrays, history=history)
                iterations, polished = self._iterate_isam()
                polish.append(iterations)
                moves.append(float(np.abs((self._states[free, 0] - arrays[0][free, 0]) / scale).max()))
                if moves[-1] < o.start_tol:
                    break
        states, controls, lms = self._arrays(k, ids)
        fallback = conditional and last and not (moves and moves[-1] < o.start_tol and polished)
        if fallback:
            # ISAM2's undamped Gauss–Newton stalls on the weak modes of vehicles nothing measures (sparse
            # sensing: the polish does not converge, nor then the fixed point on it): finish with the
            # batch's fixed point (joint LM solves), warm-started here
            lm_options = LMOptions(max_iterations=o.max_iterations)
            cond = solve_start_conditioned(
                _cut(game, k),
                lambda g, initial: solve_potential(
                    g, initial=initial[:2], landmarks=initial[2], observations=obs, lm_options=lm_options
                ),
                initial=(states, controls, lms if len(ids) else None),
                observations=obs,
                tol=o.start_tol,
                max_iterations=o.start_iterations,
                lm_options=lm_options,
            )
            self._solved = replace(game, initial_states=cond.game.initial_states)
            states, controls = cond.solution.states, cond.solution.controls
            lms = cond.solution.landmarks if cond.solution.landmarks is not None else lms
            moves += [float(m) for m in cond.moves]
        solved = self._solved
        sol = solve_ibr(
            _cut(solved, k),
            initial=(states, controls, lms if len(ids) else None),
            order=o.order,
            tol=o.tol,
            max_rounds=o.max_rounds,
            observations=obs,
            lm_options=LMOptions(max_iterations=o.max_iterations),
        )
        first = [h for h in sol.history if h.round == 1]
        landmarks = np.array(sol.landmarks if sol.landmarks is not None else lms, dtype=float).reshape(-1, 2)
        self._certificate = (sol.states, sol.controls, landmarks)
        if sol.converged:
            self._certified.append(k)
        if conditional and not last:
            moves.append(self._push(k, ids, obs, sol.states, sol.controls, landmarks))
            self._read_estimate()
        std = np.where(game.initial_std > 0, game.initial_std, 1.0)
        return {
            "certified": bool(sol.converged),
            "ibr_rounds": int(sol.rounds),
            "ibr_converged": bool(sol.converged),
            "last_round_cost_drop": last_round_cost_drop(sol),
            "first_round_change": float(max((max(h.change, h.landmark_change) for h in first), default=0.0)),
            "order": list(o.order) if o.order is not None else list(default_order(game.n_players)),
            "start_moves": moves,
            "start_fallback": bool(fallback),
            "polish_iterations": polish,
            "start_prior_shift": [float(v) for v in (np.abs(solved.initial_states - game.initial_states) / std).max(1)],
            "start_prior_means": solved.initial_states.tolist(),
            "certify_time": time.perf_counter() - t0,
        }


def _concat(cls, parts: list):
    """The returns ``parts`` of one record type, stacked (an empty record if none)."""
    empty = {LandmarkReturns: empty_landmark_returns, RelativeReturns: empty_relative_returns}.get(
        cls, empty_odometry_returns
    )()
    if not parts:
        return empty
    names = [f.name for f in fields(cls)]
    return cls(*(np.concatenate([getattr(p, name) for p in parts]) for name in names))
