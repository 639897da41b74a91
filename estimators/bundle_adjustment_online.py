"""The bundle-adjustment baseline grown step by step with GTSAM's ISAM2 (an online estimator)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from estimators.base import EstimatorError, OptionsEstimator
from estimators.bundle_adjustment import fill_positions, headings_from_track
from estimators.online import OnlineEstimate, OnlineStart, StepReturns
from gtpslam_env import dynamics, sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.measurements import RelativeReturns, empty_relative_returns
from gtpslam_env.solver import dead_reckoning
from gtpslam_env.solver.factors import (
    DynamicsTerm,
    FixedPoseLandmarkTerm,
    add_control_effort,
    add_heading,
    add_initial_prior,
    add_landmark_returns,
    add_lane_tracking,
    add_odometry,
)
from gtpslam_env.solver.point_factors import PointRelativeTerm
from gtpslam_env.solver.variables import STRIDE, Layout, control_key, landmark_key, position_key, state_key


@dataclass(frozen=True)
class BundleAdjustmentOnlineOptions:
    heading_window: int = 3  # as bundle-adjustment's: non-ego headings from the 2w positions around each step
    relinearize_threshold: float = 0.5  # ISAM2: relinearise a position/landmark [m] or control [rad/s] moved by more
    relinearize_heading: float = 0.005  # ISAM2: relinearise an ego pose whose heading moved by more than this [rad]
    relinearize_skip: int = 1  # ISAM2: check for relinearisation every this many updates
    final_updates: int = 10  # extra ISAM2 updates after the last step, until no variable is relinearised
    lag: float | None = None  # [s] incremental fixed-lag smoothing window (None: full smoothing, ISAM2)

    def __post_init__(self) -> None:
        if self.heading_window < 1 or self.relinearize_skip < 1 or self.final_updates < 0:
            raise ValueError(f"heading_window, relinearize_skip must be >= 1 and final_updates >= 0, got {self}")
        for name in ("relinearize_threshold", "relinearize_heading"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if self.lag is not None and not (self.lag > 0 and math.isfinite(self.lag)):
            raise ValueError(f"lag must be a positive number of seconds or None, got {self.lag}")


def _concatenate(a: RelativeReturns, b: RelativeReturns) -> RelativeReturns:
    return RelativeReturns(*(np.concatenate([getattr(a, f), getattr(b, f)]) for f in _RELATIVE_FIELDS))


_RELATIVE_FIELDS = ("step", "observer", "target", "values", "std")


class _Step:
    """The factors and new variables of one step, before they reach ISAM2."""

    def __init__(self) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.terms: list[Any] = []  # custom terms whose factors are in graph (kept alive: weak callbacks)
        self.landmarks: list[int] = []  # ids of the landmarks that become variables at this step
        self.positions: list[tuple[int, int]] = []  # (vehicle, step) of the new Point2 variables
        self.closed_form: RelativeReturns = empty_relative_returns()  # the returns placed in closed form
        self.timestamps: dict[int, float] = {}  # fixed-lag smoothing: key -> time [s] (new and refreshed keys)

    def add_term(self, term: Any) -> None:
        self.terms.append(term)
        for factor in term.factors:
            self.graph.add(factor)


class BundleAdjustmentOnline(OptionsEstimator):
    """Bundle adjustment grown online: the batch ``bundle-adjustment`` objective over the
    steps seen so far, kept up to date by ``gtsam.ISAM2`` one step at a time.

    The terms are exactly those of :class:`~estimators.bundle_adjustment.BundleAdjustment`
    and are built with the same builders (:mod:`gtpslam_env.solver.factors`): the ego's
    lane-tracking, heading and control-effort priors, its dynamics (a ``CustomFactor``
    per step: no native factor takes a control), its initial prior only if its ``x_0``
    is not known exactly, its odometry returns, every landmark return
    (``BearingRangeFactor2D``) and every inter-vehicle return, the target a Point2
    position at each step it was returned. Step ``k``'s update hands ISAM2 only what is
    new at ``k``: ``x_k``, ``u_{k−1}`` and their priors and dynamics step, the step's
    returns, and a landmark's position at its first return (inverted from the predicted
    ego pose). Re-observed landmarks keep their keys; a finished vehicle produces no
    returns, so its variables stop growing. After the last step ISAM2 is updated up to
    ``final_updates`` more times, until no variable is relinearised.

    A vehicle returned once at a step is placed in closed form,
    ``p = sensors.position_from_relative(x_k, z)`` from the current ego estimate, and
    not handed to ISAM2: its Point2 enters only that return, which it then meets
    exactly (two equations, two unknowns), so the return adds nothing to the rest of the
    problem and the optimum is the batch one, at no cost. A vehicle returned several
    times at one step is a Point2 variable of ISAM2 with its returns as
    ``PointRelativeTerm`` factors, as in the batch problem.

    Each answer holds the trajectories ``x_0 … x_k`` completed as the batch estimator
    completes them (:func:`~estimators.bundle_adjustment.fill_positions`,
    :func:`~estimators.bundle_adjustment.headings_from_track`) and the landmarks seen.

    With ``lag`` (seconds) the estimate is a fixed-lag smoother
    (``gtsam.IncrementalFixedLagSmoother``, ISAM2 inside): every variable is stamped
    with the time of the step that created it, a landmark's stamp is refreshed at each
    return, and variables older than ``lag`` are marginalised out; they keep their last
    estimate in the answers. A landmark returned again after it was marginalised becomes
    a variable again under its key, from its last estimate (the information of its
    earlier returns then stays with the marginalised past).

    Options: ``heading_window`` (as the batch estimator's), ``relinearize_threshold``
    (ISAM2 relinearises a variable whose update exceeds it: metres for positions and
    landmarks, rad/s for controls; default 0.5), ``relinearize_heading`` (the same for
    the ego's heading [rad], default 0.005: the dynamics and bearing Jacobians depend on
    it), ``relinearize_skip`` (ISAM2 checks every this many updates, default 1),
    ``final_updates`` (default 10), ``lag`` (default None: full smoothing).

    An update that fails (ISAM2 raises, e.g. an indeterminant linear system, or its
    estimate is not finite) answers with the last estimate extended by the prediction
    (``converged`` False, ``extra["failure"]`` the reason); ISAM2 is then rebuilt from
    every earlier step and this step's ego priors and dynamics, without this step's
    returns (``extra["dropped_returns"]``), and the episode goes on.

    ``extra`` of each answer: ``new_factors`` (factors handed to ISAM2 this update, all
    linearised), ``custom_linearizations`` (exactly how many times ISAM2 linearised a Python
    ``CustomFactor`` this update: new ones and relinearised ones; each call copies the
    whole ``Values``), ``factors_recalculated`` (ISAM2's count of the factors taken
    into this update's re-elimination: new, relinearised or from its linearisation cache, so
    at least those relinearised), ``variables_relinearized`` (ISAM2's
    count of the variables marked: relinearised or touched by new factors),
    ``variables_reeliminated`` (ISAM2Result), ``factors``/``variables`` (totals handed to
    ISAM2 so far), ``window_variables`` (with ``lag``: the variables in the window) and
    ``isam_updates`` (ISAM2 updates so far); the last step's also ``closing_updates`` and
    ``closing_custom_linearizations`` (the extra updates after the last step).
    """

    name = "bundle-adjustment-online"
    Options = BundleAdjustmentOnlineOptions

    # --- the online contract ----------------------------------------------------------

    def start(self, start: OnlineStart) -> None:
        """Begin an episode: the nominal game and observer of ``start``; nothing seen yet."""
        g, ego = start.game, start.observer
        horizon = g.horizon
        self._start, self._game, self._ego = start, g, ego
        self._fixed = np.array([g.fixed_initial(i) for i in range(g.n_players)])
        guess, _ = dead_reckoning(g)
        guess[self._fixed, 0] = g.initial_states[self._fixed]
        self._guess = guess  # (N, K+1, 3): the common initial guess; holds the constants (known x_0)
        self._first = 1 if self._fixed[ego] else 0
        self._free_initial = tuple(bool(not f) for f in self._fixed)
        layout = Layout(players=(ego,), free_initial=self._free_initial, horizon=horizon)
        self._dynamics = DynamicsTerm(ego, g, layout, guess)
        self._effort = gtsam.NonlinearFactorGraph()
        add_control_effort(self._effort, ego, g)
        self._history: list[_Step] = []  # every step ISAM2 took (replayed after a failure)
        self._ego_states = np.array(guess[ego])
        self._ego_controls = np.zeros(horizon)
        self._landmarks: dict[int, np.ndarray] = {}  # id -> position (the estimate; a fallback if no variable)
        # Non-ego positions: Point2 variables of ISAM2 (or a fallback) where known; returns placed in closed form.
        self._positions = np.zeros((g.n_players, horizon + 1, 2))
        self._known = np.zeros((g.n_players, horizon + 1), dtype=bool)
        self._closed_form = empty_relative_returns()  # every return placed in closed form so far
        self._last: OnlineEstimate | None = None
        self._broken: str | None = None  # why estimation stopped (a rebuild after a failure failed too)
        self._reset_isam()

    def update(self, returns: StepReturns) -> OnlineEstimate:
        """Take step ``returns.step``'s returns (checked by the caller, in order) and answer."""
        k = returns.step
        step, predicted = self._build_step(returns)
        if len(step.closed_form):
            self._closed_form = _concatenate(self._closed_form, step.closed_form)
        converged = True
        if self._broken is not None:  # a rebuild failed earlier: predict only
            answer = self._answer(k, False, {"failure": self._broken, **self._predict(returns, predicted)})
            self._last = answer
            return answer
        try:
            extra = self._apply(step, k)
            if k == self._game.horizon:
                extra.update(self._finish(k))
            self._history.append(step)
        except (RuntimeError, ValueError, FloatingPointError) as exc:
            converged = False
            extra = {"failure": f"step {k}: {type(exc).__name__}: {' '.join(str(exc).split())[:240]}"}
            extra.update(self._rebuild(returns, predicted))
        answer = self._answer(k, converged, extra)
        self._last = answer
        return answer

    def current(self) -> OnlineEstimate:
        """The last answer; :class:`EstimatorError` before the first update."""
        if self._last is None:
            raise EstimatorError(f"{self.name}: current() before the first update")
        return self._last

    # --- building a step --------------------------------------------------------------

    def _build_step(self, returns: StepReturns, with_returns: bool = True) -> tuple[_Step, dict[str, Any]]:
        """Step ``k``'s factors and new variables, and the prediction: ego ``x_k`` and ``u_{k−1}``."""
        g, ego, k = self._game, self._ego, returns.step
        step = _Step()
        u = None
        if k == 0:
            x = np.array(g.initial_states[ego], dtype=float)
            if self._first == 0:
                add_initial_prior(step.graph, ego, g)
        else:
            odo = returns.odometry
            u = float(odo.values[0]) if len(odo) else float(self._ego_controls[k - 2]) if k >= 2 else 0.0
            x = dynamics.step(self._ego_states[k - 1], np.array(u), g.speed[ego], g.dt)
            step.values.insert(control_key(ego, k - 1), np.array([u]))
            step.timestamps[control_key(ego, k - 1)] = k * g.dt
            step.graph.add(self._effort.at(k - 1))
            add_odometry(step.graph, odo)
            step.graph.add(self._dynamics.factors[k - 1])
        if k >= self._first:
            step.values.insert(state_key(ego, k), gtsam.Pose2(float(x[0]), float(x[1]), float(x[2])))
            step.timestamps[state_key(ego, k)] = k * g.dt
            add_lane_tracking(step.graph, ego, g, [k])
            add_heading(step.graph, ego, g, [k])
        if with_returns:
            self._add_returns(step, returns, x)
        return step, {"x": x, "u": u}

    def _add_returns(self, step: _Step, returns: StepReturns, x: np.ndarray) -> None:
        k, ego = returns.step, self._ego
        lm = returns.landmarks
        if len(lm):
            present = self._landmark_set
            for m in range(len(lm)):
                j = int(lm.landmark[m])
                key = landmark_key(j)
                step.timestamps[key] = k * self._game.dt  # new, or re-observed: refreshed (fixed-lag smoothing)
                if j not in present and j not in step.landmarks:
                    step.landmarks.append(j)
                    # At its first return: inverted from the predicted pose; after its marginalisation
                    # (fixed-lag smoothing), a new variable of the same key from its last estimate.
                    last = self._landmarks.get(j)
                    step.values.insert(
                        key, sensors.landmark_from_range_bearing(x, lm.values[m]) if last is None else last
                    )
            if k >= self._first:
                add_landmark_returns(step.graph, lm)
            else:
                step.add_term(FixedPoseLandmarkTerm(lm, self._guess))
        rel = returns.vehicles
        if len(rel):
            free = ~((k == 0) & self._fixed[rel.target])  # a known x_0 is no variable: its returns are constants
            targets, counts = np.unique(rel.target[free], return_counts=True)
            if np.all(counts == 1):
                step.closed_form = rel if free.all() else rel.select(free)
                return
            single = np.isin(rel.target, targets[counts == 1]) & free
            step.closed_form = rel.select(single)
            several = rel.select(np.isin(rel.target, targets[counts > 1]) & free)
            if len(several):
                for t in targets[counts > 1].tolist():
                    m = int(np.flatnonzero(several.target == t)[0])
                    step.positions.append((t, k))
                    step.values.insert(position_key(t, k), sensors.position_from_relative(x, several.values[m]))
                    step.timestamps[position_key(t, k)] = k * self._game.dt
                layout = Layout(
                    players=(ego,),
                    free_initial=self._free_initial,
                    horizon=self._game.horizon,
                    positions=tuple(step.positions),
                )
                step.add_term(PointRelativeTerm(several, layout, self._guess))

    # --- ISAM2 ------------------------------------------------------------------------

    def _reset_isam(self) -> None:
        params = gtsam.ISAM2Params()
        o = self._options
        thresholds = gtsam.ISAM2ThresholdMap()
        for kind, dims in (("x", 3), ("u", 1), ("l", 2), ("p", 2)):
            values = np.full(dims, o.relinearize_threshold)
            if kind == "x":
                values[2] = o.relinearize_heading
            thresholds.insert((kind, values))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = self._options.relinearize_skip
        if o.lag is None:
            self._isam, self._smoother = gtsam.ISAM2(params), None
        else:
            self._smoother = gtsam.IncrementalFixedLagSmoother(o.lag, params)
            self._isam = None
        self._landmark_vars: list[int] = []  # sorted ids of the landmarks that are ISAM2 variables
        self._landmark_set: set[int] = set()
        self._position_vars: list[tuple[int, int]] = []  # sorted (vehicle, step) of the Point2 variables
        self._n_factors = 0
        self._n_variables = 0
        self._isam_updates = 0

    def _linearizations(self, step: _Step | None = None) -> int:
        """The custom factors' linearisations so far (every live term's :attr:`CustomTerm.linearizations`)."""
        steps = [*self._history, *([step] if step is not None else [])]
        return int(self._dynamics.linearizations + sum(t.linearizations for st in steps for t in st.terms))

    def _apply(self, step: _Step, k: int) -> dict[str, Any]:
        """Hand ``step`` to ISAM2 and read the estimate back; raises on failure or a non-finite estimate."""
        before = self._linearizations(step)
        if self._smoother is None:
            result = self._isam.update(step.graph, step.values)
        else:
            self._smoother.update(step.graph, step.values, step.timestamps)
            result = self._smoother.getISAM2Result()
        self._isam_updates += 1
        self._n_factors += step.graph.size()
        self._n_variables += step.values.size()
        if step.landmarks:
            self._landmark_vars = sorted(self._landmark_vars + step.landmarks)
            self._landmark_set.update(step.landmarks)
        if step.positions:
            self._position_vars = sorted(self._position_vars + step.positions)
        self._read_estimate(k)
        return {
            "new_factors": int(step.graph.size()),
            "custom_linearizations": self._linearizations(step) - before,
            "factors_recalculated": int(result.getFactorsRecalculated()),
            "variables_relinearized": int(result.getVariablesRelinearized()),
            "variables_reeliminated": int(result.getVariablesReeliminated()),
            "factors": self._n_factors,
            "variables": self._n_variables,
            "isam_updates": self._isam_updates,
            **({} if self._smoother is None else {"window_variables": self._window}),
        }

    def _finish(self, k: int) -> dict[str, Any]:
        """More ISAM2 updates after the last step, until none relinearises a variable."""
        before = self._linearizations()
        done = 0
        for _ in range(self._options.final_updates):
            if self._smoother is None:
                result = self._isam.update()
            else:
                self._smoother.update()
                result = self._smoother.getISAM2Result()
            self._isam_updates += 1
            done += 1
            if result.getVariablesRelinearized() == 0:
                break
        self._read_estimate(k)
        return {
            "closing_updates": done,
            "closing_custom_linearizations": self._linearizations() - before,
            "isam_updates": self._isam_updates,
        }

    def _read_estimate(self, k: int) -> None:
        if self._smoother is not None:
            self._read_window(k)
            return
        values = self._isam.calculateEstimate()
        poses = gtsam.utilities.extractPose2(values)
        us = gtsam.utilities.extractVectors(values, "u")
        lms = gtsam.utilities.extractVectors(values, "l")
        ps = gtsam.utilities.extractVectors(values, "p")
        if not all(np.all(np.isfinite(a)) for a in (poses, us, lms, ps)):
            raise FloatingPointError(f"ISAM2's estimate at step {k} is not finite")
        self._ego_states[self._first : self._first + len(poses)] = poses
        self._ego_controls[: len(us)] = us.reshape(len(us), -1)[:, 0] if len(us) else []
        self._landmarks.update(zip(self._landmark_vars, lms.reshape(-1, 2), strict=True))
        if self._position_vars:
            t, s = np.array(self._position_vars).T
            self._positions[t, s] = ps.reshape(-1, 2)
            self._known[t, s] = True

    def _read_window(self, k: int) -> None:
        """Fixed-lag smoothing: the estimate of the variables still in the window (the rest keep theirs)."""
        values = self._smoother.calculateEstimate()
        poses = gtsam.utilities.extractPose2(values)  # x_{k-n+1} ... x_k
        us = gtsam.utilities.extractVectors(values, "u").reshape(-1)  # u_{k-n} ... u_{k-1}
        lms = gtsam.utilities.extractVectors(values, "l").reshape(-1, 2)
        ps = gtsam.utilities.extractVectors(values, "p").reshape(-1, 2)
        if not all(np.all(np.isfinite(a)) for a in (poses, us, lms, ps)):
            raise FloatingPointError(f"the fixed-lag smoother's estimate at step {k} is not finite")
        if len(poses):
            self._ego_states[k + 1 - len(poses) : k + 1] = poses
        if len(us):
            self._ego_controls[k - len(us) : k] = us
        symbols = [gtsam.Symbol(key) for key in values.keys()]
        ids = [int(sym.index()) for sym in symbols if sym.chr() == ord("l")]
        self._landmark_vars, self._landmark_set = ids, set(ids)
        self._landmarks.update(zip(ids, lms, strict=True))
        points = [divmod(int(sym.index()), STRIDE) for sym in symbols if sym.chr() == ord("p")]
        self._position_vars = points
        if points:
            t, s = np.array(points).T
            self._positions[t, s] = ps
            self._known[t, s] = True
        self._window = values.size()

    # --- failures ---------------------------------------------------------------------

    def _rebuild(self, returns: StepReturns, predicted: dict[str, Any]) -> dict[str, Any]:
        """After a failed update: a fresh ISAM2 from every earlier step plus this step's
        ego terms (its returns dropped); this step's answer is the last estimate extended
        by the prediction (:meth:`_predict`). If the rebuild fails too, every later step
        is answered by prediction alone."""
        states, controls = self._ego_states.copy(), self._ego_controls.copy()
        landmarks, positions, known = dict(self._landmarks), self._positions.copy(), self._known.copy()
        self._reset_isam()
        step, _ = self._build_step(returns, with_returns=False)
        extra: dict[str, Any] = {}
        try:
            for s, old in enumerate([*self._history, step]):
                self._apply(old, s)
            self._history.append(step)
        except (RuntimeError, ValueError, FloatingPointError) as exc:
            extra["rebuild_failure"] = f"{type(exc).__name__}: {' '.join(str(exc).split())[:240]}"
            self._broken = f"estimation stopped at step {returns.step}: {extra['rebuild_failure']}"
        self._ego_states, self._ego_controls = states, controls
        self._landmarks, self._positions, self._known = landmarks, positions, known
        return {**extra, **self._predict(returns, predicted)}

    def _predict(self, returns: StepReturns, predicted: dict[str, Any]) -> dict[str, Any]:
        """The last estimate extended by the prediction to step ``k``; the step's returns placed from it."""
        k, x = returns.step, predicted["x"]
        states, controls = self._ego_states, self._ego_controls
        landmarks, positions, known = self._landmarks, self._positions, self._known
        states[k] = x
        if k >= 1:
            controls[k - 1] = predicted["u"]
        lm = returns.landmarks
        for m in range(len(lm)):
            landmarks.setdefault(int(lm.landmark[m]), sensors.landmark_from_range_bearing(x, lm.values[m]))
        rel = returns.vehicles
        for m in range(len(rel)):
            t = int(rel.target[m])
            if not (k == 0 and self._fixed[t]) and not known[t, k]:
                positions[t, k] = sensors.position_from_relative(x, rel.values[m])
                known[t, k] = True
        return {"dropped_returns": len(returns.landmarks) + len(returns.vehicles)}

    # --- the answer -------------------------------------------------------------------

    def _answer(self, k: int, converged: bool, extra: dict[str, Any]) -> OnlineEstimate:
        g, ego, n = self._game, self._ego, self._game.n_players
        states = np.array(self._guess[:, : k + 1])
        controls = np.zeros((n, k))
        states[ego] = self._ego_states[: k + 1]
        controls[ego] = self._ego_controls[:k]
        positions, known = self._positions[:, : k + 1].copy(), self._known[:, : k + 1].copy()
        cf = self._closed_form
        if len(cf):
            positions[cf.target, cf.step] = sensors.position_from_relative(self._ego_states[cf.step], cf.values)
            known[cf.target, cf.step] = True
        for j in range(n):
            if j == ego:
                continue
            known_j = known[j]
            if self._fixed[j]:
                known_j[0] = True
                positions[j, 0] = g.initial_states[j, :2]
            if not known_j.any():
                continue  # nothing seen of it yet: the initial guess
            track = positions[j]
            if not known_j.all():
                track = fill_positions(track, self._guess[j, : k + 1, :2], known_j)
            headings = headings_from_track(track, self._options.heading_window)
            if self._fixed[j]:
                headings[0] = g.initial_states[j, 2]
            states[j, :, :2] = track
            states[j, :, 2] = headings
            controls[j] = wrap_angle(np.diff(headings)) / g.dt
        ids = np.array(sorted(self._landmarks), dtype=np.int64)
        landmarks = np.array([self._landmarks[j] for j in ids], dtype=float).reshape(-1, 2)
        return OnlineEstimate(k, states, controls, ids, landmarks, converged, extra)
