"""Factor builders, one per term type, and the :class:`LeastSquaresProblem` they form.

Native GTSAM factors are used where their whitened error equals the game's residual
(:mod:`gtpslam_env.game`) exactly: lane tracking (``PoseTranslationPrior2D`` with precision
0 on x), heading (``PoseRotationPrior2D``), control effort and odometry (``PriorFactorVector``), the
initial prior (translation + rotation priors), landmark returns (``BearingRangeFactor2D``,
error order [bearing, range]) and inter-vehicle returns of a fixed target seen from a
variable observer (``KnownLandmarkFactorPose2``: ``R(θ)ᵀ(t − p) − z``). The dynamics step
with an explicit control, the 1/d interaction, inter-vehicle returns with a variable
target, and landmark returns from a fixed pose are ``gtsam.CustomFactor``s whose
callbacks call the residual and Jacobian functions of ``game``/``sensors``/``dynamics``.

Custom factors come in :class:`CustomTerm` groups. A term evaluates all its factors in one
vectorised call when :meth:`CustomTerm.prime`\\ d with the arrays of the ``Values`` about to
be linearised (the Python LM does this, see :mod:`gtpslam_env.solver.lm`); the callbacks
then only hand out slices. Unprimed (e.g. inside GTSAM's own optimizers) each callback
reads its variables from the ``Values`` it is given and evaluates the same functions.
Constants (other players' states held fixed, a known ``x_0``) are taken from the base
arrays the term was built with.

In a joint problem with many pairs (the close-range games of the scenario suite) the pair terms
are one :class:`PairTerm` a step whose ``2S + 1`` rows carry the separate terms' Gauss–Newton
model exactly (``JᵀJ``, ``Jᵀr``, ``‖r‖²``), so GTSAM eliminates far fewer rows.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache, partial

import gtsam
import numpy as np

from gtpslam_env import game as game_terms
from gtpslam_env import sensors
from gtpslam_env.game import Game, Measurements
from gtpslam_env.measurements import LandmarkReturns, OdometryReturns, RelativeReturns
from gtpslam_env.solver.variables import (
    Layout,
    control_key,
    landmark_key,
    pose_array,
    state_key,
    to_pose_tangent,
)

Arrays = tuple[np.ndarray, np.ndarray, np.ndarray | None]


def _isotropic(sigma: float, dim: int = 1) -> gtsam.noiseModel.Base:
    return gtsam.noiseModel.Isotropic.Sigma(dim, float(sigma))


_UNIT_MODELS: dict[int, gtsam.noiseModel.Base] = {}


def _unit(dim: int) -> gtsam.noiseModel.Base:
    """A shared unit noise model (custom factors return whitened residuals)."""
    model = _UNIT_MODELS.get(dim)
    if model is None:
        model = _UNIT_MODELS[dim] = gtsam.noiseModel.Unit.Create(dim)
    return model


# --- native factors ---------------------------------------------------------------


def add_initial_prior(graph: gtsam.NonlinearFactorGraph, i: int, game: Game) -> None:
    """Player ``i``'s prior on ``x_0`` (translation and rotation priors, world frame)."""
    mean, std = game.initial_states[i], game.initial_std[i]
    key = state_key(i, 0)
    graph.add(gtsam.PoseTranslationPrior2D(key, mean[:2].copy(), gtsam.noiseModel.Diagonal.Sigmas(std[:2].copy())))
    graph.add(gtsam.PoseRotationPrior2D(key, gtsam.Rot2(float(mean[2])), _isotropic(std[2])))


def add_lane_tracking(graph: gtsam.NonlinearFactorGraph, i: int, game: Game, steps: Sequence[int]) -> None:
    """Lane tracking ``(p_y − y_target)/σ_lane`` on player ``i``'s states at ``steps``; on a curved
    road ``(n·(p − o) − d_target)/σ_lane`` in the step's road frame: a translation prior at
    ``o + d_target·n`` whose square-root information ``[nᵀ/σ; 0]`` keeps the normal component only."""
    if game.curved:
        frames = game.road_frames[i]
        for k in steps:
            o, psi = frames[k, :2], float(frames[k, 2])
            n = np.array([-np.sin(psi), np.cos(psi)])
            model = gtsam.noiseModel.Gaussian.SqrtInformation(np.array([n / game.sigma_lane[i], [0.0, 0.0]]))
            graph.add(gtsam.PoseTranslationPrior2D(state_key(i, k), o + game.lane_targets[i, k] * n, model))
        return
    model = gtsam.noiseModel.Diagonal.Precisions(np.array([0.0, 1.0 / game.sigma_lane[i] ** 2]))
    targets = np.zeros((game.horizon + 1, 2))
    targets[:, 1] = game.lane_targets[i]
    for k in steps:
        graph.add(gtsam.PoseTranslationPrior2D(state_key(i, k), targets[k], model))


def add_heading(graph: gtsam.NonlinearFactorGraph, i: int, game: Game, steps: Sequence[int]) -> None:
    """Heading alignment ``wrap(θ − ψ)/σ_heading`` on player ``i``'s states at ``steps`` (``ψ = 0`` on the
    straight road, the road frame's on a curved one)."""
    model = _isotropic(game.sigma_heading[i])
    zero = gtsam.Rot2(0.0)
    curved = game.curved
    for k in steps:
        ref = zero if not curved else gtsam.Rot2(float(game.road_frames[i, k, 2]))
        graph.add(gtsam.PoseRotationPrior2D(state_key(i, k), ref, model))


