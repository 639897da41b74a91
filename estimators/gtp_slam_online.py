"""Online GTP-SLAM (``gtp-slam-online``): the estimation game's potential grown one step at a time
in an ISAM2 (:class:`gtpslam_env.solver.isam.PythonLinearisedISAM2`), its estimate certified as
a Nash equilibrium by iterative best response on a schedule (``certify_every``), with the start
priors conditioned as the batch ``gtp-slam``'s. How and why, with measurements: docs/online.md.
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
from gtpslam_env.game import Game, Measurements
from gtpslam_env.measurements import (
    LandmarkReturns,
    OdometryReturns,
    RelativeReturns,
    empty_landmark_returns,
    empty_odometry_returns,
    empty_relative_returns,
)
from gtpslam_env.problem import cut_game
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
from gtpslam_env.solver.isam import TIMERS, PythonLinearisedISAM2
from gtpslam_env.solver.starts import (
    anderson_step,
    equilibrium_push,
    shifted_push,
    shifted_start_priors,
    solve_start_conditioned,
)
from gtpslam_env.solver.variables import Layout, control_key, landmark_key, state_key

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


class GTPSLAMOnline(OptionsEstimator):
    """Online GTP-SLAM (how it works: docs/online.md): ``start``, then ``update`` once per step.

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
    (:func:`gtpslam_env.problem.cut_problem`) with the start priors ``start_prior_means``.
    """

    name = "gtp-slam-online"
    Options = GTPSLAMOnlineOptions

    def __init__(self, **options: Any) -> None:
        super().__init__(**options)
        self._last: OnlineEstimate | None = None

    # the current estimate, kept by the ISAM2 (gtpslam_env.solver.isam)
    @property
    def _states(self) -> np.ndarray:
        return self._isam.states

    @property
    def _controls(self) -> np.ndarray:
        return self._isam.controls

    @property
    def _landmarks(self) -> dict[int, np.ndarray]:
        return self._isam.landmarks

    @property
    def _grown(self) -> np.ndarray:
        return self._isam.grown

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
        states = np.zeros((n, k1, 3))
        states[:, 0] = game.initial_states
        self._base = states.copy()  # constants: the known starts
        o = self._options
        self._isam = PythonLinearisedISAM2(
            self._layout, states, np.zeros((n, game.horizon)), o.relinearize_threshold, o.relinearize_skip
        )
        self._dynamics = [DynamicsTerm(i, game, self._layout, self._base) for i in range(n)]
        self._interactions: dict[tuple[int, ...], InteractionTerm] = {}
        self._terms: list[CustomTerm] = list(self._dynamics)  # the factors hold their terms weakly
        self._live = np.ones(n, dtype=bool)
        finish = self._options.finish_after
        self._finish_after = (1 if start.vehicles_always_in_view else None) if finish == "auto" else finish
        self._silent = np.zeros(n, dtype=np.int64)
        self._seen = np.zeros(n, dtype=bool)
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
        isam = self._isam
        isam.times = dict.fromkeys(TIMERS, 0.0)
        t0 = time.perf_counter()
        growing = self._growing(returns)
        graph, values = self._step_factors(k, growing, returns)
        isam.add(graph, values)
        callbacks = self._callbacks()
        isam.linearised = 0
        extra: dict[str, Any] = {"new_factors": int(graph.size()) + len(isam.relinearise)}
        if k % self._options.relinearize_skip == 0:
            isam.mark_moved(self._options.relinearize_threshold)
        isam.times["build"] += time.perf_counter() - t0
        converged = True
        try:
            result = isam.commit()
            extra["factors_recalculated"] = int(result.getFactorsRecalculated())
            extra["variables_relinearized"] = int(result.getVariablesRelinearized())
            isam.read_estimate()
        except (RuntimeError, ValueError, FloatingPointError) as exc:
            converged = False
            isam.broken = True
            extra["failure"] = f"{type(exc).__name__}: {exc}"
        extra["custom_linearizations"] = int(isam.linearised)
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
        extra.update({f"time_{name}": float(t) for name, t in isam.times.items()})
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
                    add_initial_prior(self._isam.prior_factors, i, game)
                    x = game.initial_states[i]
                    values.insert(state_key(i, 0), gtsam.Pose2(*map(float, x)))
                    add_lane_tracking(graph, i, game, [0])
                    add_heading(graph, i, game, [0])
            else:
                x, u = self._predict(i, k, returns.odometry)
                self._isam.new_variable(i, k, x, u)
                values.insert(state_key(i, k), gtsam.Pose2(*map(float, x)))
                values.insert(control_key(i, k - 1), np.array([u]))
                self._isam.add_custom(("d", i, k - 1), self._dynamics[i], k - 1)
                add_control_effort(graph, i, game, [k - 1])
                add_lane_tracking(graph, i, game, [k])
                add_heading(graph, i, game, [k])
            self._grown[i] = k
        if game.interactions and len(growing) > 1:
            term = self._interaction(tuple(growing))
            m = term.factor_at(k)
            if m is not None:
                self._isam.add_custom(("i", k), term, m)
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
                self._isam.add_custom(("r", k, m), term, m)
            self._rel_returns.append(rel)
        lm = returns.landmarks
        if len(lm) and ego not in grow:
            self._dropped += len(lm)
        elif len(lm):
            pose = self._states[ego, k]
            for row in range(len(lm)):
                j = int(lm.landmark[row])
                if j not in self._landmarks:
                    self._isam.new_landmark(j, sensors.landmark_from_range_bearing(pose, lm.values[row]))
                    values.insert(landmark_key(j), np.array(self._landmarks[j], dtype=float))
            if k >= self._layout.first_step(ego):
                add_landmark_returns(graph, lm)
            else:  # from the known start: a constant pose
                term = FixedPoseLandmarkTerm(lm, self._base)
                self._terms.append(term)
                for m in range(len(term.factors)):
                    self._isam.add_custom(("l", k, m), term, m)
            self._lm_returns.append(lm)
        return graph, values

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

    def _measurements(self, ids: np.ndarray) -> Measurements:
        """Every return in ISAM2 so far, the landmarks indexed into ``ids`` (as in a batch problem)."""
        lm = _concat(LandmarkReturns, self._lm_returns)
        lm = replace(lm, landmark=np.searchsorted(ids, lm.landmark).astype(np.int64))
        return Measurements(
            lm, _concat(RelativeReturns, self._rel_returns), _concat(OdometryReturns, self._odo_returns)
        )

    def _iterate_isam(self) -> tuple[int, bool]:
        """Polish: relinearise what moved more than ``polish_threshold`` and iterate ISAM2 until an
        iteration moves no variable more than ``polish_tol`` (at most ``polish_iterations``); the
        iterations run, and whether that test was met."""
        o = self._options
        for it in range(o.polish_iterations):
            before = self._states.copy(), self._controls.copy(), dict(self._landmarks)
            self._isam.mark_moved(o.polish_threshold)
            self._isam.commit(force=True)
            self._isam.read_estimate()
            d = self._states - before[0]
            d[..., 2] = wrap_angle(d[..., 2])
            moved = max(np.abs(d).max(), np.abs(self._controls - before[1]).max(initial=0.0))
            moved = max([moved] + [float(np.abs(v - before[2][j]).max()) for j, v in self._landmarks.items()])
            if moved < o.polish_tol:
                return it + 1, True
        self._isam.read_estimate()
        return o.polish_iterations, o.polish_iterations == 0

    def _shift_priors(self, game: Game) -> None:
        """Swap the start prior factors in ISAM2 for ``game``'s (moved) ones."""
        priors = gtsam.NonlinearFactorGraph()
        for i in range(game.n_players):
            if not game.fixed_initial(i):
                add_initial_prior(priors, i, game)
        self._isam.shift_priors(priors)
        self._solved = game

    def _push(self, k: int, ids: np.ndarray, obs: Measurements, states, controls, lms, history=None) -> float:
        """One start fixed-point iteration at an equilibrium estimate: move the start priors by
        the game's push there (:func:`equilibrium_push` on the problem so far), Anderson-mixed
        with the iterations in ``history`` (a list this call extends) as the batch's fixed
        point does; the largest change of a prior mean, in prior σ."""
        game = self._game
        free = [i for i in range(game.n_players) if not game.fixed_initial(i)]
        push = equilibrium_push(cut_game(game, k), states, controls, lms if len(ids) else None, obs)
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
        obs = self._measurements(ids)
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
                cut_game(game, k),
                lambda g, initial: solve_potential(
                    g, initial=initial[:2], landmarks=initial[2], measurements=obs, lm_options=lm_options
                ),
                initial=(states, controls, lms if len(ids) else None),
                measurements=obs,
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
            cut_game(solved, k),
            initial=(states, controls, lms if len(ids) else None),
            order=o.order,
            tol=o.tol,
            max_rounds=o.max_rounds,
            measurements=obs,
            lm_options=LMOptions(max_iterations=o.max_iterations),
        )
        first = [h for h in sol.history if h.round == 1]
        landmarks = np.array(sol.landmarks if sol.landmarks is not None else lms, dtype=float).reshape(-1, 2)
        self._certificate = (sol.states, sol.controls, landmarks)
        if sol.converged:
            self._certified.append(k)
        if conditional and not last:
            moves.append(self._push(k, ids, obs, sol.states, sol.controls, landmarks))
            self._isam.read_estimate()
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
