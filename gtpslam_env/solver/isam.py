"""Incremental smoothing of a game's potential with GTSAM's ISAM2, where some factors are
evaluated in Python (:class:`~gtpslam_env.solver.factors.CustomTerm` groups).

:class:`PythonLinearisedISAM2` holds one ``gtsam.ISAM2`` over a :class:`~gtpslam_env.solver.variables.Layout`'s
variables (states ``x``, controls ``u``, landmarks ``l``) and their current estimate. ISAM2 never
calls a custom factor (inside GTSAM each callback receives a deep copy of the whole ``Values``):
each is linearised from Python, its term evaluated vectorised at the variables' linearisation
point, and handed to ISAM2 as a native ``LinearContainerFactor``. When a variable's estimate
leaves its linearisation point by more than a threshold (:meth:`~PythonLinearisedISAM2.mark_moved`),
the custom factors on it are linearised again there and swapped in (``removeFactorIndices``):
ISAM2's own relinearisation rule, run in Python for these factors. The start priors are kept
apart so that they can be swapped (:meth:`~PythonLinearisedISAM2.shift_priors`); after a failure
the next commit rebuilds ISAM2 from every factor so far.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np

from gtpslam_env.angles import wrap_angle
from gtpslam_env.solver.factors import CustomTerm
from gtpslam_env.solver.variables import STRIDE, Layout, control_key, landmark_key, state_key

TIMERS = ("build", "linearise", "isam2", "estimate")  # where an update's time goes [s]


class PythonLinearisedISAM2:
    """An ISAM2 of a game's variables whose custom factors are linearised from Python.

    ``states`` ``(N, K+1, 3)``, ``controls`` ``(N, K)`` and ``landmarks`` (by id) are the current
    estimate (known starts held in ``states[:, 0]``); ``grown`` ``(N,)`` the last step that is a
    variable of each player (−1: none yet). A caller adds a step's native factors and new values
    with :meth:`add`, its custom factors with :meth:`add_custom`, the start priors into
    :attr:`prior_factors`, then :meth:`commit` and :meth:`read_estimate`. ``times`` [s] and
    ``linearised`` (custom factors linearised) count what the calls since they were reset did.
    """

    def __init__(self, layout: Layout, states: np.ndarray, controls: np.ndarray, threshold: float, skip: int) -> None:
        self.layout = layout
        self.threshold, self.skip = float(threshold), int(skip)
        self.states, self.controls = states, controls
        self.landmarks: dict[int, np.ndarray] = {}
        self.grown = np.full(states.shape[0], -1, dtype=np.int64)
        self.prior_indices: list[int] = []
        self.prior_factors = gtsam.NonlinearFactorGraph()
        self._all = gtsam.NonlinearFactorGraph()  # every native factor committed but the priors, for a rebuild
        self._custom: dict[tuple, gtsam.CustomFactor] = {}  # every custom factor, by id
        self._term_of: dict[tuple, CustomTerm] = {}  # the term that evaluates it
        self._keys: dict[int, tuple] = {}  # key -> ("x"|"u", player, step) or ("l", id)
        self._custom_index: dict[tuple, int] = {}  # its linearisation's factor index in ISAM2
        self._touch: dict[int, list[tuple]] = {}  # key -> ids of the custom factors on it
        self.relinearise: set[tuple] = set()  # custom factors to (re)linearise at the next commit
        self.lin_states = states.copy()  # where the custom factors are linearised
        self.lin_controls = controls.copy()
        self.lin_landmarks: dict[int, np.ndarray] = {}
        self._pending = gtsam.NonlinearFactorGraph()  # added but not yet in ISAM2 (after a failure)
        self._pending_values = gtsam.Values()
        self._priors_in = False
        self.broken = False  # set after a failed update: the next commit rebuilds ISAM2
        self.isam = self._new_isam()
        self.times = dict.fromkeys(TIMERS, 0.0)
        self.linearised = 0

    def _new_isam(self) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.threshold)
        params.relinearizeSkip = self.skip
        return gtsam.ISAM2(params)

    def add(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Native factors and new variables' values for the next :meth:`commit`."""
        self._pending.push_back(graph)
        self._pending_values.insert(values)

    def new_variable(self, i: int, k: int, x: np.ndarray, u: float) -> None:
        """Player ``i``'s new ``x_k`` and ``u_{k−1}`` start (and are linearised) at ``x``, ``u``."""
        self.states[i, k], self.controls[i, k - 1] = x, u
        self.lin_states[i, k], self.lin_controls[i, k - 1] = x, u

    def new_landmark(self, j: int, position: np.ndarray) -> None:
        """Landmark ``j`` starts (and is linearised) at ``position``."""
        self.landmarks[j] = position
        self.lin_landmarks[j] = position.copy()

    def add_custom(self, fid: tuple, term: CustomTerm, m: int) -> None:
        """Factor ``m`` of ``term`` under the id ``fid``: linearised at the next :meth:`commit`."""
        factor = term.factors[m]
        self._custom[fid] = factor
        self._term_of[fid] = term
        self.relinearise.add(fid)
        for key in factor.keys():
            self._touch.setdefault(key, []).append(fid)

    def _lin_value(self, key: int, values: gtsam.Values) -> None:
        info = self._keys.get(key)
        if info is None:
            sym = gtsam.Symbol(key)
            kind, index = chr(sym.chr()), sym.index()
            info = self._keys[key] = (kind, index) if kind == "l" else (kind, *divmod(index, STRIDE))
        if info[0] == "l":
            values.insert(key, np.array(self.lin_landmarks[info[1]], dtype=float))
        elif info[0] == "x":
            values.insert(key, gtsam.Pose2(*map(float, self.lin_states[info[1], info[2]])))
        else:
            values.insert(key, np.array([self.lin_controls[info[1], info[2]]]))

    def mark_moved(self, threshold: float) -> None:
        """Move the linearisation point of every variable whose estimate left it by more than
        ``threshold`` (tangent units) to the estimate; mark the custom factors on it."""
        moved: list[int] = []
        for i in range(self.states.shape[0]):
            first, last = self.layout.first_step(i), int(self.grown[i])
            if last < first:
                continue
            d = self.states[i, first : last + 1] - self.lin_states[i, first : last + 1]
            d[:, 2] = wrap_angle(d[:, 2])
            for k in (np.flatnonzero(np.abs(d).max(axis=1) > threshold) + first).tolist():
                self.lin_states[i, k] = self.states[i, k]
                moved.append(state_key(i, k))
            du = np.abs(self.controls[i, :last] - self.lin_controls[i, :last])
            for k in np.flatnonzero(du > threshold).tolist():
                self.lin_controls[i, k] = self.controls[i, k]
                moved.append(control_key(i, k))
        for j, lin in self.lin_landmarks.items():
            if np.abs(self.landmarks[j] - lin).max() > threshold:
                self.lin_landmarks[j] = self.landmarks[j].copy()
                moved.append(landmark_key(j))
        for key in moved:
            self.relinearise.update(self._touch.get(key, ()))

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
        ids = list(self.lin_landmarks)
        lms = np.zeros((max(ids, default=-1) + 1, 2))
        for j in ids:
            lms[j] = self.lin_landmarks[j]
        with np.errstate(all="ignore"):
            for term in terms.values():
                term.prime(self.lin_states, self.lin_controls, lms)
        try:
            linear = graph.linearize(point)
        finally:
            for term in terms.values():
                term.unprime()
        self.times["linearise"] += time.perf_counter() - t0
        out = gtsam.NonlinearFactorGraph()
        for m in range(linear.size()):
            out.add(gtsam.LinearContainerFactor(linear.at(m), point))
        return out

    def commit(self, force: bool = False) -> gtsam.ISAM2Result:
        """Hand the pending factors and values to ISAM2 (rebuilt from everything after a failure),
        with the custom factors marked for relinearisation swapped for new linearisations.

        The start priors are kept apart (:meth:`shift_priors` swaps them) and enter ISAM2
        first, the first time or after a rebuild."""
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if self.broken:
            self.isam = self._new_isam()
            self._priors_in = False
            self._custom_index.clear()
            self.relinearise = set(self._custom)
            values = self._current_values()
            graph.push_back(self._all)
        priors = not self._priors_in
        if priors:
            graph.push_back(self.prior_factors)
        graph.push_back(self._pending)
        n_native = graph.size()
        fids = sorted(self.relinearise, key=repr)
        remove = [self._custom_index[f] for f in fids if f in self._custom_index]
        graph.push_back(self._linearised_customs(fids))
        values.insert(self._pending_values)
        self.linearised += len(fids)
        t0 = time.perf_counter()
        result = self.isam.update(graph, values, remove, None, None, None, force)
        self.times["isam2"] += time.perf_counter() - t0
        self.broken = False
        indices = list(result.getNewFactorsIndices())
        if priors:
            start = n_native - self._pending.size() - self.prior_factors.size()
            self.prior_indices = indices[start : start + self.prior_factors.size()]
            self._priors_in = True
        for fid, index in zip(fids, indices[n_native:], strict=True):
            self._custom_index[fid] = index
        self.relinearise = set()
        self._all.push_back(self._pending)
        self._pending, self._pending_values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        return result

    def _current_values(self) -> gtsam.Values:
        """The last estimate of every variable committed so far, as ``Values``."""
        values = gtsam.Values()
        for i in range(self.states.shape[0]):
            first = self.layout.first_step(i)
            for k in range(first, int(self.grown[i]) + 1):
                if self._pending_values.exists(state_key(i, k)):
                    continue
                values.insert(state_key(i, k), gtsam.Pose2(*map(float, self.states[i, k])))
                if k >= 1:
                    values.insert(control_key(i, k - 1), np.array([self.controls[i, k - 1]]))
        for j, pos in self.landmarks.items():
            if not self._pending_values.exists(landmark_key(j)):
                values.insert(landmark_key(j), np.array(pos, dtype=float))
        return values

    def read_estimate(self) -> None:
        """Take ISAM2's estimate into :attr:`states`, :attr:`controls`, :attr:`landmarks`;
        :class:`FloatingPointError` (nothing taken) if it is not finite."""
        t0 = time.perf_counter()
        est = self.isam.calculateEstimate()
        poses = gtsam.utilities.extractPose2(est)  # key order: player-major, then step
        us = gtsam.utilities.extractVectors(est, "u")
        states, controls = self.states.copy(), self.controls.copy()
        at_pose = at_u = 0
        for i in range(self.states.shape[0]):
            first, last = self.layout.first_step(i), int(self.grown[i])
            if last < first:
                continue
            states[i, first : last + 1] = poses[at_pose : at_pose + last + 1 - first]
            if last:
                controls[i, :last] = us[at_u : at_u + last, 0]
            at_pose, at_u = at_pose + last + 1 - first, at_u + last
        ids = sorted(self.landmarks)
        ls = gtsam.utilities.extractVectors(est, "l") if ids else np.zeros((0, 2))
        lms = {j: np.array(ls[m], dtype=float) for m, j in enumerate(ids)}
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(controls))):
            raise FloatingPointError("ISAM2's estimate is not finite")
        if any(not np.all(np.isfinite(v)) for v in lms.values()):
            raise FloatingPointError("ISAM2's landmark estimate is not finite")
        self.states, self.controls, self.landmarks = states, controls, lms
        self.times["estimate"] += time.perf_counter() - t0

    def shift_priors(self, priors: gtsam.NonlinearFactorGraph) -> None:
        """Swap the start prior factors in ISAM2 for ``priors``."""
        result = self.isam.update(priors, gtsam.Values(), self.prior_indices)
        self.prior_indices = list(result.getNewFactorsIndices())
        self.prior_factors = priors