def add_control_effort(
    graph: gtsam.NonlinearFactorGraph, i: int, game: Game, steps: Sequence[int] | None = None
) -> None:
    """Control effort ``(u − u_ref)/σ_control`` on player ``i``'s controls ``u_k``, ``k`` in ``steps``
    (default: all); ``u_ref = 0`` on the straight road, the lane-keeping yaw rate on a curved one."""
    if game.speed_channel:
        # u_k = (ω_k, v_k): the effort on ω_k and the speed tracking (v_k − v_pref)/σ_speed in one prior
        model = gtsam.noiseModel.Diagonal.Sigmas(np.array([game.sigma_control[i], game.sigma_speed], dtype=float))
        v_pref = float(game.speed[i])
        for k in range(game.horizon) if steps is None else steps:
            ref = np.array([0.0 if not game.curved else game.control_ref[i, k], v_pref], dtype=float)
            graph.add(gtsam.PriorFactorVector(control_key(i, k), ref, model))
        return
    model = _isotropic(game.sigma_control[i])
    zero = np.zeros(1)
    curved = game.curved
    for k in range(game.horizon) if steps is None else steps:
        ref = zero if not curved else np.array([game.control_ref[i, k]], dtype=float)
        graph.add(gtsam.PriorFactorVector(control_key(i, k), ref, model))


def add_odometry(graph: gtsam.NonlinearFactorGraph, returns: OdometryReturns) -> None:
    """Odometry ``(u_k − z)/σ`` (``game.odometry_residual``): a ``PriorFactorVector`` on each
    returned control ``u_k`` of its observer."""
    for m in range(len(returns)):
        graph.add(
            gtsam.PriorFactorVector(
                control_key(int(returns.observer[m]), int(returns.step[m])),
                np.array([returns.values[m]], dtype=float),
                _isotropic(returns.std[m]),
            )
        )


def add_landmark_returns(graph: gtsam.NonlinearFactorGraph, returns: LandmarkReturns) -> None:
    """``BearingRangeFactor2D`` per return (observer pose and landmark both variables)."""
    models: dict[tuple[float, float], gtsam.noiseModel.Base] = {}  # returns share a few σ pairs
    rows = zip(
        returns.observer.tolist(), returns.step.tolist(), returns.landmark.tolist(),
        returns.values.tolist(), returns.std.tolist(), strict=True,
    )  # fmt: skip
    for observer, step, landmark, (r, b), (sr, sb) in rows:
        model = models.get((sb, sr))
        if model is None:
            model = models[sb, sr] = gtsam.noiseModel.Diagonal.Sigmas(np.array([sb, sr]))
        graph.add(
            gtsam.BearingRangeFactor2D(state_key(observer, step), landmark_key(landmark), gtsam.Rot2(b), r, model)
        )


def add_relative_returns_fixed_target(
    graph: gtsam.NonlinearFactorGraph, returns: RelativeReturns, states: np.ndarray
) -> None:
    """``KnownLandmarkFactorPose2`` per return whose target is a constant (from ``states``)."""
    models: dict[tuple[float, ...], gtsam.noiseModel.Base] = {}  # returns share a few σ pairs
    targets = states[returns.target, returns.step, :2]
    for m, (observer, step) in enumerate(zip(returns.observer.tolist(), returns.step.tolist(), strict=True)):
        std = tuple(returns.std[m].tolist())
        model = models.get(std)
        if model is None:
            model = models[std] = gtsam.noiseModel.Diagonal.Sigmas(np.array(std))
        graph.add(
            gtsam.KnownLandmarkFactorPose2(state_key(observer, step), targets[m], returns.values[m].copy(), model)
        )


# --- custom factors ---------------------------------------------------------------


