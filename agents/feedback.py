"""Feedback Nash drivers: reactive equilibrium players at the cost of a matrix–vector product per step.

:class:`FeedbackNash` holds one scenario's feedback Nash strategies: the open-loop Nash
equilibrium ``(x̄, ū)`` solved from the scenario's NOMINAL initial states (so it does not
depend on the seed's start perturbation), the LQ approximation of the game along it and
its coupled-Riccati gains ``P_k^i`` (:mod:`gtpslam_env.solver.lq`). Each player ``i`` plays

    u_k^i = clip(ū_k^i − P_k^i (x_k − x̄_k), ±max_yaw_rate)

on the TRUE states ``x_k`` of all vehicles (full-state feedback), so it reacts to what the
others actually do, ego included, and absorbs the start perturbation and the process noise.
:func:`feedback_strategies` caches one :class:`FeedbackNash` per game content (every field
of the true game except its initial states, plus the nominal starts): with hidden driver
variation off, every seed of a config shares one solve; with it on, each seed's game differs
and gets its own. :class:`NashFeedbackAgent` is the opponent ``"feedback"``.

Far from the nominal. Lane, heading and effort terms are quadratic, so the LQ model is exact
for them; only the 1/d interaction is not, and its curvature grows as 1/d⁴: gains made at the
nominal distances hardly react to a vehicle much closer than planned. So when some pair of
vehicles is closer than ``relinearise_ratio`` (default 0.85) times its nominal distance at
that step and closer than ``relinearise_distance`` (default 8 m, where ``1/(d·σ_b)`` passes
2.5), the step is re-linearised (one iLQGames step, Fridovich-Keil et al. 2020): the
current strategies are rolled out from the true states over ``relinearise_horizon`` steps
(default 20, 4 s), the game is approximated along that rollout (gradients included), the
coupled recursion with its affine terms is run back to the current step with the nominal
value Hessian ``Z`` as terminal cost, and its first affine term ``α_k`` corrects the action:
``u_k = û_k − (α_k − ᾱ_k)``, where ``ᾱ_k`` is the same step taken from the nominal (so that
nothing changes when nobody deviates). It costs about 2 ms per re-linearised step and none
otherwise. ``relinearise_iterations`` > 1 (opt-in; default 1) iterates that step: the window's
strategies are rolled out again from the same first state, the game re-approximated along them,
and the first affine terms summed, so the correction converges towards the window game's
equilibrium (each iteration costs one more step). Whatever the deviation, the action is clipped
to ``±max_yaw_rate``. A vehicle that has left the game (crashed, off the road) is dropped: its
deviation is left out of the others' feedback and of the re-linearised game. Past the horizon the action is 0.

External players (opt-in: ``relinearise_prediction``; the default ``"strategy"`` rolls every player out by
its feedback strategy, as above). The players whose actions the law does not choose (the Gymnasium envs' ego:
the ``"feedback"`` opponents, :class:`NashFeedbackBatch`, are told the controls every vehicle applied at the
step before) can be predicted by what they do, not by their equilibrium strategy. An external player ``e``
whose control at ``k−1`` was off its plan (``|u_{k−1}^e − ū_{k−1}^e|`` above ``relinearise_tolerance``,
default 10⁻³ rad/s or m/s²) or, with ``relinearise_prediction="constant-velocity"``, whose
heading is off its plan by more than that many radians, is rolled out over the window as a moving obstacle:
``"constant-velocity"`` from its true state at the road's yaw rate (0 on a straight road) and zero
acceleration (it keeps its heading to the road and its speed), ``"turn-rate"`` at its plan's controls plus
its held deviation ``u_{k−1}^e − ū_{k−1}^e`` (constant-turn-rate extrapolation around its plan). The other
players follow their feedback strategies around it, and a step is re-linearised when that rollout brings a
driving pair with an external player closer than the threshold above at any step of the window
(``relinearise_predict``, default on), not only when a pair is close now. The window's LQ game then cuts the
external players out: their states are exogenous (their interaction terms stay in the others' objectives),
they get no gains, and ``ᾱ_k`` is the same cut game from the nominal with every player on its plan. When no
external player is off its plan nothing is rolled out and the law is the one above, to the bit. Not the
default yet: with the speed channel it avoids 79–100 % of the replay's collisions against the aggressive
egos, but by driving off the road (docs/environments/scenarios.md), and it costs the Gymnasium env about a
third of its steps/s against an ego off its plan (docs/speed.md). With the
compiled kernels the constant-speed prediction's rollout is compiled (:data:`WINDOW_ROLLOUT_KERNEL`);
the speed channel's runs in NumPy.

Step size (opt-in: ``relinearise_step="backtrack"``; the default ``"full"`` takes the window's step whole, as
above). The window's step is an iLQGames step without a line search: the full feedforward ``α`` of an LQ model
made along the window's rollout, where the road hinge is flat while the cars are inside their road limits, so the
step can take a dodging car past the road's edge. With the rule, each window's feedforward is scaled by the
largest ``ε`` of 1, ½, …, 2⁻⁵ (else 0) under which the window rolled out with the stepped strategies
``u_k = û_k − P_k δx_k − ε α_k`` (:meth:`FeedbackNash._stepped_rollout`) has a summed nonlinear cost of the kept
players no higher than the rollout itself (:meth:`FeedbackNash.window_costs`) and no kept car off the road at
more of its steps (:meth:`FeedbackNash.off_road_steps`, the world's test) — the backtracking of Fridovich-Keil et
al. with the road as a feasibility test. The nominal window ``ᾱ_k`` takes the same rule, so nothing changes when
nobody deviates. It applies to every re-linearised window (and iteration); it costs one to six more window
rollouts per re-linearised step. Measured against the aggressive egos (seeds 0–14) it keeps the overtaking cars on
the road and turns every such dodge into a collision: the window's game itself prefers the road's edge to the
contact (docs/environments/scenarios.md, "The dodges off the road"). The game's road barrier (opt-in,
``config["road_barrier"]``, :mod:`gtpslam_env.game`) changes that: with it no car left the road against either ego,
and the one-step window meets the 80 % bar on three of the four aggressive rows; iterating the window
(``relinearise_iterations=3``) lets the overtaking cut-in by (docs/environments/scenarios.md, "The road barrier").

The speed channel (``longitudinal="acceleration"``): the nominal is
:func:`agents.nash.speed_channel_equilibrium`, the LQ game has per player the 4-state ``(x, y, θ, v_{k−1})``
and the controls ``(ω_k, a_k)`` (:func:`gtpslam_env.solver.lq.speed_channel_lq_batch`), the law acts on the
true 4-states (pose and current speed, ``(N, 4)``) and returns ``(N, 2)`` controls, clipped by :meth:`FeedbackNash.clip`
(the yaw rate, ``±max_acceleration`` and the world's ``speed_bounds``), re-linearised near another car as
above (in NumPy: the compiled kernels are the constant-speed law's).

Errors. A scenario whose equilibrium cannot be solved (IBR not converged, a nominal start
off the road) or whose Riccati recursion stays singular after regularisation raises
:class:`FeedbackNashError` naming the seed and the step; non-finite states raise it at the
step they are met. No NaN action is ever returned.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from gtpslam_env import dynamics, jit, sensors
from gtpslam_env import game as game_terms
from gtpslam_env.config import ConfigError
from gtpslam_env.game import Game, stage_proximity
from gtpslam_env.observation import physical
from gtpslam_env.scenario import Scenario, ScenarioBatch
from gtpslam_env.solver import GameSolution
from gtpslam_env.solver.lq import (
    FeedbackGains,
    LQGame,
    SingularRiccatiError,
    feedback_nash_gains,
    feedback_nash_gains_batch,
    lq_approximation,
    lq_approximation_batch,
    speed_channel_lq_batch,
    speed_channel_nominal,
    state_deviation,
    window_gains_batch,
)

CACHE_SIZE = 64
# how the window extrapolates an external player (relinearise_prediction); "strategy", the default, by its
# feedback strategy like every player: opt in to the others until a dodging driver stays on the road
# (docs/environments/scenarios.md, the speed channel)
PREDICTIONS = ("strategy", "constant-velocity", "turn-rate")
# how much of the window's iLQGames step the law takes (relinearise_step): "full", the default, all of it;
# "backtrack" the largest of 1, 1/2, ..., 2^-BACKTRACK_HALVINGS (else 0) that keeps the window on the road
STEP_RULES = ("full", "backtrack")
BACKTRACK_HALVINGS = 5
NOMINAL_CHUNK = 16  # nominal windows per batched call (:meth:`FeedbackNash._nominal_alphas`)


class FeedbackNashError(RuntimeError):
    """A feedback Nash driver cannot act: names the seed and the step."""

    def __init__(self, seed: int | None, step: int, message: str) -> None:
        super().__init__(f"feedback Nash driver, seed {seed}, step {step}: {message}")
        self.seed = seed
        self.step = step


class FeedbackNash:
    """The feedback Nash strategies of one scenario's game around its nominal open-loop equilibrium.

    Args:
        game: the drivers' objectives (its initial states are replaced by ``nominal_initial_states``).
        relinearise_ratio: re-linearise a step when a pair is closer than this times its nominal
            distance (0: never; see the module docstring) ...
        relinearise_distance: ... and closer than this [m].
        relinearise_horizon: the re-linearised window [steps].
        relinearise_iterations: iLQGames iterations per re-linearised step (default 1, the single
            step; more roll the window's strategies out again and re-approximate along them).
        relinearise_predict: also re-linearise when the window's prediction of an external player brings it
            closer than the threshold (default True; module docstring, "External players").
        relinearise_tolerance: how far off its plan an external player's last control [rad/s, m/s²] (or,
            with the ``"constant-velocity"`` prediction, its heading [rad]) must be to be predicted (default 1e-3).
        relinearise_prediction: ``"strategy"`` (default: by its feedback strategy, as every player; the
            options above are then unused), ``"constant-velocity"`` (its heading to the road and its speed
            held) or ``"turn-rate"`` (its plan's controls plus its last control's deviation, held).
        relinearise_step: ``"full"`` (default: the window's iLQGames step taken whole) or ``"backtrack"`` (its
            feedforward scaled by the largest of 1, ½, …, 2⁻⁵, else 0, under which the window's cost does not rise
            and no car is off the road at more of its steps than without the step; module docstring, "Step size").
        nominal_initial_states: ``(N, 3)``, the starts the equilibrium is solved from.
        max_yaw_rate: the action bound [rad/s].
        road_edges: ``(y_min, y_max)``; a nominal start outside is an error (straight roads).
        road: a road description (:mod:`gtpslam_env.road`); a nominal start off it is an error.
        seed: named in errors only.
        method, solver_options: as in :func:`agents.nash.solve_equilibrium`.
        solution: the open-loop equilibrium from the nominal starts, if already solved (not
            solved again, and its convergence is the caller's to judge; an estimator's plans:
            :mod:`estimators.plan_deviation`).

    Attributes: ``solution`` (the nominal :class:`~gtpslam_env.solver.GameSolution`),
    ``gains`` (:class:`~gtpslam_env.solver.lq.FeedbackGains`), ``game`` (the nominal-start game).
    """

    def __init__(
        self,
        game: Game,
        nominal_initial_states: np.ndarray,
        *,
        max_yaw_rate: float,
        road_edges: tuple[float, float] | None = None,
        road: Any = None,
        seed: int | None = None,
        method: str = "ibr",
        relinearise_ratio: float = 0.85,
        relinearise_distance: float = 8.0,
        relinearise_horizon: int = 20,
        relinearise_iterations: int = 1,
        relinearise_predict: bool = True,
        relinearise_tolerance: float = 1e-3,
        relinearise_prediction: str = "strategy",
        relinearise_step: str = "full",
        solution: GameSolution | None = None,
        max_acceleration: float | None = None,
        speed_bounds: tuple[float, float] | None = None,
        **solver_options: Any,
    ) -> None:
        from agents.nash import solve_equilibrium

        if isinstance(relinearise_ratio, bool) or not isinstance(relinearise_ratio, (int, float)):
            raise ValueError(f"relinearise_ratio must be a number in [0, 1], got {relinearise_ratio!r}")
        if not 0.0 <= relinearise_ratio <= 1.0:
            raise ValueError(f"relinearise_ratio must be a number in [0, 1] (0: never), got {relinearise_ratio!r}")
        if isinstance(relinearise_distance, bool) or not isinstance(relinearise_distance, (int, float)):
            raise ValueError(f"relinearise_distance must be a number >= 0 [m], got {relinearise_distance!r}")
        if not 0.0 <= relinearise_distance < float("inf"):
            raise ValueError(f"relinearise_distance must be a finite number >= 0 [m], got {relinearise_distance!r}")
        if isinstance(relinearise_horizon, bool) or not isinstance(relinearise_horizon, int) or relinearise_horizon < 1:
            raise ValueError(f"relinearise_horizon must be an integer >= 1, got {relinearise_horizon!r}")
        self.relinearise_ratio = float(relinearise_ratio)
        self.relinearise_distance = float(relinearise_distance)
        self.relinearise_horizon = int(relinearise_horizon)
        if (
            isinstance(relinearise_iterations, bool)
            or not isinstance(relinearise_iterations, int)
            or relinearise_iterations < 1
        ):
            raise ValueError(f"relinearise_iterations must be an integer >= 1, got {relinearise_iterations!r}")
        self.relinearise_iterations = int(relinearise_iterations)
        if not isinstance(relinearise_predict, (bool, np.bool_)):
            raise ValueError(f"relinearise_predict must be True or False, got {relinearise_predict!r}")
        self.relinearise_predict = bool(relinearise_predict)
        if isinstance(relinearise_tolerance, bool) or not isinstance(relinearise_tolerance, (int, float)):
            raise ValueError(f"relinearise_tolerance must be a number >= 0, got {relinearise_tolerance!r}")
        if not 0.0 <= relinearise_tolerance < float("inf"):
            raise ValueError(f"relinearise_tolerance must be a finite number >= 0, got {relinearise_tolerance!r}")
        self.relinearise_tolerance = float(relinearise_tolerance)
        if relinearise_prediction not in PREDICTIONS:
            raise ValueError(f"relinearise_prediction must be one of {PREDICTIONS}, got {relinearise_prediction!r}")
        self.relinearise_prediction = str(relinearise_prediction)
        if relinearise_step not in STEP_RULES:
            raise ValueError(f"relinearise_step must be one of {STEP_RULES}, got {relinearise_step!r}")
        self.relinearise_step = str(relinearise_step)
        self.backtracked_steps = 0  # re-linearised windows whose step was cut below 1 (relinearise_step="backtrack")

        nominal = np.asarray(nominal_initial_states, dtype=float)
        self.seed = seed
        if nominal.shape != (game.n_players, 3) or not np.all(np.isfinite(nominal)):
            raise FeedbackNashError(seed, 0, f"nominal initial states must be finite {(game.n_players, 3)}")
        if road_edges is not None:
            lo, hi = road_edges
            off = np.flatnonzero((nominal[:, 1] < lo) | (nominal[:, 1] > hi))
            if off.size:
                raise FeedbackNashError(
                    seed, 0, f"nominal start of vehicle(s) {off.tolist()} is off the road (y outside [{lo}, {hi}])"
                )
        self.road = road  # the step-size rule's test of leaving the road (else road_edges, else the road limits)
        self.road_edges = None if road_edges is None else (float(road_edges[0]), float(road_edges[1]))
        if road is not None:
            off = np.flatnonzero(road.off_road(nominal))
            if off.size:
                raise FeedbackNashError(
                    seed, 0, f"nominal start of vehicle(s) {off.tolist()} is off the {road.kind} road"
                )
        self.game = replace(game, initial_states=nominal, initial_std=np.zeros_like(nominal))
        self.max_yaw_rate = float(max_yaw_rate)
        self.speed_channel = game.speed_channel
        self.max_acceleration = None if max_acceleration is None else float(max_acceleration)
        self.speed_bounds = None if speed_bounds is None else (float(speed_bounds[0]), float(speed_bounds[1]))
        if not self.speed_channel and (max_acceleration is not None or speed_bounds is not None):
            raise ValueError(
                "max_acceleration and speed_bounds belong to the speed channel (longitudinal='acceleration')"
            )
        given = solution is not None
        if solution is None:  # with the speed channel: agents.nash.speed_channel_equilibrium (method unused)
            solution = solve_equilibrium(self.game, method=method, **solver_options)
        self.solution: GameSolution = solution
        if not given and not self.solution.converged:
            raise FeedbackNashError(
                seed, 0, f"the open-loop equilibrium ({method}) did not converge from the nominal starts"
            )
        try:
            self.gains: FeedbackGains = feedback_nash_gains(
                lq_approximation(self.game, self.solution.states, self.solution.controls)
            )
        except SingularRiccatiError as exc:
            raise FeedbackNashError(seed, exc.step, str(exc)) from exc
        if self.gains.regularised:
            warnings.warn(
                f"feedback Nash gains, seed {seed}: the coupled system was ill-conditioned at steps "
                f"{list(self.gains.regularised)} and was regularised (mu = {list(self.gains.mu)} added to R)",
                RuntimeWarning,
                stacklevel=2,
            )
        if self.speed_channel:  # the LQ coordinates: 4-states (x, y, θ, v_{k−1}) and controls (ω_k, a_k)
            self._states, self._controls = speed_channel_nominal(
                self.solution.states, self.solution.controls, self.game.initial_speed, self.game.dt
            )
        else:
            self._states = self.solution.states
            self._controls = self.solution.controls
        self.state_dim = self._states.shape[-1]
        self._P = self.gains.P
        self.horizon = self.game.horizon
        n = self.game.n_players
        self._pairs = np.triu_indices(n, 1)
        xy = self._states[..., :2]
        self._nominal_distance = np.hypot(*(xy[self._pairs[0]] - xy[self._pairs[1]]).transpose(2, 0, 1))  # (pairs, K+1)
        # d < ratio·d̄ and d < distance, as one threshold per pair and step
        self._close_threshold = np.minimum(self.relinearise_ratio * self._nominal_distance, self.relinearise_distance)
        self._nominal_alpha: dict[tuple, np.ndarray] = {}
        self._last_call: tuple[int, bytes, bytes, np.ndarray] | None = None
        self.relinearised_steps = 0  # how many calls re-linearised (for diagnostics)
        self.predicted_steps = 0  # how many of them re-linearised around an external player's held deviation
        # compiled (or loaded from the disk cache) here, not at an episode's step
        if WORLD_CONTROLS_KERNEL is not None and not self.speed_channel:
            a, b = self._pairs
            WORLD_CONTROLS_KERNEL(
                np.ascontiguousarray(self._states[:, 0]),
                0,
                self._states,
                self._controls,
                self._P,
                np.ones(n, dtype=bool),
                self._close_threshold,
                a,
                b,
                self.relinearise_ratio > 0.0,
            )

    def controls(
        self, step: int, states: np.ndarray, active: np.ndarray | None = None, *, seed: int | None = None
    ) -> np.ndarray:
        """Every player's yaw rate ``(N,)`` at ``step`` given the true states ``(N, 3)``.

        ``active`` ``(N,)`` bool: vehicles still in the game (default all); the others'
        deviations are dropped. Past the horizon: zeros. ``seed``: the episode's seed, named
        in errors (default: the seed the strategies were solved for; they are shared by seeds).

        The speed channel: the states are ``(N, 4)`` with each vehicle's current speed (the speed over the
        step before, ``v_{k−1}``) last, and the controls ``(N, 2)`` are ``(ω_k, a_k)``, yaw rate and
        acceleration (:meth:`clip`).
        """
        seed = self.seed if seed is None else seed
        step = int(step)
        if step >= self.horizon:
            return self._zeros(1)[0]
        if step < 0:
            raise FeedbackNashError(seed, step, "negative step")
        states = np.asarray(states, dtype=float)
        if states.shape != (self.game.n_players, self.state_dim):
            expected = (self.game.n_players, self.state_dim)
            raise FeedbackNashError(seed, step, f"states have shape {states.shape}: expected {expected}")
        if not np.all(np.isfinite(states)):
            raise FeedbackNashError(seed, step, f"the states are not finite: {states.tolist()}")
        active = np.ones(self.game.n_players, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        key = (step, states.tobytes(), active.tobytes())
        if self._last_call is not None and self._last_call[:3] == key:
            return self._last_call[3].copy()
        u = self.batch_controls(np.array([step]), states[None], active[None], seeds=[seed])[0]
        self._last_call = (*key, u.copy())
        return u

    def _zeros(self, m: int) -> np.ndarray:
        """The controls past the horizon: ``(M, N)`` (``(M, N, 2)`` with the speed channel) zeros."""
        return np.zeros((m, self.game.n_players) + ((2,) if self.speed_channel else ()))

    def clip(self, u: np.ndarray, states: np.ndarray) -> np.ndarray:
        """The action bounds on controls ``(..., N)`` (yaw rates to ``±max_yaw_rate``) or, with the speed channel,
        ``(..., N, 2)``: the yaw rate so, the acceleration to ``±max_acceleration`` and then to what keeps the
        speed within ``speed_bounds`` from the current speeds ``states[..., 3]`` (when given)."""
        if not self.speed_channel:
            return np.minimum(np.maximum(u, -self.max_yaw_rate), self.max_yaw_rate)  # np.clip's numbers
        out = np.empty(u.shape)
        out[..., 0] = np.minimum(np.maximum(u[..., 0], -self.max_yaw_rate), self.max_yaw_rate)
        a = u[..., 1]
        if self.max_acceleration is not None:
            a = np.minimum(np.maximum(a, -self.max_acceleration), self.max_acceleration)
        if self.speed_bounds is not None:
            v, dt = states[..., 3], self.game.dt
            a = np.minimum(np.maximum(a, (self.speed_bounds[0] - v) / dt), (self.speed_bounds[1] - v) / dt)
        out[..., 1] = a
        return out

    def _compiled_law(self, kernel, states, steps, active):
        """The law and its re-linearisation test by a compiled kernel (:data:`WORLD_CONTROLS_KERNEL` for one
        world at an int ``steps``, :data:`WORLD_CONTROLS_BATCH_KERNEL` for worlds at ``steps`` ``(M,)``):
        ``(u, close)``."""
        a, b = self._pairs
        return kernel(
            states,
            steps,
            self._states,
            self._controls,
            self._P,
            active,
            self._close_threshold,
            a,
            b,
            self.relinearise_ratio > 0.0,
        )

    def batch_controls(
        self,
        steps: np.ndarray,
        states: np.ndarray,
        active: np.ndarray,
        *,
        seeds: list[int | None] | None = None,
        external: np.ndarray | None = None,
        applied: np.ndarray | None = None,
    ) -> np.ndarray:
        """Every player's yaw rate ``(M, N)`` in ``M`` worlds at once: steps ``(M,)``, true states
        ``(M, N, 3)`` (finite), ``active`` ``(M, N)`` bool. The law of :meth:`controls`, world by
        world (re-linearised worlds one at a time); past the horizon: zeros. ``seeds``: each
        world's seed, named in errors.

        ``external`` ``(N,)`` bool: the players whose actions the law does not choose (the Gymnasium env's
        ego), and ``applied`` ``(M, N)`` (``(M, N, 2)`` with the speed channel) the controls every player
        applied at the step before (``None``: not known, as at step 0): the re-linearised window predicts an
        external player by its held deviation (:meth:`held_deviations`, the module docstring)."""
        steps = np.asarray(steps, dtype=np.int64)
        past = steps >= self.horizon
        held = self.held_deviations(steps, applied, external)
        kernel = WORLD_CONTROLS_BATCH_KERNEL
        if self.speed_channel:  # the NumPy law (the compiled loops are the constant-speed law's)
            u = self.law_controls(steps, states, active, seeds=seeds, external=external, held=held)
            u = self.clip(u, states)
            if past.any():
                u[past] = 0.0
            return u
        if kernel is not None and states.dtype == np.float64 and active.dtype == np.bool_:
            # every world's law and re-linearisation test in one compiled pass (the single env's loop), then the
            # re-linearised worlds' corrections: the numbers of law_controls, world by world
            kk = np.minimum(steps, self.horizon - 1)
            u, close = self._compiled_law(kernel, states, kk, active)
            self._relinearise_worlds(u, close & ~past, kk, states, active, seeds, external, held, past)
        else:
            u = self.law_controls(steps, states, active, seeds=seeds, external=external, held=held)
        u = np.minimum(np.maximum(u, -self.max_yaw_rate), self.max_yaw_rate)  # np.clip's numbers
        if past.any():
            u[past] = 0.0
        return u

    def law_controls(
        self,
        steps: np.ndarray,
        states: np.ndarray,
        active: np.ndarray,
        relinearise: np.ndarray | None = None,
        *,
        seeds: list[int | None] | None = None,
        external: np.ndarray | None = None,
        held: np.ndarray | None = None,
    ) -> np.ndarray:
        """The law of :meth:`batch_controls` before its clip, ``(M, N)`` (steps past the horizon
        read as the last step's). ``relinearise`` ``(M,)`` bool: which worlds' steps are
        re-linearised; ``None``: the trigger's (:meth:`closer_than_planned`, and with ``external`` and
        ``held`` the predicted one of :meth:`predicted_closer`), the drivers' own. ``held``: the
        external players' held control deviations (:meth:`held_deviations`; ``None``: none)."""
        steps = np.asarray(steps, dtype=np.int64)
        kk = np.minimum(steps, self.horizon - 1)
        past = steps >= self.horizon
        deviation = state_deviation(states, self._states[:, kk].transpose(1, 0, 2))
        if not active.all():
            deviation[~active] = 0.0
        if self.speed_channel:
            ubar = self._controls[:, kk].transpose(1, 0, 2)  # (M, N, 2)
            u = ubar - (self._P[kk] @ deviation.reshape(steps.size, -1, 1))[..., 0].reshape(ubar.shape)
        else:
            u = self._controls[:, kk].T - (self._P[kk] @ deviation.reshape(steps.size, -1, 1))[..., 0]
        if relinearise is None:
            close = self._closer_than_planned(kk, states, active) & ~past
            self._relinearise_worlds(u, close, kk, states, active, seeds, external, held, past)
        else:
            self._relinearise_worlds(
                u, np.asarray(relinearise, dtype=bool), kk, states, active, seeds, external, held, past, trigger=False
            )
        return u

    def held_deviations(
        self, steps: np.ndarray, applied: np.ndarray | None, external: np.ndarray | None
    ) -> np.ndarray | None:
        """The external players' held control deviations ``(M, N)`` (``(M, N, 2)`` with the speed channel):
        ``applied[w, i] − ū_{k−1}^i`` for each external player ``i`` at step ``k = steps[w]`` (zero for the
        others, at step 0 and past the horizon), or ``None`` without ``external`` or ``applied``. The window
        predicts player ``i`` by ``u_{k+j}^i = ū_{k+j}^i + held`` (constant-turn-rate extrapolation around its
        plan; the module docstring). ``None`` too with the ``"strategy"`` prediction (nothing is predicted)."""
        if external is None or applied is None or self.relinearise_prediction == "strategy":
            return None
        steps = np.asarray(steps, dtype=np.int64)
        external = np.asarray(external, dtype=bool)
        if external.shape != (self.game.n_players,):
            raise ValueError(f"external must be a bool array of shape ({self.game.n_players},), got {external.shape}")
        shape = (steps.size, self.game.n_players) + ((2,) if self.speed_channel else ())
        applied = np.asarray(applied, dtype=float)
        if applied.shape != shape:
            raise ValueError(f"applied controls have shape {applied.shape}: expected {shape}")
        held = np.zeros(shape)
        before = steps - 1
        known = (before >= 0) & (before < self.horizon)
        if known.any() and external.any():
            w = np.flatnonzero(known)
            ext = np.flatnonzero(external)
            nominal = self._controls[ext][:, before[w]]  # (E, W[, 2])
            held[w[:, None], ext] = applied[w[:, None], ext] - np.swapaxes(nominal, 0, 1)
            held[~np.isfinite(held)] = 0.0  # a vehicle that has left (its control unknown): no prediction
        return held

    def _predicting(self, held: np.ndarray, external: np.ndarray, active: np.ndarray) -> np.ndarray:
        """``(M,)``: worlds where a driving external player's held deviation exceeds ``relinearise_tolerance``."""
        size = np.abs(held) if held.ndim == 2 else np.abs(held).max(axis=-1)
        return ((size > self.relinearise_tolerance) & active & external[None]).any(axis=1)

    def _relinearise_worlds(
        self,
        u: np.ndarray,
        close: np.ndarray,
        steps: np.ndarray,
        states: np.ndarray,
        active: np.ndarray,
        seeds: list[int | None] | None,
        external: np.ndarray | None,
        held: np.ndarray | None,
        past: np.ndarray,
        *,
        trigger: bool = True,
    ) -> None:
        """Re-linearise the worlds marked ``close``, and (``trigger``) those whose held-deviation rollout brings an
        external player closer than planned (:meth:`predicted_closer`); a world with an external deviation above
        the tolerance is re-linearised around it (the external players fixed at their prediction)."""
        if held is not None:
            external = np.asarray(external, dtype=bool)
            predicting = self._predicting(held, external, active)
            if self.relinearise_prediction == "constant-velocity":  # a heading off the plan counts too
                kk = np.minimum(steps, self.horizon - 1)
                heading = np.abs(state_deviation(states, self._states[:, kk].transpose(1, 0, 2))[..., 2])
                predicting |= ((heading > self.relinearise_tolerance) & active & external[None]).any(axis=1)
                held = np.zeros_like(held)
            predicting &= ~past
            if predicting.any():
                pw = np.flatnonzero(predicting)
                fire = close[pw].copy()
                if trigger and self.relinearise_predict and self.relinearise_ratio > 0.0 and not fire.all():
                    rest = pw[~fire]
                    fire[~fire] = self._predicted_closer(steps[rest], states[rest], active[rest], external, held[rest])
                if fire.any():
                    self._relinearise(u, pw[fire], steps, states, active, seeds, external, held)
                close = close & ~predicting
        worlds = np.flatnonzero(close)
        if worlds.size:
            self._relinearise(u, worlds, steps, states, active, seeds)

    def predicted_closer(
        self, steps: np.ndarray, states: np.ndarray, active: np.ndarray, external: np.ndarray, held: np.ndarray
    ) -> np.ndarray:
        """``(M,)`` bool: whether the held-deviation rollout of the window from step ``steps[w]`` and states
        ``(M, N, 3)`` (``(M, N, 4)``) brings a driving pair with an external player closer than the trigger's
        threshold (:meth:`closer_than_planned`'s) at some step of the window. ``held``: :meth:`held_deviations`."""
        steps = np.minimum(np.asarray(steps, dtype=np.int64), self.horizon - 1)
        return self._predicted_closer(
            steps, np.asarray(states, dtype=float), np.asarray(active, dtype=bool), external, held
        )

    def _predicted_closer(self, steps, states, active, external, held) -> np.ndarray:
        external = np.asarray(external, dtype=bool)
        out = np.zeros(steps.size, dtype=bool)
        a, b = self._pairs
        for rows, idx in self._window_groups(steps, active):
            ext = external[idx]
            if not ext.any():
                continue
            pos = np.full(self.game.n_players, -1)
            pos[idx] = np.arange(idx.size)
            pairs = np.flatnonzero((pos[a] >= 0) & (pos[b] >= 0) & (external[a] | external[b]))
            x = self._window_rollout(steps[rows], states[rows][:, idx], idx, ext, held[rows][:, idx])[0]
            gap = x[:, pos[a[pairs]], :, :2] - x[:, pos[b[pairs]], :, :2]  # (M', P', T+1, 2)
            t = steps[rows][:, None] + np.arange(x.shape[2])
            threshold = self._close_threshold[pairs][:, t].transpose(1, 0, 2)  # (M', P', T+1)
            out[rows] = (np.hypot(gap[..., 0], gap[..., 1]) < threshold).any(axis=(1, 2))
        return out

    def _window_groups(self, steps: np.ndarray, active: np.ndarray):
        """The worlds ``(rows, idx)`` with the same window length and driving vehicles ``idx``."""
        groups: dict[tuple, list[int]] = {}
        for w in range(steps.size):
            end = min(int(steps[w]) + self.relinearise_horizon, self.horizon)
            groups.setdefault((end - int(steps[w]), active[w].tobytes()), []).append(w)
        for group in groups.values():
            rows = np.asarray(group)
            yield rows, np.flatnonzero(active[rows[0]])

    def closer_than_planned(self, steps: np.ndarray, states: np.ndarray, active: np.ndarray) -> np.ndarray:
        """``(M,)`` bool: whether the drivers re-linearise step ``steps[w]`` at the states ``(M, N, 3)``
        (some driving pair closer than ``relinearise_ratio`` × its nominal distance and than
        ``relinearise_distance``; module docstring), ``active`` ``(M, N)`` the driving vehicles."""
        steps = np.minimum(np.asarray(steps, dtype=np.int64), self.horizon - 1)
        return self._closer_than_planned(steps, np.asarray(states, dtype=float), np.asarray(active, dtype=bool))

    def _closer_than_planned(self, steps: np.ndarray, states: np.ndarray, active: np.ndarray) -> np.ndarray:
        """``(M,)``: whether some driving pair is closer than planned (see the module docstring)."""
        if self.relinearise_ratio <= 0.0:
            return np.zeros(steps.shape, dtype=bool)
        a, b = self._pairs
        closer = self._trigger_gaps(steps, states) < 0.0
        if not active.all():
            closer &= active[:, a] & active[:, b]
        return closer.any(axis=1)

    def _trigger_gaps(self, steps: np.ndarray, states: np.ndarray) -> np.ndarray:
        """``(M, P)``: each pair's distance minus its trigger threshold at its step (below 0: closer than planned)."""
        a, b = self._pairs
        gap = states[:, a, :2] - states[:, b, :2]
        return np.hypot(gap[..., 0], gap[..., 1]) - self._close_threshold[:, steps].T

    def trigger_gaps(self, steps: np.ndarray, states: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """How far each pair is from the re-linearisation trigger: ``(M, P)`` its distance minus
        ``min(relinearise_ratio × nominal distance, relinearise_distance)`` at step ``steps[w]`` and
        states ``(M, N, 3)`` (the trigger of :meth:`closer_than_planned` fires where a driving pair's
        gap is below 0; ``+inf`` when it never fires), and the pairs ``(a, b)`` (each ``(P,)``)."""
        steps = np.minimum(np.asarray(steps, dtype=np.int64), self.horizon - 1)
        states = np.asarray(states, dtype=float)
        if self.relinearise_ratio <= 0.0:
            return np.full((steps.size, self._pairs[0].size), np.inf), self._pairs
        return self._trigger_gaps(steps, states), self._pairs

    def _relinearise(
        self,
        u: np.ndarray,
        worlds: np.ndarray,
        steps: np.ndarray,
        states: np.ndarray,
        active: np.ndarray,
        seeds: list[int | None] | None,
        external: np.ndarray | None = None,
        held: np.ndarray | None = None,
    ) -> None:
        """``u[w] -= α_k(x) − ᾱ_k`` for each world ``w`` of ``worlds`` (see the module docstring); the
        worlds with the same window length and the same driving vehicles in one batched step. With
        ``external`` and ``held``: the window's external players are fixed at their held-deviation
        prediction (a moving obstacle, no strategy of theirs), ``ᾱ_k`` the same window from the nominal."""
        groups: dict[tuple, list[int]] = {}
        for w in worlds.tolist():
            end = min(int(steps[w]) + self.relinearise_horizon, self.horizon)
            groups.setdefault((end - int(steps[w]), active[w].tobytes()), []).append(w)
        for group in groups.values():
            rows = np.asarray(group)
            idx = np.flatnonzero(active[rows[0]])
            ks = steps[rows]
            ext = None if external is None or held is None else np.asarray(external, dtype=bool)[idx]
            if ext is not None and not ext.any():
                ext = None
            try:
                fresh = self._window_alphas(
                    ks, states[rows][:, idx], idx, ext, None if ext is None else held[rows][:, idx]
                )
                nominal = self._nominal_alphas(ks, idx, ext)
            except SingularRiccatiError as exc:
                w = int(rows[exc.world]) if exc.world < rows.size else int(rows[0])
                seed = self.seed if seeds is None else seeds[w]
                raise FeedbackNashError(seed, int(steps[w]) + exc.step, f"re-linearised step: {exc}") from exc
            correction = fresh - nominal
            finite = np.isfinite(correction).reshape(rows.size, -1).all(axis=1)
            if not finite.all():
                w = int(rows[np.flatnonzero(~finite)[0]])
                seed = self.seed if seeds is None else seeds[w]
                raise FeedbackNashError(seed, int(steps[w]), "the re-linearised step gave a non-finite correction")
            u[rows[:, None], idx] -= correction  # the worlds of a group are distinct: one subtraction each
            self.relinearised_steps += len(group)
            if ext is not None:
                self.predicted_steps += len(group)

    def _nominal_alphas(self, steps: np.ndarray, idx: np.ndarray, external: np.ndarray | None = None) -> np.ndarray:
        """:meth:`_window_alphas` from the nominal states (cached per step, set of driving vehicles and of external
        players among them, ``external`` ``(I,)`` bool or ``None``).

        At the first miss of a set of driving vehicles, every step's nominal window is solved (batched calls of
        up to ``NOMINAL_CHUNK`` windows of one length: the windows' fixed cost is paid a few times, not once per
        step, and the LQ terms of many players stay small)."""
        players = tuple(idx.tolist())
        fixed = () if external is None else tuple(idx[external].tolist())
        if any((int(k), players, fixed) not in self._nominal_alpha for k in steps.tolist()):
            ks = np.arange(self.horizon, dtype=np.int64)
            length = np.minimum(ks + self.relinearise_horizon, self.horizon) - ks
            for n_steps in np.unique(length).tolist():
                same = ks[length == n_steps]
                for start in range(0, same.size, NOMINAL_CHUNK):
                    group = same[start : start + NOMINAL_CHUNK]
                    held = None
                    if external is not None:
                        held = np.zeros((group.size, idx.size) + ((2,) if self.speed_channel else ()))
                    alphas = self._window_alphas(group, None, idx, external, held, hold_plan=True)  # on the plan
                    for k, alpha in zip(group.tolist(), alphas, strict=True):
                        self._nominal_alpha[(k, players, fixed)] = alpha
        return np.stack([self._nominal_alpha[(int(k), players, fixed)] for k in steps.tolist()])

    def _window_rollout(
        self,
        steps: np.ndarray,
        states: np.ndarray | None,
        idx: np.ndarray,
        external: np.ndarray | None = None,
        held: np.ndarray | None = None,
        hold_plan: bool | None = None,
    ) -> tuple[np.ndarray, ...]:
        """The windows from ``steps`` ``(M,)`` (all of one length) of the players ``idx`` ``(I,)`` rolled out from
        their states ``(M, I, d)`` (``None``: the nominal) by their feedback strategies, except the external players
        (``external`` ``(I,)`` bool) at ``ū + held`` (``held`` ``(M, I[, 2])``), under the action bounds:
        ``(x (M, I, T+1, d), u (M, I, T[, 2]), nominal states, nominal controls, gains (M, T, ·, dI), t (M, T+1))``.
        ``hold_plan``: the external players at ``ū + held`` (True) or at constant velocity (False: the road's yaw
        rate, zero acceleration); ``None``: as ``relinearise_prediction`` says."""
        if hold_plan is None:
            hold_plan = self.relinearise_prediction == "turn-rate"
        m = steps.size
        end = np.minimum(steps + self.relinearise_horizon, self.horizon)
        length = int(end[0] - steps[0])
        t = steps[:, None] + np.arange(length + 1)  # (M, T+1)
        d = self.state_dim
        cols = (d * idx[:, None] + np.arange(d)).reshape(-1)
        g = self.game
        if self.speed_channel:
            ctrl = (2 * idx[:, None] + np.arange(2)).reshape(-1)
            P = self._P[t[:, :-1]][:, :, ctrl][..., cols]  # (M, T, 2I, 4I)
            ubar = self._controls[idx][:, t[:, :-1]].transpose(1, 0, 2, 3)  # (M, I, T, 2)
        else:
            every = idx.size == g.n_players  # every player drives: no sub-game to cut out
            P = self._P[t[:, :-1]] if every else self._P[t[:, :-1]][:, :, idx][..., cols]  # (M, T, I, 3I)
            ubar = self._controls[idx][:, t[:, :-1]].transpose(1, 0, 2)  # (M, I, T)
        nominal = self._states[idx][:, t].transpose(1, 0, 2, 3)  # (M, I, T+1, d)
        x = np.empty_like(nominal)
        u = np.empty(ubar.shape)
        x[:, :, 0] = nominal[:, :, 0] if states is None else states
        ext = external if external is not None and external.any() else None
        speed = np.asarray(g.speed, dtype=float)[idx]
        if ext is not None and hold_plan is False:  # constant velocity: its heading to the road and its speed held
            cv = np.zeros(ubar.shape)
            if g.curved:
                (cv[..., 0] if self.speed_channel else cv)[:] = g.control_ref[idx][:, t[:, :-1]].transpose(1, 0, 2)
            held = cv - ubar  # per step
        elif ext is not None:
            held = np.repeat(held[:, :, None], length, axis=2)  # (M, I, T[, 2]): the last deviation, held
        if self.speed_channel:
            for k in range(length):
                dev = state_deviation(x[:, :, k], nominal[:, :, k]).reshape(m, -1, 1)
                law = ubar[:, :, k] - (P[:, k] @ dev)[..., 0].reshape(m, idx.size, 2)
                if ext is not None:
                    law[:, ext] = ubar[:, ext, k] + held[:, ext, k]
                u[:, :, k] = self.clip(law, x[:, :, k])
                x[:, :, k + 1] = dynamics.step_with_speed(x[:, :, k], u[:, :, k, 0], u[:, :, k, 1], g.dt)
        elif WINDOW_ROLLOUT_KERNEL is not None:  # the rollout compiled (the law's and motion's loops)
            fixed = ext if ext is not None else np.zeros(idx.size, dtype=bool)
            fixed_controls = np.ascontiguousarray(ubar + held) if ext is not None else ubar  # read for ext only
            WINDOW_ROLLOUT_KERNEL(
                x,
                u,
                nominal,
                ubar,
                np.ascontiguousarray(P),
                speed,
                float(g.dt),
                self.max_yaw_rate,
                fixed,
                fixed_controls,
            )
        else:
            for k in range(length):
                dev = state_deviation(x[:, :, k], nominal[:, :, k]).reshape(m, -1, 1)
                law = ubar[:, :, k] - (P[:, k] @ dev)[..., 0]
                if ext is not None:
                    law[:, ext] = ubar[:, ext, k] + held[:, ext, k]
                u[:, :, k] = np.clip(law, -self.max_yaw_rate, self.max_yaw_rate)
                x[:, :, k + 1] = dynamics.step(x[:, :, k], u[:, :, k], speed, g.dt)
        return x, u, nominal, ubar, P, t

    def _window_alphas(
        self,
        steps: np.ndarray,
        states: np.ndarray | None,
        idx: np.ndarray,
        external: np.ndarray | None = None,
        held: np.ndarray | None = None,
        hold_plan: bool | None = None,
    ) -> np.ndarray:
        """The first affine terms ``(M, I)`` of one iLQGames step over the windows from ``steps`` ``(M,)``
        (all of one length) of the players ``idx`` ``(I,)``, from their states ``(M, I, 3)`` (``None``: the nominal).
        ``external`` ``(I,)`` bool and ``held``: players fixed at their held-deviation prediction
        (:meth:`_window_rollout`): their states are exogenous to the window's LQ game (cut out of it, their
        interaction terms kept in the others' objectives) and their terms are zero."""
        if self.speed_channel:
            return self._speed_window_alphas(steps, states, idx, external, held, hold_plan)
        m = steps.size
        x, u, nominal, _, _, t = self._window_rollout(steps, states, idx, external, held, hold_plan)
        end = t[:, -1]
        cols = (3 * idx[:, None] + np.arange(3)).reshape(-1)
        every = idx.size == self.game.n_players
        g = self.game
        speed = np.asarray(g.speed, dtype=float)[idx]
        lane = g.lane_targets[idx][:, t].transpose(1, 0, 2)  # (M, I, T+1)
        sigmas = [
            np.broadcast_to(np.asarray(s, dtype=float)[idx], (m, idx.size))
            for s in (g.sigma_lane, g.sigma_heading, g.sigma_control)
        ]
        if every:
            z_end = self.gains.Z[:, end].transpose(1, 0, 2, 3)  # (M, I, 3I, 3I)
        else:
            z_end = self.gains.Z[idx][:, end].transpose(1, 0, 2, 3)[..., cols, :][..., cols]
        road = None
        if g.road:
            road = game_terms.road_tuple(
                g, g.road_low[idx][:, t].transpose(1, 0, 2), g.road_high[idx][:, t].transpose(1, 0, 2)
            )
        frames = {}
        if g.curved:
            frames = {
                "frames": g.road_frames[idx][:, t].transpose(1, 0, 2, 3),  # (M, I, T+1, 3)
                "control_ref": g.control_ref[idx][:, t[:, :-1]].transpose(1, 0, 2),  # (M, I, T)
            }
        keep = np.ones(idx.size, dtype=bool) if external is None or not external.any() else ~external
        backtrack = self.relinearise_step == "backtrack"
        total = np.zeros((m, idx.size))
        for iteration in range(self.relinearise_iterations):
            dev_end = state_deviation(x[:, :, -1], nominal[:, :, -1]).reshape(m, 1, -1, 1)
            terminal = (z_end, (z_end @ dev_end)[..., 0])
            last = iteration + 1 == self.relinearise_iterations
            # the last iterate needs only its first stage (the step-size rule rolls every stage out)
            every_stage = backtrack or not last
            terms = (x, u, lane, *sigmas, speed, g.dt, g.sigma_interaction if g.interactions else None)
            options = {"road": road, "proximity": stage_proximity(g), **frames}
            if keep.all():  # the LQ approximation and its affine Riccati step in one pass (compiled)
                window = window_gains_batch(*terms, terminal=terminal, every_stage=every_stage, **options)
            else:
                lq, terminal = _exogenous(lq_approximation_batch(*terms, **options), terminal, keep, 3)
                window = feedback_nash_gains_batch(
                    lq, affine=True, terminal=terminal, exact_condition=False, every_stage=every_stage
                )
            alpha = window.alpha
            if backtrack:
                alpha = self._step_sizes(x, u, window, keep, idx, t, states is not None)[:, None, None] * alpha
            total[:, keep] += alpha[:, 0]
            if last:
                break
            # the next iLQGames iterate: the window's strategies rolled out from the same first state (the
            # external players' controls, and so their states, stay as predicted)
            x, u = self._stepped_rollout(x, u, window.P, alpha, keep, idx)
        return total

    def _speed_window_alphas(
        self,
        steps: np.ndarray,
        states: np.ndarray | None,
        idx: np.ndarray,
        external: np.ndarray | None = None,
        held: np.ndarray | None = None,
        hold_plan: bool | None = None,
    ) -> np.ndarray:
        """:meth:`_window_alphas` of the speed channel: the first affine terms ``(M, I, 2)`` of one iLQGames step
        (:attr:`relinearise_iterations` of them, summed) of the windows' 4-state game, whose strategies are rolled
        out by :func:`gtpslam_env.dynamics.step_with_speed` under the bounds of :meth:`clip`."""
        m = steps.size
        x, u, nominal, _, _, t = self._window_rollout(steps, states, idx, external, held, hold_plan)
        end = t[:, -1]
        cols = (4 * idx[:, None] + np.arange(4)).reshape(-1)
        g = self.game

        def pick(a, steps_axis):
            return np.asarray(a, dtype=float)[idx][:, steps_axis].transpose(1, 0, *range(2, np.ndim(a) + 1))

        sigmas = {
            name: np.broadcast_to(np.asarray(getattr(g, name), dtype=float)[idx], (m, idx.size))
            for name in ("sigma_lane", "sigma_heading", "sigma_control")
        }
        terms = {
            "lane_targets": pick(g.lane_targets, t),
            **sigmas,
            "preferred_speed": np.broadcast_to(g.speed[idx], (m, idx.size)),
            "sigma_speed": float(g.sigma_speed),
            "sigma_accel": float(g.sigma_accel),
            "dt": float(g.dt),
            "sigma_interaction": g.sigma_interaction if g.interactions else None,
            "road": game_terms.road_tuple(g, pick(g.road_low, t), pick(g.road_high, t)) if g.road else None,
            "proximity": stage_proximity(g),
            "frames": pick(g.road_frames, t) if g.curved else None,
            "control_ref": pick(g.control_ref, t[:, :-1]) if g.curved else None,
        }
        z_end = self.gains.Z[idx][:, end].transpose(1, 0, 2, 3)[..., cols, :][..., cols]  # (M, I, 4I, 4I)
        keep = np.ones(idx.size, dtype=bool) if external is None or not external.any() else ~external
        n_keep = int(keep.sum())
        backtrack = self.relinearise_step == "backtrack"
        total = np.zeros((m, idx.size, 2))
        for iteration in range(self.relinearise_iterations):
            dev_end = state_deviation(x[:, :, -1], nominal[:, :, -1]).reshape(m, 1, -1, 1)
            terminal = (z_end, (z_end @ dev_end)[..., 0])
            lq = speed_channel_lq_batch(x, u, **terms)
            if not keep.all():
                lq, terminal = _exogenous(lq, terminal, keep, 4)
            last = iteration + 1 == self.relinearise_iterations
            window = feedback_nash_gains_batch(
                lq, affine=True, terminal=terminal, exact_condition=False, every_stage=backtrack or not last
            )
            alpha = window.alpha
            if backtrack:
                alpha = self._step_sizes(x, u, window, keep, idx, t, states is not None)[:, None, None] * alpha
            total[:, keep] += alpha[:, 0].reshape(m, n_keep, 2)
            if last:
                break
            # the next iterate: the window's strategies from the same first state (external players as predicted)
            x, u = self._stepped_rollout(x, u, window.P, alpha, keep, idx)
        return total

    def _stepped_rollout(
        self, x: np.ndarray, u: np.ndarray, P: np.ndarray, alpha: np.ndarray, keep: np.ndarray, idx: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The windows' strategies after an iLQGames step, ``u_k = û_k − P_k (x_k − x̂_k) − α_k`` for the players
        ``keep`` ``(I,)`` bool (the others' controls, and so their states, as in ``(x, u)``), rolled out from the
        same first state under the action bounds: ``(x, u)`` like ``x`` ``(M, I, T+1, d)``, ``u``. ``P``, ``alpha``:
        the window's gains and affine terms (every stage)."""
        m, length = x.shape[0], x.shape[2] - 1
        g = self.game
        x_next, u_next = x.copy(), u.copy()
        if self.speed_channel:
            n_keep = int(keep.sum())
            for k in range(length):
                dev = state_deviation(x_next[:, keep, k], x[:, keep, k]).reshape(m, -1, 1)
                step_u = (P[:, k] @ dev)[..., 0] + alpha[:, k]
                law = u_next[:, :, k].copy()
                law[:, keep] = u[:, keep, k] - step_u.reshape(m, n_keep, 2)
                u_next[:, :, k] = self.clip(law, x_next[:, :, k])
                x_next[:, :, k + 1] = dynamics.step_with_speed(
                    x_next[:, :, k], u_next[:, :, k, 0], u_next[:, :, k, 1], g.dt
                )
            return x_next, u_next
        speed = np.asarray(g.speed, dtype=float)[idx]
        for k in range(length):
            dev = state_deviation(x_next[:, keep, k], x[:, keep, k]).reshape(m, -1, 1)
            step_u = u[:, keep, k] - (P[:, k] @ dev)[..., 0] - alpha[:, k]
            u_next[:, keep, k] = np.clip(step_u, -self.max_yaw_rate, self.max_yaw_rate)
            x_next[:, :, k + 1] = dynamics.step(x_next[:, :, k], u_next[:, :, k], speed, g.dt)
        return x_next, u_next

    def window_costs(self, x: np.ndarray, u: np.ndarray, idx: np.ndarray, t: np.ndarray) -> np.ndarray:
        """The game's nonlinear costs of windows: states ``x`` ``(M, I, T+1, d)``
        and controls ``u`` ``(M, I, T[, 2])`` of the players ``idx`` ``(I,)`` (all driving) over the steps ``t``
        ``(M, T+1)``: each player's summed stage costs ``(M, I)`` (:func:`gtpslam_env.game.stage_costs_at` of
        ``x_{k+1}`` with ``u_k``, plus the speed channel's speed and acceleration terms). The terminal value is left
        out: the step-size rule compares windows of equal length from the same state."""
        g = self.game

        def pick(a, steps):  # (I, K…) per player -> (M, T, I) at the steps (M, T)
            return np.moveaxis(np.asarray(a, dtype=float)[idx][:, steps], 0, 2)

        after = t[:, 1:]
        states = x[:, :, 1:].transpose(0, 2, 1, 3)  # (M, T, I, d)
        yaw = (u[..., 0] if self.speed_channel else u).transpose(0, 2, 1)  # (M, T, I)
        road = None
        if g.road:
            road = game_terms.road_tuple(g, pick(g.road_low, after), pick(g.road_high, after))
        frames = {}
        if g.curved:
            frames = {"frames": pick(g.road_frames, after), "control_ref": pick(g.control_ref, t[:, :-1])}
        cost = game_terms.stage_costs_at(
            states[..., :3],
            yaw,
            pick(g.lane_targets, after),
            np.asarray(g.sigma_lane, dtype=float)[idx],
            np.asarray(g.sigma_heading, dtype=float)[idx],
            np.asarray(g.sigma_control, dtype=float)[idx],
            g.sigma_interaction if g.interactions else None,
            road=road,
            proximity=stage_proximity(g),
            **frames,
        ).sum(axis=1)
        if self.speed_channel:
            v = x[:, :, 1:, 3]  # the speeds over the window's steps, v_k = x_{k+1}[3]
            speed = game_terms.speed_residual(v, np.asarray(g.speed, dtype=float)[idx][None, :, None], g.sigma_speed)
            accel = game_terms.acceleration_residual(v, x[:, :, 0, 3], g.dt, g.sigma_accel)
            cost = cost + (speed[..., 0] ** 2).sum(axis=-1) + (accel[..., 0] ** 2).sum(axis=-1)
        return cost

    def off_road_steps(self, x: np.ndarray) -> np.ndarray:
        """How many of the states ``x`` ``(M, I, T+1, d)`` (per world and player, ``(M, I)``) are off the road: the
        world's test (:attr:`road`'s ``off_road``; else a centre outside :attr:`road_edges`; else zeros)."""
        if self.road is not None:
            return np.count_nonzero(self.road.off_road(x[..., :3]), axis=-1)
        if self.road_edges is not None:
            y = x[..., 1]
            return np.count_nonzero((y < self.road_edges[0]) | (y > self.road_edges[1]), axis=-1)
        return np.zeros(x.shape[:2], dtype=np.int64)

    def _step_sizes(
        self,
        x: np.ndarray,
        u: np.ndarray,
        window: FeedbackGains,
        keep: np.ndarray,
        idx: np.ndarray,
        t: np.ndarray,
        count: bool,
    ) -> np.ndarray:
        """``relinearise_step="backtrack"``: each window's step size ``ε`` ``(M,)``, the largest of 1, ½, …,
        2^-BACKTRACK_HALVINGS under which the kept players' summed window cost (:meth:`window_costs`) does not
        rise above that of the window's own rollout (``ε = 0``) and no kept car is off the road
        (:meth:`off_road_steps`) at more of the window's steps than in it; 0 if none is. ``count``: add the
        windows cut below 1 to :attr:`backtracked_steps`."""
        base_cost = self.window_costs(x, u, idx, t)
        base_total = base_cost[:, keep].sum(axis=1)
        base_off = self.off_road_steps(x)[:, keep]
        eps = np.zeros(x.shape[0])
        pending = np.arange(x.shape[0])
        for halving in range(BACKTRACK_HALVINGS + 1):
            e = 0.5**halving
            xs, us = self._stepped_rollout(
                x[pending], u[pending], window.P[pending], e * window.alpha[pending], keep, idx
            )
            cost = self.window_costs(xs, us, idx, t[pending])
            ok = (cost[:, keep].sum(axis=1) <= base_total[pending] * (1.0 + 1e-12)) & np.all(
                self.off_road_steps(xs)[:, keep] <= base_off[pending], axis=1
            )
            eps[pending[ok]] = e
            pending = pending[~ok]
            if pending.size == 0:
                break
        if count:
            self.backtracked_steps += int(np.count_nonzero(eps < 1.0))
        return eps

    def world_controls(
        self,
        step: int,
        states: np.ndarray,
        active: np.ndarray,
        seed: int | None = None,
        *,
        external: np.ndarray | None = None,
        applied: np.ndarray | None = None,
    ) -> np.ndarray:
        """:meth:`batch_controls` of one world, ``(N,)``: the same numbers with the single world's array
        calls only (the Gymnasium env's hot path; compiled, :data:`WORLD_CONTROLS_KERNEL`, with the
        ``fast`` extra). ``step`` an int, ``states`` ``(N, 3)`` finite float, ``active`` ``(N,)`` bool;
        ``external``, ``applied`` ``(N,)`` (``(N, 2)``) as :meth:`batch_controls`'s."""
        if step >= self.horizon:
            return self._zeros(1)[0]
        applied_batch = None if applied is None else np.asarray(applied, dtype=float)[None]
        if self.speed_channel:
            return self.batch_controls(
                np.array([step]), states[None], active[None], seeds=[seed], external=external, applied=applied_batch
            )[0]
        # the env's hot path: nothing to hold unless the controls were passed (drivers that predict the ego)
        held = None if applied_batch is None else self.held_deviations(np.array([step]), applied_batch, external)
        kernel = WORLD_CONTROLS_KERNEL
        if kernel is not None:
            u, close = self._compiled_law(kernel, states, step, active)
            if close or held is not None:
                one = np.zeros(1, dtype=np.int64)
                self._relinearise_worlds(
                    u[None], np.array([close]), one + step, states[None], active[None], [seed], external, held, one > 0
                )
            return np.minimum(np.maximum(u, -self.max_yaw_rate), self.max_yaw_rate)
        # np.count_nonzero and np.minimum/maximum: the answers of .all()/.any() and np.clip, less overhead
        all_active = np.count_nonzero(active) == active.size
        deviation = state_deviation(states, self._states[:, step])
        if not all_active:
            deviation[~active] = 0.0
        u = self._controls[:, step] - (self._P[step] @ deviation.reshape(-1, 1))[:, 0]
        close = False
        if self.relinearise_ratio > 0.0:
            a, b = self._pairs
            gap = states[a, :2] - states[b, :2]
            closer = np.hypot(gap[:, 0], gap[:, 1]) < self._close_threshold[:, step]
            if not all_active:
                closer &= active[a] & active[b]
            close = bool(np.count_nonzero(closer))
        if close or held is not None:
            one = np.zeros(1, dtype=np.int64)
            self._relinearise_worlds(
                u[None], np.array([close]), one + step, states[None], active[None], [seed], external, held, one > 0
            )
        return np.minimum(np.maximum(u, -self.max_yaw_rate), self.max_yaw_rate)

    def control(
        self, player: int, step: int, states: np.ndarray, active: np.ndarray | None = None, *, seed: int | None = None
    ) -> float | np.ndarray:
        """Player ``player``'s yaw rate at ``step`` (see :meth:`controls`; the speed channel: its ``(ω, a)``
        ``(2,)``)."""
        step = int(step)
        if step >= self.horizon:
            return self._zeros(1)[0, player] if self.speed_channel else 0.0
        u = self.controls(step, states, active, seed=seed)[player]
        return u.copy() if self.speed_channel else float(u)


def _exogenous(lq: Any, terminal: tuple[np.ndarray, np.ndarray], keep: np.ndarray, dim: int) -> tuple[Any, tuple]:
    """The LQ games ``lq`` (a leading world axis) and terminal costs ``(Z, ζ)`` of the players ``keep`` ``(I,)``
    bool alone, the others' states exogenous: their deviations are zero by construction (they follow the
    trajectory the game was approximated along), so their state entries, controls and objectives are cut out and
    the interaction terms with them stay in the kept players' Hessians and gradients. ``dim``: states per player."""
    players = np.flatnonzero(keep)
    cols = (dim * players[:, None] + np.arange(dim)).reshape(-1)
    if lq.control_players is None:
        ctrl, owners = players, None
    else:
        ctrl = np.flatnonzero(keep[lq.control_players])
        owners = np.searchsorted(players, lq.control_players[ctrl])
    sub = LQGame(
        A=lq.A[:, :, cols[:, None], cols],
        B=lq.B[:, :, cols[:, None], ctrl],
        Q=lq.Q[:, players][..., cols[:, None], cols],
        R=lq.R[:, ctrl],
        states=lq.states[:, players],
        controls=lq.controls[:, players],
        q=None if lq.q is None else lq.q[:, players][..., cols],
        r=None if lq.r is None else lq.r[:, ctrl],
        control_players=owners,
    )
    z, zeta = terminal
    return sub, (z[:, players][..., cols[:, None], cols], zeta[:, players][..., cols])


def world_controls_loop(
    states: np.ndarray,
    step: int,
    nominal_states: np.ndarray,
    nominal_controls: np.ndarray,
    gains: np.ndarray,
    active: np.ndarray,
    close_threshold: np.ndarray,
    first: np.ndarray,
    second: np.ndarray,
    check_close: bool,
) -> tuple[np.ndarray, bool]:
    """:meth:`FeedbackNash.world_controls`'s law as a loop, before the re-linearised correction and the
    bound: ``u = ū_k − P_k δx_k`` ``(N,)`` with ``δx_k`` :func:`gtpslam_env.solver.lq.state_deviation`
    of the driving vehicles (zero for the others), and whether (``check_close``) a pair of driving
    vehicles ``(first[p], second[p])`` is closer than its ``close_threshold[p, step]`` (the
    re-linearisation test). ``nominal_states`` ``(N, K+1, 3)``, ``nominal_controls`` ``(N, K)``,
    ``gains`` ``(K, N, 3N)``. Compiled as :data:`WORLD_CONTROLS_KERNEL`; a test holds it equal to the
    NumPy law."""
    n = states.shape[0]
    deviation = np.zeros(3 * n)
    two_pi = 2.0 * np.pi
    for i in range(n):
        if active[i]:
            deviation[3 * i] = states[i, 0] - nominal_states[i, step, 0]
            deviation[3 * i + 1] = states[i, 1] - nominal_states[i, step, 1]
            # angles.wrap_angle; the modulo only off [0, 2π), where it is the identity
            shifted = states[i, 2] - nominal_states[i, step, 2] + np.pi
            deviation[3 * i + 2] = (shifted if 0.0 <= shifted < two_pi else shifted % two_pi) - np.pi
    u = np.empty(n)
    for i in range(n):
        total = 0.0
        for c in range(3 * n):
            total += gains[step, i, c] * deviation[c]
        u[i] = nominal_controls[i, step] - total
    close = False
    if check_close:
        for p in range(first.shape[0]):
            i, j = first[p], second[p]
            if active[i] and active[j]:
                gap = math.hypot(states[i, 0] - states[j, 0], states[i, 1] - states[j, 1])
                if gap < close_threshold[p, step]:
                    close = True
                    break
    return u, close


WORLD_CONTROLS_KERNEL = jit.kernel(world_controls_loop)

# the one-world loop the batch loop calls: compiled when numba is there, else plain Python (as in the tests)
_world_controls = WORLD_CONTROLS_KERNEL if WORLD_CONTROLS_KERNEL is not None else world_controls_loop


def world_controls_batch_loop(
    states: np.ndarray,
    steps: np.ndarray,
    nominal_states: np.ndarray,
    nominal_controls: np.ndarray,
    gains: np.ndarray,
    active: np.ndarray,
    close_threshold: np.ndarray,
    first: np.ndarray,
    second: np.ndarray,
    check_close: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`world_controls_loop` of ``M`` worlds of one strategies object: states ``(M, N, 3)``, steps ``(M,)``
    (each below the horizon), ``active`` ``(M, N)``; the laws ``(M, N)`` and the re-linearisation tests ``(M,)``,
    world by world :func:`world_controls_loop`. Compiled as :data:`WORLD_CONTROLS_BATCH_KERNEL` (the batched
    drivers' law, :meth:`FeedbackNash.batch_controls`)."""
    m, n = states.shape[0], states.shape[1]
    u = np.empty((m, n))
    close = np.zeros(m, dtype=np.bool_)
    for w in range(m):
        u[w], close[w] = _world_controls(
            states[w],
            steps[w],
            nominal_states,
            nominal_controls,
            gains,
            active[w],
            close_threshold,
            first,
            second,
            check_close,
        )
    return u, close


WORLD_CONTROLS_BATCH_KERNEL = jit.kernel(world_controls_batch_loop)

_advance_world = dynamics.ADVANCE_KERNEL if dynamics.ADVANCE_KERNEL is not None else dynamics.advance_loop


def window_rollout_loop(
    x: np.ndarray,
    u: np.ndarray,
    nominal: np.ndarray,
    ubar: np.ndarray,
    gains: np.ndarray,
    speed: np.ndarray,
    dt: float,
    max_yaw_rate: float,
    fixed: np.ndarray,
    fixed_controls: np.ndarray,
) -> None:
    """The rollout of :meth:`FeedbackNash._window_rollout`'s windows as loops: from ``x[:, :, 0]`` each window's
    strategies ``u_k = clip(ū_k − P_k δx_k, ±max_yaw_rate)`` (:func:`world_controls_loop` with every player
    driving), except the players ``fixed`` ``(I,)`` bool (the external players, predicted) at ``fixed_controls``
    ``(M, I, T)`` (read only for them; clipped alike), and :func:`gtpslam_env.dynamics.advance_loop` without
    noise (:func:`gtpslam_env.dynamics.step`), written into ``x`` ``(M, I, T+1, 3)`` and ``u`` ``(M, I, T)``;
    ``nominal`` ``(M, I, T+1, 3)``, ``ubar`` ``(M, I, T)``, ``gains`` ``(M, T, I, 3I)``, ``speed`` ``(I,)``.
    Compiled as :data:`WINDOW_ROLLOUT_KERNEL`."""
    m, n, length = u.shape
    driving = np.ones(n, dtype=np.bool_)
    no_noise = np.zeros((n, 3))
    no_pairs = np.zeros(0, dtype=np.int64)
    no_threshold = np.zeros((1, 1))
    for w in range(m):
        for k in range(length):
            law, _ = _world_controls(
                x[w, :, k], k, nominal[w], ubar[w], gains[w], driving, no_threshold, no_pairs, no_pairs, False
            )
            for i in range(n):
                value = fixed_controls[w, i, k] if fixed[i] else law[i]
                u[w, i, k] = min(max(value, -max_yaw_rate), max_yaw_rate)
            x[w, :, k + 1] = _advance_world(x[w, :, k], u[w, :, k], speed, dt, no_noise, False, driving)


WINDOW_ROLLOUT_KERNEL = jit.kernel(window_rollout_loop)


def _game_key(game: Game, nominal: np.ndarray, max_yaw_rate: float, method: str, options: dict) -> str:
    h = hashlib.sha1()
    for arr in (
        game.lane_targets,
        game.sigma_lane,
        game.sigma_heading,
        game.sigma_control,
        game.sigma_dynamics,
        game.speed,
        nominal,
        *(() if game.road_low is None else (game.road_low, game.road_high)),
        *(() if game.road_frames is None else (game.road_frames, game.control_ref)),
    ):
        a = np.ascontiguousarray(np.asarray(arr, dtype=float))
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    h.update(repr((game.dt, game.sigma_interaction, game.interactions, max_yaw_rate, method)).encode())
    h.update(repr((game.proximity_length, game.proximity_width, game.sigma_proximity, game.sigma_road)).encode())
    if game.contact:
        h.update(repr((game.contact_length, game.contact_width, game.sigma_contact)).encode())
    if game.road_barrier:
        h.update(repr(("road_barrier", *game.road_barrier_terms)).encode())
    if game.speed_channel:
        h.update(repr((game.longitudinal, game.sigma_speed, game.sigma_accel)).encode())
        h.update(np.ascontiguousarray(game.initial_speed, dtype=float).tobytes())
    h.update(repr(sorted(options.items())).encode())
    return h.hexdigest()


_CACHE: OrderedDict[str, FeedbackNash] = OrderedDict()


def feedback_strategies(scenario: Scenario, method: str = "ibr", **solver_options: Any) -> FeedbackNash:
    """The :class:`FeedbackNash` of ``scenario``'s true game from its nominal starts, cached.

    The cache key is the game's content without its initial states (lane targets, every
    σ, speed, dt, interactions), the nominal starts, the action bound, ``method`` and the
    solver options; the last 64 are kept. Seeds of one config share an entry unless hidden
    driver variation (``driver_lane_offset_std``/``driver_weight_std``) makes their games differ.
    """
    max_yaw_rate = float(scenario.config["max_yaw_rate"])
    bounds: dict[str, Any] = {}
    if scenario.true_game.speed_channel:  # the world's bounds of the speed channel clip the law
        cfg = scenario.config
        bounds = {"max_acceleration": float(cfg["max_acceleration"]), "speed_bounds": tuple(cfg["speed_bounds"])}
    key = _game_key(
        scenario.true_game, scenario.nominal_initial_states, max_yaw_rate, method, {**solver_options, **bounds}
    )
    strategies = _CACHE.get(key)
    if strategies is not None:
        _CACHE.move_to_end(key)
        return strategies
    strategies = FeedbackNash(
        scenario.true_game,
        scenario.nominal_initial_states,
        max_yaw_rate=max_yaw_rate,
        road_edges=scenario.road_edges if scenario.road.kind == "straight" else None,
        road=scenario.road,
        seed=scenario.seed,
        method=method,
        **bounds,
        **solver_options,
    )
    _CACHE[key] = strategies
    while len(_CACHE) > CACHE_SIZE:
        _CACHE.popitem(last=False)
    return strategies


def clear_cache() -> None:
    """Forget every cached :class:`FeedbackNash` (the next scenario solves again)."""
    _CACHE.clear()


class NashFeedbackAgent:
    """Plays vehicle ``agent_index``'s feedback Nash strategy (``config["opponent"] = "feedback"``).

    ``u_k = clip(ū_k − P_k (x_k − x̄_k), ±max_yaw_rate)`` on every vehicle's true state
    (see :mod:`agents.feedback`; the equilibrium and gains are solved once per scenario
    content, from the nominal starts, and shared across seeds and vehicles). Called
    ``agent(observation, step, world_states)`` with ``world_states`` the ``(N, 3)`` true
    states at ``step`` (``uses_world_state = True`` asks the environment for them). If
    ``world_states`` is left out, they are reconstructed from the observation: the own
    state, the sensed vehicles' noisy positions, the others' headings (and unsensed
    vehicles) from the nominal. Vehicles that have left the game (crashed, off the road: they
    coast on in the simulator) are read from the observation's ``vehicles_mask`` when
    inter-vehicle sensing is unlimited (the default) and dropped from the feedback; with a
    limited vehicle sensing range every vehicle counts as driving. Returns a ``(1,)`` float32.

    Options (``config["opponent_options"]``): ``method`` (``"ibr"`` or ``"potential"``),
    ``relinearise_ratio``, ``relinearise_distance``, ``relinearise_horizon``, ``relinearise_iterations``,
    ``relinearise_predict``, ``relinearise_tolerance``, ``relinearise_prediction`` (see :class:`FeedbackNash`)
    and the solver's options; a bad one raises
    :class:`~gtpslam_env.config.ConfigError` at reset.
    """

    uses_world_state = True

    def __init__(self, scenario: Scenario, agent_index: int, method: str = "ibr", **solver_options: Any) -> None:
        if not 0 <= agent_index < scenario.n_vehicles:
            raise ValueError(
                f"agent_index {agent_index} is not a vehicle of the scenario (0..{scenario.n_vehicles - 1})"
            )
        try:
            self.strategies = feedback_strategies(scenario, method, **solver_options)
        except (TypeError, ValueError) as exc:  # a bad option; FeedbackNashError (cannot solve) passes
            options = {"method": method, **solver_options}
            raise ConfigError(
                f"config['opponent_options'] = {options!r} is invalid for opponent 'feedback': {exc}"
            ) from exc
        self.seed = scenario.seed
        self.agent_index = int(agent_index)
        self.n = scenario.n_vehicles
        self.step = 0
        self._others = np.array([j for j in range(self.n) if j != self.agent_index], dtype=np.int64)
        cfg = self._config = scenario.config
        self._mask_is_active = cfg.get("vehicle_sensing_range") is None and cfg.get("vehicle_field_of_view") is None

    def reset(self) -> None:
        """Start again from step 0."""
        self.step = 0

    def __call__(
        self, observation: Any = None, step: int | None = None, world_states: np.ndarray | None = None
    ) -> np.ndarray:
        if step is not None:
            self.step = int(step)
        k = self.step
        fb = self.strategies
        if world_states is None:
            states, active = self._states_seen(observation, k)
        else:
            states = np.asarray(world_states, dtype=float)
            shape = (self.n, fb.state_dim)
            if states.shape != shape or not np.all(np.isfinite(states)):
                raise FeedbackNashError(
                    self.seed, k, f"world_states must be finite with shape {shape}, got {states.tolist()}"
                )
            active = self._active(observation)
        action = fb.control(self.agent_index, k, states, active, seed=self.seed)
        self.step = k + 1
        return np.array(action if fb.speed_channel else [action], dtype=np.float32)

    act = __call__

    def _active(self, observation: Any) -> np.ndarray | None:
        """Which vehicles still drive, from the observation's ``vehicles_mask`` when sensing is
        unlimited (then it is exactly that); ``None`` (all) otherwise or without an observation."""
        if not self._mask_is_active or observation is None:
            return None
        try:
            seen = np.asarray(observation["vehicles_mask"], dtype=bool)
        except (KeyError, TypeError, IndexError):
            return None
        active = np.ones(self.n, dtype=bool)
        active[self._others] = seen
        return active

    def _states_seen(self, observation: Any, k: int) -> tuple[np.ndarray, np.ndarray]:
        fb = self.strategies
        if fb.speed_channel:
            raise FeedbackNashError(
                self.seed, k, "with the speed channel the feedback driver needs world_states (N, 4): poses and speeds"
            )
        nominal = fb.solution.states[:, min(k, fb.horizon)]
        states = nominal.copy()
        if observation is None:
            raise FeedbackNashError(self.seed, k, "neither world_states nor an observation was given")
        observation = physical(observation, self._config)
        own = np.asarray(observation["state"], dtype=float)
        states[self.agent_index] = own
        others = np.array([j for j in range(self.n) if j != self.agent_index], dtype=np.int64)
        seen = np.asarray(observation["vehicles_mask"], dtype=bool)
        positions = np.asarray(observation["vehicles"], dtype=float)[seen]
        states[others[seen], :2] = sensors.position_from_relative(own, positions)
        active = np.zeros(self.n, dtype=bool)
        active[self.agent_index] = True
        active[others[seen]] = True
        return states, active


class NashFeedbackBatch:
    """The ``"feedback"`` opponents of ``B`` worlds at once (the vector env's and the fast
    path of the single env): each world's :func:`feedback_strategies` (shared by content), the
    law of :class:`NashFeedbackAgent` on every non-ego vehicle in one array call
    (:meth:`FeedbackNash.batch_controls`), with the same ``active`` rule (the vehicles still driving
    when inter-vehicle sensing is unlimited, else all) and float32 actions.

    Options as :class:`NashFeedbackAgent`'s; a bad one raises :class:`~gtpslam_env.config.ConfigError`
    at the first reset.

    External players. :attr:`external_players` (default ``(0,)``: the Gymnasium envs' ego) are the vehicles
    whose actions these drivers do not choose. Given the controls every vehicle applied at the step before
    (``applied``, as the envs pass them), the re-linearised window predicts each external player by its held
    deviation from its plan and answers that (:meth:`FeedbackNash.batch_controls`, the module docstring).
    """

    def __init__(self, config: dict[str, Any], num_worlds: int, method: str = "ibr", **solver_options: Any) -> None:
        self.method = method
        self.solver_options = solver_options
        # whether actions() and world_actions() want the previous step's applied controls (the envs then pass
        # them): only when the ego is predicted by what it does (not the default "strategy" prediction)
        self.predicts_external = solver_options.get("relinearise_prediction", "strategy") != "strategy"
        self.strategies: list[FeedbackNash | None] = [None] * int(num_worlds)
        self.seeds: list[int | None] = [None] * int(num_worlds)
        self._shared = False  # every world plays the same strategies (no hidden driver variation)
        self._counts: dict[int, int] = {}
        limited = config.get("vehicle_sensing_range") is not None or config.get("vehicle_field_of_view") is not None
        self._mask_is_active = not limited
        # without hidden driver variation every seed of the config has the same game: one lookup serves all
        self._seed_free = not config.get("driver_lane_offset_std") and not config.get("driver_weight_std")
        self._last: FeedbackNash | None = None
        self._warm: set[int] = set()  # the strategies whose compiled batch loops have run (compiled or loaded)
        self.external_players: tuple[int, ...] = (0,)

    def _external(self, fb: FeedbackNash) -> np.ndarray:
        """The :attr:`external_players` as an ``(N,)`` bool mask of ``fb``'s players."""
        mask = np.zeros(fb.game.n_players, dtype=bool)
        mask[list(self.external_players)] = True
        return mask

    def start(self, world: int, scenario: Scenario) -> None:
        """World ``world`` starts an episode of ``scenario`` (a scenario of the config this was built with)."""
        last = self._last
        if (
            self._seed_free
            and last is not None
            and self._serves(last, scenario.nominal_initial_states, scenario.true_game.lane_targets)
        ):
            fb = last
        else:
            fb = self._last = self._lookup(scenario)
            if id(fb) not in self._warm:
                self._warm_kernels(fb, scenario)
        self._assign(world, fb, scenario.seed)

    def _assign(self, world: int, fb: FeedbackNash, seed: int | None) -> None:
        """World ``world`` plays ``fb`` from now on (an episode of ``seed``), and the worlds-per-object counts."""
        old = self.strategies[world]
        self.strategies[world] = fb
        self.seeds[world] = seed
        counts = self._counts  # worlds per strategies object: shared when one object serves every world
        if old is not None:
            counts[id(old)] -= 1
            if not counts[id(old)]:
                del counts[id(old)]
        counts[id(fb)] = counts.get(id(fb), 0) + 1
        self._shared = len(counts) == 1 and counts[id(fb)] == len(self.strategies)

    def start_worlds(self, worlds: Sequence[int], batch: ScenarioBatch) -> None:
        """:meth:`start` of each of ``worlds`` with ``batch[i]`` (a reset's draws, in order; the same strategies and
        counts), without building a world's :class:`Scenario` where the last strategies serve it: without hidden
        driver variation, the reuse guard :meth:`_serves` on the batch's arrays."""
        worlds = list(worlds)
        if len(worlds) != len(batch):
            raise ValueError(f"{len(worlds)} worlds for a batch of {len(batch)} seeds: expected one seed per world")
        lane_targets = batch.factory.true_objectives(batch)["lane_targets"] if self._seed_free else None
        nominal = batch.factory.nominal
        i = 0
        while i < len(worlds):
            last = self._last
            if lane_targets is None or last is None:
                self.start(worlds[i], batch[i])
                i += 1
                continue
            # the worlds from i on that the last strategies serve (the guard, seed by seed), up to the first that fails
            same = self._serves(last, nominal, lane_targets[i:])  # (S,)
            stop = i + (int(np.argmin(same)) if not same.all() else same.size)
            for j in range(i, stop):
                self._assign(worlds[j], last, batch.seeds[j])
            if stop < len(worlds):
                self.start(worlds[stop], batch[stop])
                stop += 1
            i = stop

    def _warm_kernels(self, fb: FeedbackNash, scenario: Scenario) -> None:
        """Run the compiled batch loops once on this config's arrays (their first call compiles them, or loads
        numba's disk cache), so that it happens at a reset, not inside an episode's step: the batched law at the
        nominal start and one nominal re-linearised window (its rollout)."""
        self._warm.add(id(fb))
        if WORLD_CONTROLS_BATCH_KERNEL is None or fb.speed_channel:  # the speed channel's law is NumPy's
            return
        states = np.ascontiguousarray(scenario.nominal_initial_states, dtype=float)[None]
        driving = np.ones(states.shape[:2], dtype=bool)
        active = driving if self._mask_is_active else np.broadcast_to(driving.any(axis=1)[:, None], driving.shape)
        fb.batch_controls(np.zeros(1, dtype=np.int64), states, active)
        if fb.relinearise_ratio > 0.0 and WINDOW_ROLLOUT_KERNEL is not None:
            fb._window_alphas(np.zeros(1, dtype=np.int64), states[:, :, :], np.arange(states.shape[1]))
        if fb.relinearise_ratio > 0.0 and WINDOW_ROLLOUT_KERNEL is not None and self.predicts_external:
            n = states.shape[1]
            fb._window_rollout(
                np.zeros(1, dtype=np.int64), states[0][None], np.arange(n), self._external(fb), np.zeros((1, n))
            )

    @staticmethod
    def _serves(fb: FeedbackNash, nominal: np.ndarray, lane_targets: np.ndarray) -> np.ndarray:
        """A cheap guard of the reuse: whether ``fb`` was solved for the nominal starts ``nominal`` and the lane
        targets ``lane_targets`` ``(N, K+1)`` (a bool), or for each of a stack ``(S, N, K+1)`` (``(S,)`` bools)."""
        same_lanes = (lane_targets == fb.game.lane_targets).all(axis=(-2, -1))
        return np.logical_and(np.array_equal(fb.game.initial_states, nominal), same_lanes)

    def _lookup(self, scenario: Scenario) -> FeedbackNash:
        try:
            return feedback_strategies(scenario, self.method, **self.solver_options)
        except (TypeError, ValueError) as exc:  # a bad option; FeedbackNashError (cannot solve) passes
            options = {"method": self.method, **self.solver_options}
            raise ConfigError(
                f"config['opponent_options'] = {options!r} is invalid for opponent 'feedback': {exc}"
            ) from exc

    def actions(
        self, steps: np.ndarray, states: np.ndarray, stepped: np.ndarray, applied: np.ndarray | None = None
    ) -> np.ndarray:
        """Every vehicle's action ``(B, N)`` float32 at steps ``(B,)`` and true states ``(B, N, 3)``;
        ``stepped`` ``(B, N)``: the vehicles that drive this step (a world with none is not run). With the
        speed channel the states are ``(B, N, 4)`` (pose and speed) and the actions ``(B, N, 2)``, (ω, a).
        ``applied`` ``(B, N)`` (``(B, N, 2)``): the controls applied at the step before (``None``: unknown, no
        prediction of the external players)."""
        if self._mask_is_active:
            active = stepped
        else:
            active = np.broadcast_to(stepped.any(axis=1)[:, None], stepped.shape)
        if not np.isfinite(states).all():
            bad = active.any(axis=1) & ~np.isfinite(states).all(axis=(1, 2))
            if bad.any():
                w = int(np.flatnonzero(bad)[0])
                message = f"the states are not finite: {states[w].tolist()}"
                raise FeedbackNashError(self.seeds[w], int(steps[w]), message)
        first = self.strategies[0]
        if self._shared:
            external = None if applied is None else self._external(first)
            u = first.batch_controls(steps, states, active, seeds=self.seeds, external=external, applied=applied)
        else:
            u = np.zeros(states.shape[:2] + ((2,) if states.shape[-1] == 4 else ()))
            groups: dict[int, list[int]] = {}
            for w, fb in enumerate(self.strategies):
                if fb is not None:
                    groups.setdefault(id(fb), []).append(w)
            for worlds in groups.values():
                fb = self.strategies[worlds[0]]
                idx = np.asarray(worlds)
                u[idx] = fb.batch_controls(
                    steps[idx],
                    states[idx],
                    active[idx],
                    seeds=[self.seeds[w] for w in worlds],
                    external=None if applied is None else self._external(fb),
                    applied=None if applied is None else applied[idx],
                )
        return u.astype(np.float32)

    def world_actions(
        self, step: int, states: np.ndarray, stepped: np.ndarray, applied: np.ndarray | None = None
    ) -> np.ndarray:
        """:meth:`actions` of world 0 alone, ``(N,)`` float32 (the same numbers; the Gymnasium env's path):
        ``step`` an int, true states ``(N, 3)`` float, ``stepped`` ``(N,)`` bool, ``applied`` ``(N,)`` (``(N, 2)``)
        or ``None``."""
        active = stepped if self._mask_is_active else np.full(stepped.shape, np.count_nonzero(stepped) > 0)
        if np.count_nonzero(np.isfinite(states)) < states.size and np.count_nonzero(active):
            raise FeedbackNashError(self.seeds[0], step, f"the states are not finite: {states.tolist()}")
        fb = self.strategies[0]
        external = None if applied is None else self._external(fb)
        return fb.world_controls(step, states, active, self.seeds[0], external=external, applied=applied).astype(
            np.float32
        )