class CustomTerm:
    """A group of CustomFactors of one term type, evaluated together when primed.

    Subclasses define ``_arrays_inputs(states, controls, landmarks)`` (inputs of every
    factor, stacked along axis 0), ``_values_inputs(m, values)`` (inputs of factor ``m``
    alone, read from a ``Values``) and ``_compute(*inputs)`` returning the whitened
    residuals ``(rows, ...)`` and a dict slot → tangent Jacobians ``(rows, ..., dim)``.
    Factor ``m`` owns ``rows[m]`` of a primed evaluation (``local_rows[m]`` of its own
    unprimed one) and has one key per slot in ``slots[m]``.
    """

    def __init__(self) -> None:
        self.factors: list[gtsam.CustomFactor] = []
        self._rows: list[int | slice] = []
        self._local_rows: list[int | slice] = []
        self._slots: list[tuple] = []
        self._primed: tuple[np.ndarray, dict] | None = None
        self._ref = weakref.ref(self)  # what the factors' callbacks hold (see _add)
        # callbacks answered so far (primed or not), and those of them with Jacobians (linearisations);
        # measured: 44 ns per callback, 1.1 ms of a 0.67 s gtp-slam estimate (25,647 callbacks)
        self.evaluations = 0
        self.linearizations = 0

    def _add(self, keys: list[int], slots: tuple, row: int | slice, dim: int, local_row: int | slice = 0) -> None:
        m = len(self.factors)
        self._rows.append(row)
        self._local_rows.append(local_row)
        self._slots.append(slots)
        # A weak reference: a callback holding its term strongly would form a cycle through C++
        # (term -> factor -> callback -> term) that Python's GC cannot see, leaking every graph.
        model = _UNIT_MODELS.get(dim) or _unit(dim)
        self.factors.append(gtsam.CustomFactor(model, keys, partial(_call_term, self._ref, m)))

    def prime(self, states: np.ndarray, controls: np.ndarray, landmarks: np.ndarray | None) -> None:
        """Evaluate every factor at these arrays; callbacks return the cached results."""
        self._primed = self._compute(*self._arrays_inputs(states, controls, landmarks))

    def unprime(self) -> None:
        self._primed = None

    def rebase(self, states: np.ndarray) -> None:
        """Take the constants (the states held fixed) from ``states`` ``(N, K+1, 3)`` from now on, as
        if the term had been built with them; a term without constants ignores it."""

    def _error(self, m: int, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        self.evaluations += 1
        self.linearizations += H is not None
        primed = self._primed
        if primed is None:
            r, jac = self._compute(*self._values_inputs(m, values))
            row = self._local_rows[m]
        else:
            r, jac = primed
            row = self._rows[m]
        if H is not None:
            for h, s in enumerate(self._slots[m]):
                H[h] = jac[s][row]
        return r[row]

    def _arrays_inputs(self, states, controls, landmarks) -> tuple:
        raise NotImplementedError

    def _values_inputs(self, m: int, values: gtsam.Values) -> tuple:
        raise NotImplementedError

    def _compute(self, *inputs) -> tuple[np.ndarray, dict]:
        raise NotImplementedError


def _call_term(term: weakref.ref, m: int, this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
    owner = term()
    if owner is None:
        raise RuntimeError("a custom factor outlived the term that computes it: keep the LeastSquaresProblem alive")
    return owner._error(m, this, values, H)


def _pose_or_constant(values: gtsam.Values, player: int, step: int, layout: Layout, base: np.ndarray) -> np.ndarray:
    if player in layout.players and step >= layout.first_step(player):
        return pose_array(values.atPose2(state_key(player, step)))
    return base[player, step]


class DynamicsTerm(CustomTerm):
    """Dynamics ``(f(x_k, u_k) − x_{k+1})/σ_dyn`` of player ``i``: factors on ``(x_k, u_k, x_{k+1})``.

    With ``x_0`` fixed the first factor is on ``(u_0, x_1)`` with ``x_0`` a constant.
    """

    def __init__(self, i: int, game: Game, layout: Layout, base_states: np.ndarray) -> None:
        super().__init__()
        self.i, self.game, self.layout = i, game, layout
        self.x0 = np.array(base_states[i, 0], dtype=float)
        for k in range(game.horizon):
            if k >= layout.first_step(i):
                keys, slots = [state_key(i, k), control_key(i, k), state_key(i, k + 1)], (0, 1, 2)
            else:
                keys, slots = [control_key(i, k), state_key(i, k + 1)], (1, 2)
            self._add(keys, slots, k, 3)

    def _arrays_inputs(self, states, controls, landmarks):
        x = states[self.i]
        return x[:-1], controls[self.i], x[1:]

    def _values_inputs(self, k, values):
        i = self.i
        if k >= self.layout.first_step(i):
            xk = pose_array(values.atPose2(state_key(i, k)))
        else:
            xk = self.x0
        u = values.atVector(control_key(i, k))
        xk1 = pose_array(values.atPose2(state_key(i, k + 1)))
        return xk[None], u[None] if self.game.speed_channel else u[:1], xk1[None]

    def rebase(self, states: np.ndarray) -> None:
        self.x0 = np.array(states[self.i, 0], dtype=float)

    def _compute(self, xk, u, xk1):
        g = self.game
        if g.speed_channel:  # u (M, 2): (ω_k, v_k)
            yaw, v = u[:, 0], u[:, 1]
            r = game_terms.dynamics_residual(xk, yaw, xk1, v, g.dt, g.sigma_dynamics)
            a, b, c = game_terms.speed_dynamics_residual_jacobians(xk, yaw, v, g.dt, g.sigma_dynamics)
        else:
            v = g.speed[self.i]
            r = game_terms.dynamics_residual(xk, u, xk1, v, g.dt, g.sigma_dynamics)
            a, b, c = game_terms.dynamics_residual_jacobians(xk, u, v, g.dt, g.sigma_dynamics)
        return r, {0: to_pose_tangent(a, xk[..., 2]), 1: b, 2: to_pose_tangent(c, xk1[..., 2])}


class AccelerationTerm(CustomTerm):
    """The speed channel's acceleration ``((v_k − v_{k−1})/dt)/σ_accel`` of player ``i``: a factor on
    ``(u_{k−1}, u_k)`` for ``k ≥ 1`` and on ``u_0`` alone (``v_{−1}`` the game's ``initial_speed``)."""

    def __init__(self, i: int, game: Game) -> None:
        super().__init__()
        self.i, self.game = i, game
        self._add([control_key(i, 0)], (1,), 0, 1)
        for k in range(1, game.horizon):
            # unprimed, its own evaluation is of (v_{k−1}, v_k), whose second row is this factor's
            self._add([control_key(i, k - 1), control_key(i, k)], (0, 1), k, 1, local_row=1)

    def _arrays_inputs(self, states, controls, landmarks):
        return (np.asarray(controls[self.i], dtype=float)[:, 1],)

    def _values_inputs(self, k, values):
        v = values.atVector(control_key(self.i, k))[1:]
        if k == 0:
            return (v,)
        return (np.concatenate([values.atVector(control_key(self.i, k - 1))[1:], v]),)

    def _compute(self, v):
        g = self.game
        r = game_terms.acceleration_residual(v, g.initial_speed[self.i], g.dt, g.sigma_accel)  # (M, 1)
        scale = 1.0 / (g.dt * g.sigma_accel)
        current = np.zeros((len(v), 1, 2))
        current[:, 0, 1] = scale
        previous = np.zeros((len(v), 1, 2))
        previous[:, 0, 1] = -scale
        return r, {0: previous, 1: current}


class InteractionTerm(CustomTerm):
    """Interaction ``(1/‖p_a − p_b‖)/σ_b`` for a list of player pairs: one factor per step.

    The factor at step ``k`` stacks every pair's residual and has a key for each
    variable state among the pairs' players at ``k``; the other players' states are
    constants from ``base_states``. Steps with no variable state are left out.
    """

    def __init__(self, pairs: Sequence[tuple[int, int]], game: Game, layout: Layout, base_states: np.ndarray) -> None:
        super().__init__()
        self.game, self.layout = game, layout
        self.base = np.array(base_states, dtype=float)
        self.a = np.array([p[0] for p in pairs], dtype=np.int64)
        self.b = np.array([p[1] for p in pairs], dtype=np.int64)
        involved = sorted(set(self.a.tolist()) | set(self.b.tolist()))
        self.variable_players = [p for p in involved if p in layout.players]
        # each pair's end in the slot order of variable_players (-1: a constant), for _pair_jacobians
        slot = {p: v for v, p in enumerate(self.variable_players)}
        self._slot_a = np.array([slot.get(int(p), -1) for p in self.a], dtype=np.int64)
        self._slot_b = np.array([slot.get(int(p), -1) for p in self.b], dtype=np.int64)
        self._steps: list[int] = []
        for k in range(game.horizon + 1):
            slots = tuple(p for p in self.variable_players if k >= layout.first_step(p))
            if slots:
                self._steps.append(k)
                self._add([state_key(p, k) for p in slots], slots, k, self._step_rows(len(pairs)))
        self._factor_of_step = {k: m for m, k in enumerate(self._steps)}

    def _step_rows(self, n_pairs: int) -> int:
        """The residual rows of a step's factor: one per pair."""
        return n_pairs

    def factor_at(self, k: int) -> int | None:
        """The index in ``factors`` of step ``k``'s factor (``None``: no variable state at ``k``)."""
        return self._factor_of_step.get(k)

    def _pair_jacobians(self, ha, hb, xa, xb) -> dict[int, np.ndarray]:
        """Slot → ``(M, P, 3)`` tangent Jacobians of every pair's residual with respect to that
        player's state, from the world-frame ``∂r/∂x_a``, ``∂r/∂x_b`` ``(M, P, 1, 3)``: one scatter of
        each end's rows into a zeroed array (a pair's two ends are distinct), no pass per player."""
        m, n_pairs = ha.shape[:2]
        jac = np.zeros((len(self.variable_players) * n_pairs, m, 3))  # (slot, pair) major: whole-row copies
        for ends, h, x in ((self._slot_a, ha, xa), (self._slot_b, hb, xb)):
            pairs = np.flatnonzero(ends >= 0)
            tangent = to_pose_tangent(h[:, pairs], x[:, pairs, 2])[..., 0, :]  # (M, pairs, 3)
            jac[ends[pairs] * n_pairs + pairs] = tangent.transpose(1, 0, 2)
        jac = jac.reshape(len(self.variable_players), n_pairs, m, 3).transpose(0, 2, 1, 3)
        return {p: jac[v] for v, p in enumerate(self.variable_players)}  # each (M, P, 3)

    def rebase(self, states: np.ndarray) -> None:
        self.base = np.array(states, dtype=float)

    def _arrays_inputs(self, states, controls, landmarks):
        x = states.transpose(1, 0, 2)  # (K+1, N, 3)
        return x[:, self.a], x[:, self.b]

    def _values_inputs(self, m, values):
        k = self._steps[m]
        xa = np.array([_pose_or_constant(values, p, k, self.layout, self.base) for p in self.a])
        xb = np.array([_pose_or_constant(values, p, k, self.layout, self.base) for p in self.b])
        return xa[None], xb[None]

    def _compute(self, xa, xb):
        sigma = self.game.sigma_interaction
        r = game_terms.interaction_residual(xa, xb, sigma)[..., 0]  # (M, P)
        ha, hb = game_terms.interaction_residual_jacobians(xa, xb, sigma)
        return r, self._pair_jacobians(ha, hb, xa, xb)


class ProximityTerm(InteractionTerm):
    """Proximity ``max(0, 1 − e)/σ_p`` (:func:`gtpslam_env.game.proximity_residual`) for a list of
    player pairs: one factor per step, laid out as :class:`InteractionTerm`."""

    def __init__(self, pairs: Sequence[tuple[int, int]], game: Game, layout: Layout, base_states: np.ndarray) -> None:
        super().__init__(pairs, game, layout, base_states)
        self._angles = None  # (K+1, P) the ellipses' directions on a curved road
        if game.curved:
            frames = game.road_frames.transpose(1, 0, 2)  # (K+1, N, 3)
            self._angles = game_terms.pair_angle(frames[:, self.a], frames[:, self.b])

    def _arrays_inputs(self, states, controls, landmarks):
        xa, xb = super()._arrays_inputs(states, controls, landmarks)
        return xa, xb, self._angles

    def _values_inputs(self, m, values):
        xa, xb = super()._values_inputs(m, values)
        k = self._steps[m]
        return xa, xb, None if self._angles is None else self._angles[k : k + 1]

    def _compute(self, xa, xb, angle=None):
        g = self.game
        args = (g.proximity_length, g.proximity_width, g.sigma_proximity, angle)
        r = game_terms.proximity_residual(xa, xb, *args)[..., 0]  # (M, P)
        ha, hb = game_terms.proximity_residual_jacobians(xa, xb, *args)
        return r, self._pair_jacobians(ha, hb, xa, xb)


class ContactTerm(ProximityTerm):
    """Contact barrier ``max(0, 1/c − 1)/σ_c`` (:func:`gtpslam_env.game.contact_residual`) for a list of
    player pairs: one factor per step, laid out as :class:`ProximityTerm`."""

    def _compute(self, xa, xb, angle=None):
        g = self.game
        args = (g.contact_length, g.contact_width, g.sigma_contact, angle)
        r = game_terms.contact_residual(xa, xb, *args)[..., 0]  # (M, P)
        ha, hb = game_terms.contact_residual_jacobians(xa, xb, *args)
        return r, self._pair_jacobians(ha, hb, xa, xb)


class PairTerm(ProximityTerm):
    """The interaction, proximity and contact terms of a list of pairs together (those the game has),
    one factor per step whose rows are compressed: exact for the Gauss–Newton model.

    A step's ``P·T`` pair rows (``T`` terms) act on ``2S`` columns only (a pair residual depends on
    positions, not headings; ``S`` variable players), so the ``2S + 1`` rows of ``R`` with
    ``RᵀR = [J r]ᵀ[J r]`` (the augmented Gram, factored by LAPACK's pivoted Cholesky ``dpstrf``)
    carry everything a linearisation holds: ``JᵀJ``, ``Jᵀr`` and ``‖r‖²``, so the linear factor
    ``‖R_J δ + R_r‖²`` equals ``‖J δ + r‖²`` for every ``δ`` (to round-off) and the factor's error is
    the terms' cost. GTSAM then eliminates ``2S + 1`` rows a step instead of ``P·T`` (at N = 16 on
    the dense road 33 instead of 360, and one callback instead of three). The factor's residual is
    not the terms' residual vector, so its Jacobians are no derivatives of it: only the Gaussian
    it linearises to (and its error) are the terms'. Rows a pair's hinge leaves at zero add nothing
    to the Gram, exactly. :func:`build_problem` uses it where it has fewer rows than the separate
    :class:`InteractionTerm`, :class:`ProximityTerm` and :class:`ContactTerm` (which stay the
    reference, see ``tests/gtpslam_env/solver/test_solver_pair_term.py``).
    """

    def __init__(self, pairs: Sequence[tuple[int, int]], game: Game, layout: Layout, base_states: np.ndarray) -> None:
        super().__init__(pairs, game, layout, base_states)
        n_slots = len(self.variable_players)
        self._n = n = 2 * n_slots + 1
        # a pair end's slot present at a step (a fixed x_0 is a constant): (K+1, S)
        firsts = np.array([layout.first_step(p) for p in self.variable_players])
        self._present = np.arange(game.horizon + 1)[:, None] >= firsts[None, :]
        self._step_index = np.array(self._steps, dtype=np.int64)
        # where each pair's Gram entries go in the (n, n) augmented Gram: the columns of end a, end b, r
        ca = 2 * np.maximum(self._slot_a, 0)[:, None] + np.arange(2)  # (P, 2)
        cb = 2 * np.maximum(self._slot_b, 0)[:, None] + np.arange(2)
        cr = np.full((len(self.a), 1), n - 1)
        blocks = [(ca, ca), (cb, cb), (ca, cb), (ca, cr), (cb, cr)]  # the upper half (_augmented_gram)
        self._upper = np.triu(np.ones((n, n)))
        self._gram_index = np.concatenate(
            [(rows[:, :, None] * n + cols[:, None, :]).reshape(len(self.a), -1) for rows, cols in blocks], axis=1
        )  # (P, 16)

    def _step_rows(self, n_pairs: int) -> int:
        return 2 * len(self.variable_players) + 1

    def _arrays_inputs(self, states, controls, landmarks):
        xa, xb, angle = super()._arrays_inputs(states, controls, landmarks)
        return xa, xb, angle, self._present, self._step_index

    def _values_inputs(self, m, values):
        xa, xb, angle = super()._values_inputs(m, values)
        k = self._steps[m]
        return xa, xb, angle, self._present[k : k + 1], np.zeros(1, dtype=np.int64)

    def _compute(self, xa, xb, angle, present, steps):
        """Rows ``(M, n)`` and slot Jacobians ``(M, n, 3)`` at the ``steps`` of ``(M, ...)`` inputs (others zero)."""
        r, h = pair_rows(self.game, xa, xb, angle)  # (M, P, T), (M, P, T, 2)
        aug = self._augmented_gram(r[steps], h[steps], xa[steps, :, 2], xb[steps, :, 2], present[steps])
        root = np.zeros_like(aug)
        upper, dpstrf = self._upper, _dpstrf()
        for m in range(len(aug)):
            c, piv, rank, info = dpstrf(aug[m], lower=0)  # LAPACK's pivoted Cholesky: ρᵀρ = Pᵀ aug P
            if info < 0:
                raise ValueError(f"pivoted Cholesky of a pair step's Gram failed (LAPACK info {info})")
            root[m][:rank, piv - 1] = (c * upper)[:rank]  # rows past the numerical rank stay zero
        n_slots = len(self.variable_players)
        out_r = np.zeros((len(r), self._n))
        out_r[steps] = root[:, :, -1]
        jac = np.zeros((n_slots, len(r), self._n, 3))
        jac[:, steps, :, :2] = root[:, :, :-1].reshape(len(aug), self._n, n_slots, 2).transpose(2, 0, 1, 3)
        return out_r, {p: jac[v] for v, p in enumerate(self.variable_players)}

    def _augmented_gram(self, r, h, theta_a, theta_b, present):
        """``[J r]ᵀ[J r]`` ``(M, n, n)`` of each step's pair rows, ``J`` in the slots' tangent
        coordinates (x, y of each; the heading column is zero), assembled pair by pair."""
        m_steps, n_pairs = r.shape[:2]
        n = self._n

        def turn(theta, slot):  # cos, sin of the end's heading (world into its tangent frame); 0 for a constant end
            live = (slot >= 0)[None, :] & present[:, np.maximum(slot, 0)]
            return np.cos(theta) * live, np.sin(theta) * live

        h0, h1 = h[..., 0], h[..., 1]
        w00, w01, w11 = (h0 * h0).sum(-1), (h0 * h1).sum(-1), (h1 * h1).sum(-1)  # Σ_t h hᵀ, world frame
        g0, g1 = (h0 * r).sum(-1), (h1 * r).sum(-1)  # Σ_t h r
        (ca, sa), (cb, sb) = turn(theta_a, self._slot_a), turn(theta_b, self._slot_b)
        # end a's tangent rows are T_a h, end b's −T_b h, T = [[c, s], [−s, c]]; W T_bᵀ's columns:
        wu0, wu1 = w00 * cb + w01 * sb, w01 * cb + w11 * sb
        wv0, wv1 = w01 * cb - w00 * sb, w11 * cb - w01 * sb
        cs_a, cs_b = ca * sa, cb * sb
        # the upper half: the symmetric diagonal blocks halved, the cross block and the gradients whole
        values = np.empty((m_steps, n_pairs, 16))
        values[..., 0] = 0.5 * (ca * ca * w00 + 2.0 * cs_a * w01 + sa * sa * w11)
        values[..., 1] = values[..., 2] = 0.5 * ((ca * ca - sa * sa) * w01 + cs_a * (w11 - w00))
        values[..., 3] = 0.5 * (sa * sa * w00 - 2.0 * cs_a * w01 + ca * ca * w11)
        values[..., 4] = 0.5 * (cb * cb * w00 + 2.0 * cs_b * w01 + sb * sb * w11)
        values[..., 5] = values[..., 6] = 0.5 * ((cb * cb - sb * sb) * w01 + cs_b * (w11 - w00))
        values[..., 7] = 0.5 * (sb * sb * w00 - 2.0 * cs_b * w01 + cb * cb * w11)
        values[..., 8] = -(ca * wu0 + sa * wu1)
        values[..., 9] = -(ca * wv0 + sa * wv1)
        values[..., 10] = -(ca * wu1 - sa * wu0)
        values[..., 11] = -(ca * wv1 - sa * wv0)
        values[..., 12] = ca * g0 + sa * g1
        values[..., 13] = ca * g1 - sa * g0
        values[..., 14] = -(cb * g0 + sb * g1)
        values[..., 15] = -(cb * g1 - sb * g0)
        index = self._gram_index[None] + (np.arange(m_steps) * n * n)[:, None, None]
        half = np.bincount(index.ravel(), values.ravel(), minlength=m_steps * n * n).reshape(m_steps, n, n)
        gram = half + half.transpose(0, 2, 1)
        gram[:, -1, -1] = np.einsum("mpt,mpt->m", r, r)
        return gram


def pair_rows(game: Game, xa: np.ndarray, xb: np.ndarray, angle: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The pair terms the game has (interaction, proximity, contact, in that order) of the pairs
    ``(xa, xb)`` ``(..., 3)``: residuals ``(..., T)`` and their world gradients with respect to
    end a's position ``(..., T, 2)`` (end b's is the negative), from :mod:`gtpslam_env.game`."""
    res, grad = [], []
    if game.interactions:
        res.append(game_terms.interaction_residual(xa, xb, game.sigma_interaction))
        grad.append(game_terms.interaction_residual_jacobians(xa, xb, game.sigma_interaction)[0])
    if game.proximity:
        args = (game.proximity_length, game.proximity_width, game.sigma_proximity, angle)
        res.append(game_terms.proximity_residual(xa, xb, *args))
        grad.append(game_terms.proximity_residual_jacobians(xa, xb, *args)[0])
    if game.contact:
        args = (game.contact_length, game.contact_width, game.sigma_contact, angle)
        res.append(game_terms.contact_residual(xa, xb, *args))
        grad.append(game_terms.contact_residual_jacobians(xa, xb, *args)[0])
    return np.concatenate(res, axis=-1), np.concatenate(grad, axis=-2)[..., :2]


@cache
def _dpstrf():
    """LAPACK's pivoted Cholesky (imported on first use: SciPy's linalg is not otherwise loaded here)."""
    from scipy.linalg.lapack import dpstrf

    return dpstrf


def _pair_term_rows(game: Game, n_pairs: int, n_slots: int) -> tuple[int, int]:
    """The rows of a step's separate pair terms and of a :class:`PairTerm`'s factor."""
    kinds = int(game.interactions) + int(game.proximity) + int(game.contact)
    return n_pairs * kinds, 2 * n_slots + 1


class RoadTerm(CustomTerm):
    """Road ``(max(0, y_lo − p_y) + max(0, p_y − y_hi))/σ_road`` of player ``i``: a factor per variable state."""

    def __init__(self, i: int, game: Game, layout: Layout) -> None:
        super().__init__()
        self.i, self.game = i, game
        self.steps = np.arange(layout.first_step(i), game.horizon + 1)
        for m, k in enumerate(self.steps.tolist()):
            self._add([state_key(i, k)], (0,), m, 1)

    def _frames(self, steps):
        g = self.game
        return None if g.road_frames is None else g.road_frames[self.i, steps]

    def _arrays_inputs(self, states, controls, landmarks):
        g, s = self.game, self.steps
        return states[self.i, s], g.road_low[self.i, s], g.road_high[self.i, s], self._frames(s)

    def _values_inputs(self, m, values):
        g, k = self.game, int(self.steps[m])
        x = pose_array(values.atPose2(state_key(self.i, k)))
        return x[None], g.road_low[self.i, k : k + 1], g.road_high[self.i, k : k + 1], self._frames(slice(k, k + 1))

    def _compute(self, x, low, high, frames=None):
        sigma, barrier = self.game.sigma_road, self.game.road_barrier_terms
        r = game_terms.road_residual(x, low, high, sigma, frames, barrier)  # (M, 1)
        h = game_terms.road_residual_jacobian(x, low, high, sigma, frames, barrier)
        return r, {0: to_pose_tangent(h, x[..., 2])}  # (M, 1, 3)


class RelativeTerm(CustomTerm):
    """Inter-vehicle returns ``(h̄(x_o, x_t) − z)/σ``: one factor per step.

    The factor at step ``k`` stacks that step's returns and has a key for each variable
    state among their observers and targets; the rest are constants from ``base_states``.
    """

    def __init__(self, returns: RelativeReturns, layout: Layout, base_states: np.ndarray) -> None:
        super().__init__()
        order = np.argsort(returns.step, kind="stable")
        self.ret = returns.select(order)
        self.layout = layout
        self.base = np.array(base_states, dtype=float)
        players = sorted(set(self.ret.observer.tolist()) | set(self.ret.target.tolist()))
        self.variable_players = [p for p in players if p in layout.players]
        self._starts: list[slice] = []
        steps, starts = np.unique(self.ret.step, return_index=True)
        ends = list(starts[1:]) + [len(self.ret)]
        for k, start, end in zip(steps.tolist(), starts.tolist(), ends, strict=True):
            rows = slice(start, int(end))
            present = set(self.ret.observer[rows].tolist()) | set(self.ret.target[rows].tolist())
            slots = tuple(p for p in self.variable_players if p in present and k >= layout.first_step(p))
            if slots:
                self._starts.append(rows)
                n_rows = 2 * (int(end) - start)
                self._add(
                    [state_key(p, k) for p in slots], slots, slice(2 * start, 2 * int(end)), n_rows, slice(0, n_rows)
                )

    def rebase(self, states: np.ndarray) -> None:
        self.base = np.array(states, dtype=float)

    def _arrays_inputs(self, states, controls, landmarks):
        r = self.ret
        return states[r.observer, r.step], states[r.target, r.step], r.values, r.std, r.observer, r.target

    def _values_inputs(self, m, values):
        rows = self._starts[m]
        r = self.ret
        obs = np.array(
            [
                _pose_or_constant(values, o, k, self.layout, self.base)
                for o, k in zip(r.observer[rows], r.step[rows], strict=True)
            ]
        )
        tgt = np.array(
            [
                _pose_or_constant(values, t, k, self.layout, self.base)
                for t, k in zip(r.target[rows], r.step[rows], strict=True)
            ]
        )
        return obs, tgt, r.values[rows], r.std[rows], r.observer[rows], r.target[rows]

    def _compute(self, obs, tgt, z, std, observer, target):
        res = game_terms.relative_residual(obs, tgt, z, std)  # (M, 2)
        ho, ht = sensors.relative_position_jacobians(obs, tgt)
        ho = to_pose_tangent(ho / std[..., None], obs[..., 2])
        ht = to_pose_tangent(ht / std[..., None], tgt[..., 2])
        jac = {
            p: (ho * (observer == p)[:, None, None] + ht * (target == p)[:, None, None]).reshape(-1, 3)
            for p in self.variable_players
        }
        return res.reshape(-1), jac


class FixedPoseLandmarkTerm(CustomTerm):
    """Landmark returns ``(h(x, ℓ) − z)/σ`` taken from a constant pose: unary on the landmark."""

    def __init__(self, returns: LandmarkReturns, base_states: np.ndarray) -> None:
        super().__init__()
        self.ret = returns
        self.poses = np.array(base_states[returns.observer, returns.step], dtype=float)
        for m in range(len(returns)):
            self._add([landmark_key(int(returns.landmark[m]))], (0,), m, 2)

    def rebase(self, states: np.ndarray) -> None:
        self.poses = np.array(states[self.ret.observer, self.ret.step], dtype=float)

    def _arrays_inputs(self, states, controls, landmarks):
        return self.poses, landmarks[self.ret.landmark], self.ret.values, self.ret.std

    def _values_inputs(self, m, values):
        lm = values.atVector(landmark_key(int(self.ret.landmark[m])))
        return self.poses[m : m + 1], lm[None], self.ret.values[m : m + 1], self.ret.std[m : m + 1]

    def _compute(self, poses, lms, z, std):
        r = game_terms.landmark_residual(poses, lms, z, std)
        _, hl = sensors.range_bearing_jacobians(poses, lms)
        return r, {0: hl / std[..., None]}


# --- problems ---------------------------------------------------------------------


@dataclass
class LeastSquaresProblem:
    """One nonlinear least-squares problem: a factor graph over ``layout``'s variables.

    ``cost(states, controls, landmarks)`` is the objective from :mod:`gtpslam_env.game`
    (a player's ``L^i`` or the potential) on full arrays; it equals
    ``2 · graph.error(values)`` plus terms that involve no variable.
    """

    graph: gtsam.NonlinearFactorGraph
    layout: Layout
    terms: list[CustomTerm]
    base: Arrays
    cost: Callable[[np.ndarray, np.ndarray, np.ndarray | None], float]
    ordering: gtsam.Ordering | None = None  # the elimination ordering, if known (default: COLAMD of graph)
    # whether rebase may take the constants from new arrays: build_problem's problems whose constants
    # all live in the custom terms (False when a native factor holds one, an inter-vehicle return of a
    # target held fixed: KnownLandmarkFactorPose2); False for a problem assembled elsewhere
    rebasable: bool = False

    def initial_values(self) -> gtsam.Values:
        return self.layout.to_values(*self.base)

    def arrays(self, values: gtsam.Values) -> Arrays:
        return self.layout.from_values(values, *self.base)

    def prime(self, states: np.ndarray, controls: np.ndarray, landmarks: np.ndarray | None) -> None:
        for term in self.terms:
            term.prime(states, controls, landmarks)

    def unprime(self) -> None:
        for term in self.terms:
            term.unprime()

    def rebase(self, states: np.ndarray, controls: np.ndarray, landmarks: np.ndarray | None) -> None:
        """Make this the problem :func:`build_problem` builds from these arrays (same game, objective
        and measurements): the initial guess and the constants (the other players' states held
        fixed) are taken from them, the graph, its factors and ``ordering`` are kept. The same
        linearisation as a fresh build's, bit for bit: the custom terms read the constants, and no
        native factor holds one (``rebasable``; else a ``ValueError``)."""
        if not self.rebasable:
            raise ValueError(
                "this problem holds constants in native factors (inter-vehicle returns of a target held fixed): "
                "build it anew with build_problem instead of rebasing it"
            )
        old_states, old_controls, old_landmarks = self.base
        states, controls = np.array(states, dtype=float), np.array(controls, dtype=float)
        if states.shape != old_states.shape or controls.shape != old_controls.shape:
            raise ValueError(
                f"rebase to states {states.shape} / controls {controls.shape}: the problem was built with "
                f"{old_states.shape} / {old_controls.shape}"
            )
        if (landmarks is None) != (old_landmarks is None) or (
            landmarks is not None and np.shape(landmarks) != old_landmarks.shape
        ):
            raise ValueError(
                f"rebase to landmarks of shape {None if landmarks is None else np.shape(landmarks)}: the problem was "
                f"built with {None if old_landmarks is None else old_landmarks.shape}"
            )
        self.base = (states, controls, None if landmarks is None else np.array(landmarks, dtype=float))
        for term in self.terms:
            term.rebase(states)


def observed_landmarks(measurements: Measurements | None, observer: int | None = None) -> tuple[int, ...]:
    """Sorted indices of the landmarks with at least one return (by ``observer``, if given)."""
    if measurements is None:
        return ()
    lm = measurements.landmark_returns
    mask = np.ones(len(lm), dtype=bool) if observer is None else lm.observer == observer
    return tuple(sorted(set(lm.landmark[mask].tolist())))


def build_problem(
    game: Game,
    objective: int | None,
    states: np.ndarray,
    controls: np.ndarray,
    landmarks: np.ndarray | None = None,
    measurements: Measurements | None = None,
    *,
    start_priors: bool = True,
    driver_terms: bool = True,
    compress_pairs: bool = True,
) -> LeastSquaresProblem:
    """The best-response problem of player ``objective`` (others fixed), or the joint
    potential problem over every player when ``objective`` is None.

    ``states`` ``(N, K+1, 3)``, ``controls`` ``(N, K)``, ``landmarks`` ``(L, 2)`` are the
    initial guess of the variables and the values of the constants.

    Parts, for a caller that assembles the graph itself (:class:`gtpslam_env.solver.ibr.PotentialSolver`):
    ``start_priors=False`` leaves the uncertain starts' prior factors out of the graph,
    ``driver_terms=False`` the drivers' lane, heading, effort, dynamics and interaction
    terms (leaving the measurements). ``cost`` is the whole objective either way.

    The pair terms (interaction, proximity, contact) are one compressed :class:`PairTerm` where
    that has fewer rows than the separate terms (the close-range games, many pairs);
    ``compress_pairs=False`` keeps the separate terms (the reference; the same linearisation to
    round-off). On the default world (interaction only, few pairs) they are always separate.
    """
    n = game.n_players
    players = tuple(range(n)) if objective is None else (objective,)
    has_landmark_terms = measurements is not None and landmarks is not None
    variable_landmarks = observed_landmarks(measurements, objective) if has_landmark_terms else ()
    rebasable = True
    layout = Layout(
        players=players,
        free_initial=tuple(not game.fixed_initial(i) for i in range(n)),
        horizon=game.horizon,
        landmarks=variable_landmarks,
        control_dim=game.control_dim,
    )
    base = (np.array(states, dtype=float), np.array(controls, dtype=float), None)
    if landmarks is not None:
        base = (base[0], base[1], np.array(landmarks, dtype=float))
    graph = gtsam.NonlinearFactorGraph()
    terms: list[CustomTerm] = []

    for i in players:
        first = layout.first_step(i)
        if first == 0 and start_priors:
            add_initial_prior(graph, i, game)
        if driver_terms:
            steps = range(first, game.horizon + 1)
            add_lane_tracking(graph, i, game, steps)
            add_heading(graph, i, game, steps)
            add_control_effort(graph, i, game)
            terms.append(DynamicsTerm(i, game, layout, base[0]))
            if game.speed_channel:
                terms.append(AccelerationTerm(i, game))
            if game.road:
                terms.append(RoadTerm(i, game, layout))

    if objective is None:
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    else:
        pairs = [(objective, j) for j in range(n) if j != objective]
    separate, compressed = _pair_term_rows(game, len(pairs), len(players))
    # a best response (one variable player) has a chain to eliminate either way: the separate terms are cheaper
    if driver_terms and pairs and compress_pairs and len(players) > 1 and separate > compressed:
        terms.append(PairTerm(pairs, game, layout, base[0]))
    else:
        if driver_terms and game.interactions and pairs:
            terms.append(InteractionTerm(pairs, game, layout, base[0]))
        if driver_terms and game.proximity and pairs:
            terms.append(ProximityTerm(pairs, game, layout, base[0]))
        if driver_terms and game.contact and pairs:
            terms.append(ContactTerm(pairs, game, layout, base[0]))

    if measurements is not None:
        rel = measurements.relative_returns
        if objective is None:
            mask = rel.observer != rel.target
        else:
            mask = (rel.observer == objective) ^ (rel.target == objective)
        rel = rel.select(mask)
        obs_var = np.isin(rel.observer, players)
        tgt_var = np.isin(rel.target, players)
        first_steps = np.array([layout.first_step(p) for p in range(n)])
        obs_var &= rel.step >= first_steps[rel.observer]
        tgt_var &= rel.step >= first_steps[rel.target]
        fixed_targets = rel.select(obs_var & ~tgt_var)
        add_relative_returns_fixed_target(graph, fixed_targets, base[0])
        rebasable = len(fixed_targets) == 0
        custom = rel.select(tgt_var)
        if len(custom):
            terms.append(RelativeTerm(custom, layout, base[0]))

        odometry = measurements.odometry
        add_odometry(graph, odometry.select(np.isin(odometry.observer, players)))

        if has_landmark_terms:
            lm = measurements.landmark_returns
            lm = lm.select(np.isin(lm.observer, players))
            pose_var = lm.step >= first_steps[lm.observer]
            add_landmark_returns(graph, lm.select(pose_var))
            fixed = lm.select(~pose_var)
            if len(fixed):
                terms.append(FixedPoseLandmarkTerm(fixed, base[0]))

    for term in terms:
        for factor in term.factors:
            graph.add(factor)

    if objective is None:

        def cost(s, u, lms):
            return game_terms.potential_value(s, u, game, landmarks=lms, measurements=measurements)
    else:

        def cost(s, u, lms):
            return game_terms.player_cost_value(objective, s, u, game, landmarks=lms, measurements=measurements)

    return LeastSquaresProblem(graph=graph, layout=layout, terms=terms, base=base, cost=cost, rebasable=rebasable)
