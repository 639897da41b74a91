"""The highway game's cost terms: one residual function per term type.

Every term is a whitened residual ``r`` (divided by its σ); its cost is ``‖r‖²``. A
player's objective is the squared norm of :func:`player_residuals`. The terms and the
variables each touches (0-based: states ``x_0 … x_K``, controls ``u_0 … u_{K-1}``):

============== ================================ =====================================
term           residual                         applies to
============== ================================ =====================================
initial prior  (x_0 − x̄_0) / σ_0 (θ wrapped)    x_0 of a player whose σ_0 > 0
lane tracking  (d − d_target) / σ_lane          x_0 … x_K (d = p_y; on a curved road n·(p − o))
heading        wrap(θ − ψ) / σ_heading          x_0 … x_K (ψ = 0; on a curved road the frame's)
control effort (u − u_ref) / σ_control          u_0 … u_{K-1} (u_ref = 0; on a curved road v/R)
speed          (v_k − v_pref) / σ_speed         u_0 … u_{K-1} (the speed channel only)
acceleration   ((v_k − v_{k−1})/dt) / σ_accel   u_0 … u_{K-1} (the speed channel; v_{−1} known)
dynamics       (f(x_k, u_k) − x_{k+1}) / σ_dyn  k = 0 … K−1 (θ wrapped)
interaction    (1 / ‖p_i − p_j‖) / σ_b          each pair, x_0 … x_K (symmetric)
proximity      max(0, 1 − e_ij) / σ_p           each pair, x_0 … x_K (symmetric; off by default)
contact        max(0, 1/c_ij − 1) / σ_c         each pair, x_0 … x_K (symmetric; off by default)
road           (max(0, y_lo − p_y)              x_0 … x_K (off by default)
               + max(0, p_y − y_hi)) / σ_road
               [+ max(0, w/e − 1) / σ_rb]       (the road barrier, relaxed below e = δ; off by default)
landmark       (h(x, ℓ) − z) / σ (β wrapped)    each landmark return (ego's objective)
relative       (h̄(x_o, x_t) − z) / σ            each inter-vehicle return (pairwise)
odometry       (u − z) / σ                      each odometry return (observer's own u)
============== ================================ =====================================

A player's objective ``L^i = C^i + Σ_j C^{ij}``: its unary terms (initial prior, lane,
heading, effort, dynamics and, for the observer, its landmark and odometry returns) and the pairwise
terms it shares with each other player (interaction, and the returns between them).
Pairwise terms are symmetric, so the game is a potential game with potential
``p = Σ_i C^i + Σ_{i<j} C^{ij}`` (:func:`potential_residuals`).

The proximity and road terms extend the paper's game for traffic that must pass, merge and
give way (the ``overtaking``, ``merge`` and ``dense`` scenarios; the paper's ``highway`` has
them off). With the paper's weights alone, drivers of different speeds close to 3 m of each
other (centre to centre: a collision of two 5 m cars) and push slower drivers off the road,
because 1/d costs ``(1/(d·σ_b))²`` = 44 at 3 m, no more than a lane offset of 6.7 m.

- proximity: ``e_ij = ‖((x_i − x_j)/a, (y_i − y_j)/b)‖`` is the distance in units of a safety
  ellipse with semi-axes ``a`` along the road and ``b`` across it (``proximity_length``,
  ``proximity_width``); the residual ``max(0, 1 − e)/σ_p`` is zero outside the ellipse and
  grows linearly inside (its cost, a squared hinge, is continuously differentiable). It
  acts only when two cars are about to touch, so lane keeping beside a car in the next lane
  (``e > 1`` there) costs nothing extra.
- contact: ``c_ij`` is the distance in units of a smaller *contact ellipse* (semi-axes
  ``contact_length``, ``contact_width``) that holds the two cars' footprints plus a margin; the
  residual ``max(0, 1/c − 1)/σ_c`` is exactly zero outside it and grows without bound as the cars
  overlap (as ``1/c``: its cost as ``1/c²``), a barrier with no ceiling at contact, where the
  proximity hinge is bounded (at most ``1/σ_p²`` a step). It is smooth inside the ellipse and
  continuously differentiable as a cost at its boundary, so Gauss–Newton, the LQ terms and the
  GTSAM factors take it like the hinge. The proximity and contact terms are a pair's
  *close-range* terms: :func:`stage_proximity` gives both terms' constants as one tuple and
  :func:`close_range_residual` / :func:`close_range_residual_jacobians` stack both residuals, which
  is how the stage costs, the LQ approximation and the feedback drivers take them.
- road: ``y_lo``/``y_hi`` ``(N, K+1)`` are the lateral limits of each driver's centre at each
  step (the road's edges at its nominal position ``x_0 + v·k·dt``, inset by half a car;
  an on-ramp's lane ends there), so a driver keeps its car on the road.
- road barrier (an extension of the road term, off by default: ``road_barrier_width`` ``w`` = 0): the
  hinge is flat inside the limits and charges a centre on the road's edge only ``(inset/σ_road)²`` a
  step (100 with the suite's inset 1 m and σ_road 0.1 m), less than two cars touching (the contact
  barrier), so a driver squeezed by another prefers the edge. The barrier adds ``max(0, w/e − 1)/σ_rb``
  to the road residual, ``e`` the centre's distance to the nearer road *edge* (``e = min(d − d_lo,
  d_hi − d) + inset``, ``inset`` = ``road_barrier_inset``, the limits' inset from the edges): exactly
  zero while ``e ≥ w``, the contact barrier's form ``1/c − 1`` with ``c = e/w`` nearer the edge, and
  *relaxed* below ``e = δ`` (``road_barrier_relax``): there it continues along its tangent at ``δ``
  (slope ``w/(δ² σ_rb)`` per metre, at the edge and past it), so it stays finite and its Gauss–Newton
  model exact where a rollout runs off the road (unrelaxed, its Gauss–Newton curvature grows as ``1/e⁴``,
  and the feedback drivers' windows went wrong there: docs/environments/scenarios.md, "The road barrier"). It is part
  of the one road residual (the hinge plus the barrier, one row), so every consumer of the road term
  (the stage costs, the LQ model, the factor graph) takes it through :func:`road_residual` /
  :func:`road_residual_jacobian` and the road tuple of :func:`stage_road`.

The speed channel (``Game.longitudinal = "acceleration"``; the paper's game and every default
scenario have ``"constant"``): each driver's control over step ``k`` is ``u_k = (ω_k, v_k)``, yaw
rate and speed over the step (controls ``(N, K, 2)``), the dynamics step drives ``v_k``
(:mod:`gtpslam_env.dynamics`), the effort term charges ``ω_k`` as before and two unary terms are
added: speed tracking ``(v_k − v_pref)/σ_speed`` with ``v_pref = Game.speed`` the driver's preferred
(the constant game's) speed, and acceleration ``((v_k − v_{k−1})/dt)/σ_accel`` with ``v_{−1} =
Game.initial_speed`` the speed the driver has now (part of its initial condition, known to it). Both
are unary (each driver's own), so the game stays a potential game. The odometry returns measure the
yaw rate ``ω_k``.

Curved roads (the ``ring``): the lane, heading, effort, road and proximity terms are charged in
each driver's *road frame* at each step (``road_frames``: a pose ``(o, ψ)`` on the road where the
driver is planned to be, and ``control_ref``: the yaw rate that keeps its lane; built by
:func:`gtpslam_env.road.road_frames`): the lateral coordinate is ``d = n·(p − o)`` with
``n = (−sin ψ, cos ψ)``, the heading is ``θ − ψ``, the effort ``u − u_ref``, and the proximity
ellipse is turned by the mean of the pair's frame headings (:func:`pair_angle`). All stay
affine in the state (the proximity hinge as on the straight road). With ``road_frames=None``
(every straight-road scenario) they are the paper's terms, bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from gtpslam_env import dynamics, jit, sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.measurements import (
    LandmarkReturns,
    OdometryReturns,
    RelativeReturns,
    empty_landmark_returns,
    empty_odometry_returns,
    empty_relative_returns,
)


@dataclass(frozen=True)
class Game:
    """One instance of the highway game: every player's objective and initial-state knowledge.

    Arrays are indexed by player first. ``initial_std[i] == 0`` means player ``i``'s
    initial state is known exactly (held fixed at ``initial_states[i]``); otherwise
    ``initial_states[i]`` is a Gaussian prior mean with that σ. ``speed`` is each player's
    constant speed ``(N,)`` [m/s]; a scalar given here means every player alike (it is stored
    as the ``(N,)`` array).
    """

    speed: np.ndarray  # (N,) [m/s]; a scalar argument is broadcast
    dt: float
    lane_targets: np.ndarray  # (N, K+1) lateral target y [m] of each state
    sigma_lane: np.ndarray  # (N,)
    sigma_heading: np.ndarray  # (N,)
    sigma_control: np.ndarray  # (N,)
    sigma_dynamics: np.ndarray  # (3,)
    sigma_interaction: float
    initial_states: np.ndarray  # (N, 3)
    initial_std: np.ndarray  # (N, 3)
    interactions: bool = True
    # the traffic extensions (module docstring); the defaults are the paper's game
    proximity_length: float = 0.0  # [m] safety-ellipse semi-axis along the road; 0: no proximity term
    proximity_width: float = 0.0  # [m] semi-axis across the road
    sigma_proximity: float = 1.0  # σ_p of the hinge 1 − e (dimensionless)
    contact_length: float = 0.0  # [m] contact-ellipse semi-axis along the road; 0: no contact term
    contact_width: float = 0.0  # [m] semi-axis across the road
    sigma_contact: float = 1.0  # σ_c of the barrier 1/c − 1 (dimensionless)
    road_low: np.ndarray | None = None  # (N, K+1) lowest centre y [m] of each driver's state; None: no road term
    road_high: np.ndarray | None = None  # (N, K+1) highest centre y [m]
    sigma_road: float = 1.0  # [m]
    # the road barrier (module docstring): its reach w from the edge, the limits' inset from the edges, σ_rb and
    # the edge distance δ below which it is relaxed (continued along its tangent); road_barrier_width 0: off
    road_barrier_width: float = 0.0  # [m]
    road_barrier_inset: float = 0.0  # [m]
    sigma_road_barrier: float = 1.0  # [m]
    road_barrier_relax: float = 0.0  # [m] δ, 0 < δ < w when on
    # a curved road (gtpslam_env.road): each driver's road frame (o_x, o_y, ψ) at each step and the
    # lane-keeping yaw rate u_ref of each control; None: the straight road along +x (the paper's terms)
    road_frames: np.ndarray | None = None  # (N, K+1, 3)
    control_ref: np.ndarray | None = None  # (N, K) [rad/s]
    # the speed channel (module docstring): "constant" (the paper's: controls (N, K) of yaw rates at the
    # constant speeds ``speed``) or "acceleration" (controls (N, K, 2) of (ω_k, v_k), ``speed`` preferred)
    longitudinal: str = "constant"
    sigma_speed: float = 1.0  # [m/s] σ of the speed tracking v_k − v_pref
    sigma_accel: float = 1.0  # [m/s²] σ of the acceleration (v_k − v_{k−1})/dt
    initial_speed: np.ndarray | None = None  # (N,) [m/s] v_{−1}, each driver's speed now; None: ``speed``

    def __post_init__(self) -> None:
        shape = np.shape(self.lane_targets)
        for name in ("road_low", "road_high"):
            value = getattr(self, name)
            if value is not None and np.shape(value) != shape:
                raise ValueError(f"{name} must have the lane targets' shape {shape}, got {np.shape(value)}")
        if (self.road_low is None) != (self.road_high is None):
            raise ValueError("road_low and road_high go together: give both or neither")
        if (self.road_frames is None) != (self.control_ref is None):
            raise ValueError("road_frames and control_ref go together: give both or neither")
        if self.road_frames is not None:
            if np.shape(self.road_frames) != (*shape, 3):
                raise ValueError(f"road_frames must be (N, K+1, 3) = {(*shape, 3)}, got {np.shape(self.road_frames)}")
            if np.shape(self.control_ref) != (shape[0], shape[1] - 1):
                raise ValueError(
                    f"control_ref must be (N, K) = {(shape[0], shape[1] - 1)}, got {np.shape(self.control_ref)}"
                )
        if self.road_barrier_width != 0.0:
            for name in ("road_barrier_width", "sigma_road_barrier"):
                value = getattr(self, name)
                if not (np.isfinite(value) and value > 0.0):
                    raise ValueError(f"{name} must be a positive number, got {value!r}")
            if not (np.isfinite(self.road_barrier_inset) and self.road_barrier_inset >= 0.0):
                raise ValueError(f"road_barrier_inset must be a number >= 0, got {self.road_barrier_inset!r}")
            if not (0.0 < self.road_barrier_relax < self.road_barrier_width):
                raise ValueError(
                    f"road_barrier_relax must be in (0, road_barrier_width = {self.road_barrier_width!r}), "
                    f"got {self.road_barrier_relax!r}"
                )
            if self.road_low is None:
                raise ValueError("the road barrier extends the road term: give road_low and road_high with it")
        n = int(shape[0])
        speed = np.asarray(self.speed, dtype=float)
        if speed.ndim == 0:
            speed = np.full(n, float(speed))
        if speed.shape != (n,) or not np.all(np.isfinite(speed)) or np.any(speed <= 0.0):
            raise ValueError(f"speed must be a positive number or one per player {(n,)}, got {self.speed!r}")
        object.__setattr__(self, "speed", speed)
        if self.longitudinal not in dynamics.LONGITUDINAL:
            raise ValueError(f"longitudinal must be one of {dynamics.LONGITUDINAL}, got {self.longitudinal!r}")
        if self.longitudinal == "acceleration":
            for name in ("sigma_speed", "sigma_accel"):
                value = getattr(self, name)
                if not (np.isfinite(value) and value > 0.0):
                    raise ValueError(f"{name} must be a positive number, got {value!r}")
            v0 = speed.copy() if self.initial_speed is None else np.asarray(self.initial_speed, dtype=float)
            if v0.ndim == 0:
                v0 = np.full(n, float(v0))
            if v0.shape != (n,) or not np.all(np.isfinite(v0)):
                raise ValueError(f"initial_speed must be a number or one per player {(n,)}, got {self.initial_speed!r}")
            object.__setattr__(self, "initial_speed", v0)
        elif self.initial_speed is not None:
            raise ValueError(
                "initial_speed belongs to the speed channel: give it only with longitudinal='acceleration'"
            )

    @property
    def n_players(self) -> int:
        return int(self.lane_targets.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.lane_targets.shape[1] - 1)

    @property
    def speed_channel(self) -> bool:
        """Whether the drivers control their speed (``longitudinal == "acceleration"``)."""
        return self.longitudinal == "acceleration"

    @property
    def control_dim(self) -> int:
        """The dimension of one driver's control ``u_k`` (1: yaw rate; 2: yaw rate and speed)."""
        return dynamics.CONTROL_DIMS[self.longitudinal]

    def controls_shape(self) -> tuple[int, ...]:
        """The shape of every driver's controls: ``(N, K)``, or ``(N, K, 2)`` with the speed channel."""
        n, k = self.n_players, self.horizon
        return (n, k) if not self.speed_channel else (n, k, 2)

    def yaw_rates(self, controls: np.ndarray) -> np.ndarray:
        """The yaw rates ``(..., K)`` of controls of this game's shape."""
        return dynamics.split_controls(controls, self.speed, self.longitudinal)[0]

    @property
    def proximity(self) -> bool:
        """Whether the proximity term is on (and interactions are)."""
        return self.interactions and self.proximity_length > 0.0 and self.proximity_width > 0.0

    @property
    def contact(self) -> bool:
        """Whether the contact barrier is on (and interactions are)."""
        return self.interactions and self.contact_length > 0.0 and self.contact_width > 0.0

    @property
    def road(self) -> bool:
        """Whether the road term is on."""
        return self.road_low is not None

    @property
    def road_barrier(self) -> bool:
        """Whether the road barrier is on (with the road term)."""
        return self.road and self.road_barrier_width > 0.0

    @property
    def road_barrier_terms(self) -> tuple[float, float, float, float] | None:
        """The road barrier's constants ``(w, inset, σ_rb, δ)`` (``None`` if off), the ``barrier`` argument of
        :func:`road_residual`."""
        if not self.road_barrier:
            return None
        return (
            float(self.road_barrier_width),
            float(self.road_barrier_inset),
            float(self.sigma_road_barrier),
            float(self.road_barrier_relax),
        )

    @property
    def curved(self) -> bool:
        """Whether the terms are charged in road frames (a curved road, :mod:`gtpslam_env.road`)."""
        return self.road_frames is not None

    def frames_at(self, k: int) -> np.ndarray | None:
        """Every player's road frame ``(N, 3)`` at step ``k`` (``None``: straight road)."""
        return None if self.road_frames is None else self.road_frames[:, k]

    def control_ref_at(self, k: int) -> np.ndarray | None:
        """Every player's lane-keeping yaw rate ``(N,)`` of control ``u_k`` (``None``: straight road)."""
        return None if self.control_ref is None else self.control_ref[:, k]

    def window(self, start: int, end: int) -> Game:
        """The game of steps ``start … end`` (its time-indexed fields sliced; initial states kept)."""
        cut = slice(int(start), int(end) + 1)
        road = {} if not self.road else {"road_low": self.road_low[:, cut], "road_high": self.road_high[:, cut]}
        if self.curved:
            road.update(road_frames=self.road_frames[:, cut], control_ref=self.control_ref[:, int(start) : int(end)])
        return replace(self, lane_targets=self.lane_targets[:, cut], **road)

    def fixed_initial(self, i: int) -> bool:
        """Whether player ``i``'s initial state is known exactly."""
        return bool(np.all(self.initial_std[i] == 0.0))

    def without_interactions(self) -> Game:
        """The same game with the 1/d interaction terms removed."""
        return replace(self, interactions=False)

    def players(self, idx: np.ndarray) -> Game:
        """The game of the players ``idx`` only (their per-player fields; the shared ones kept)."""
        idx = np.asarray(idx, dtype=np.int64)
        return replace(
            self,
            speed=self.speed[idx],
            lane_targets=self.lane_targets[idx],
            sigma_lane=self.sigma_lane[idx],
            sigma_heading=self.sigma_heading[idx],
            sigma_control=self.sigma_control[idx],
            initial_states=self.initial_states[idx],
            initial_std=self.initial_std[idx],
            road_low=None if self.road_low is None else self.road_low[idx],
            road_high=None if self.road_high is None else self.road_high[idx],
            road_frames=None if self.road_frames is None else self.road_frames[idx],
            control_ref=None if self.control_ref is None else self.control_ref[idx],
            initial_speed=None if self.initial_speed is None else self.initial_speed[idx],
        )


WEIGHT_FIELDS = ("sigma_lane", "sigma_heading", "sigma_control")  # a driver's cost weights in Game (as σ's)
OBJECTIVE_FIELDS = ("lane_targets", *WEIGHT_FIELDS)  # a driver's objective in Game


def with_objectives(game: Game, lane_offsets: np.ndarray, log_weight_scales: np.ndarray) -> Game:
    """``game`` with player ``i``'s lane targets moved by ``lane_offsets[i]`` [m] and its
    :data:`WEIGHT_FIELDS` σ's scaled by ``exp(log_weight_scales[i])`` ``(N, 3)``: a driver's
    objective parameters (the scenario's hidden driver variation, and what
    ``gtp-slam-inverse`` estimates)."""
    scales = np.exp(np.asarray(log_weight_scales, dtype=float))
    return replace(
        game,
        lane_targets=np.asarray(game.lane_targets, dtype=float) + np.asarray(lane_offsets, dtype=float)[:, None],
        **{name: np.asarray(getattr(game, name), dtype=float) * scales[:, c] for c, name in enumerate(WEIGHT_FIELDS)},
    )


@dataclass(frozen=True)
class Measurements:
    """The measurement terms added to the game in the estimation game.

    ``odometry`` (empty unless the config's ``ego_odometry_std`` is set): the observer's
    own applied yaw rates with noise, one return per control ``u_k`` it drove.
    """

    landmark_returns: LandmarkReturns = field(default_factory=empty_landmark_returns)
    relative_returns: RelativeReturns = field(default_factory=empty_relative_returns)
    odometry: OdometryReturns = field(default_factory=empty_odometry_returns)


# --- residual functions, one per term type (vectorised over leading axes) -------------


def initial_residual(x0: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    r = np.asarray(x0, dtype=float) - mean
    r[..., 2] = wrap_angle(r[..., 2])
    return r / std


def lateral_offset(states: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
    """The lateral coordinate ``(...)`` of states ``(..., ≥2)``: ``p_y`` on the straight road (``frames``
    ``None``), ``n·(p − o)`` in road frames ``(..., 3)`` (``n = (−sin ψ, cos ψ)``, :mod:`gtpslam_env.road`)."""
    if frames is None:
        return states[..., 1]
    psi = frames[..., 2]
    return np.cos(psi) * (states[..., 1] - frames[..., 1]) - np.sin(psi) * (states[..., 0] - frames[..., 0])


def lateral_gradient(frames: np.ndarray | None, shape: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """``∂d/∂p_x``, ``∂d/∂p_y`` of :func:`lateral_offset`, broadcast to ``shape``."""
    if frames is None:
        return np.zeros(shape), np.ones(shape)
    psi = frames[..., 2]
    return np.broadcast_to(-np.sin(psi), shape), np.broadcast_to(np.cos(psi), shape)


def lane_residual(
    states: np.ndarray, lane_y: np.ndarray, sigma: np.ndarray, frames: np.ndarray | None = None
) -> np.ndarray:
    """Lane tracking ``(d − d_target)/σ_lane`` with ``d`` :func:`lateral_offset` (``p_y`` on the straight road)."""
    return ((lateral_offset(states, frames) - lane_y) / sigma)[..., None]


def heading_residual(states: np.ndarray, sigma: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
    """Heading ``wrap(θ − ψ)/σ_heading`` (``ψ = 0`` on the straight road, the frame's on a curved one)."""
    theta = states[..., 2] if frames is None else states[..., 2] - frames[..., 2]
    return (wrap_angle(theta) / sigma)[..., None]


def control_residual(controls: np.ndarray, sigma: np.ndarray, reference: np.ndarray | None = None) -> np.ndarray:
    """Control effort ``(u − u_ref)/σ_control`` (``u_ref = 0`` on the straight road, the lane-keeping
    yaw rate on a curved one)."""
    u = np.asarray(controls, dtype=float)
    return ((u if reference is None else u - reference) / sigma)[..., None]


def odometry_residual(controls: np.ndarray, values: np.ndarray, std: np.ndarray) -> np.ndarray:
    """The control measurement ``(u_k − z) / σ`` of an odometry return (yaw rates [rad/s])."""
    return ((np.asarray(controls, dtype=float) - values) / std)[..., None]


def speed_residual(speeds: np.ndarray, preferred: float | np.ndarray, sigma: float) -> np.ndarray:
    """Speed tracking ``(v_k − v_pref)/σ_speed`` ``(..., 1)`` of the speeds over the steps ``(...)``."""
    return ((np.asarray(speeds, dtype=float) - preferred) / sigma)[..., None]


def acceleration_residual(speeds: np.ndarray, initial_speed: float | np.ndarray, dt: float, sigma: float) -> np.ndarray:
    """Acceleration ``((v_k − v_{k−1})/dt)/σ_accel`` ``(..., K, 1)`` of speeds ``(..., K)`` over the steps,
    ``v_{−1} = initial_speed`` (broadcast against the leading axes)."""
    v = np.asarray(speeds, dtype=float)
    v0 = np.broadcast_to(np.asarray(initial_speed, dtype=float), v.shape[:-1])[..., None]
    return (np.diff(np.concatenate([v0, v], axis=-1), axis=-1) / (dt * sigma))[..., None]


def dynamics_residual(
    states: np.ndarray,
    controls: np.ndarray,
    next_states: np.ndarray,
    speed: float | np.ndarray,
    dt: float,
    sigma: np.ndarray,
) -> np.ndarray:
    r = dynamics.step(states, controls, speed, dt) - next_states
    r[..., 2] = wrap_angle(r[..., 2])
    return r / sigma


def dynamics_residual_jacobians(
    states: np.ndarray, controls: np.ndarray, speed: float, dt: float, sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """∂r/∂x_k ``(..., 3, 3)``, ∂r/∂u_k ``(..., 3, 1)``, ∂r/∂x_{k+1} ``(..., 3, 3)``."""
    a, b = dynamics.step_jacobians(states, controls, speed, dt)
    inv = (1.0 / np.asarray(sigma))[:, None]
    c = np.broadcast_to(-np.eye(3) * inv, a.shape)
    return a * inv, b * inv, c


def speed_dynamics_residual_jacobians(
    states: np.ndarray, yaw_rates: np.ndarray, speeds: np.ndarray, dt: float, sigma: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`dynamics_residual_jacobians` of the speed channel, ``u_k = (ω_k, v_k)``: ∂r/∂x_k ``(..., 3, 3)``,
    ∂r/∂u_k ``(..., 3, 2)`` (columns ω, v), ∂r/∂x_{k+1} ``(..., 3, 3)``."""
    a, b, c = dynamics_residual_jacobians(states, yaw_rates, speeds, dt, sigma)
    inv = (1.0 / np.asarray(sigma))[:, None]
    return a, np.concatenate([b, dynamics.speed_jacobian(states, dt) * inv], axis=-1), c


def interaction_residual(states_i: np.ndarray, states_j: np.ndarray, sigma: float) -> np.ndarray:
    d = np.hypot(states_i[..., 0] - states_j[..., 0], states_i[..., 1] - states_j[..., 1])
    return (1.0 / (d * sigma))[..., None]


def interaction_residual_jacobians(
    states_i: np.ndarray, states_j: np.ndarray, sigma: float
) -> tuple[np.ndarray, np.ndarray]:
    """∂r/∂x_i and ∂r/∂x_j, each ``(..., 1, 3)``."""
    dx = states_i[..., 0] - states_j[..., 0]
    dy = states_i[..., 1] - states_j[..., 1]
    d3 = np.hypot(dx, dy) ** 3 * sigma
    hi = np.zeros(dx.shape + (1, 3))
    hi[..., 0, 0] = -dx / d3
    hi[..., 0, 1] = -dy / d3
    return hi, -hi


def pair_angle(frames_i: np.ndarray | None, frames_j: np.ndarray | None) -> np.ndarray | None:
    """The road direction ``(...)`` [rad] a pair's safety ellipse is aligned with: the mean of the two
    drivers' frame headings (``None`` on the straight road: along +x). Symmetric in ``i``, ``j``."""
    if frames_i is None or frames_j is None:
        return None
    a, b = frames_i[..., 2], frames_j[..., 2]
    return a + wrap_angle(b - a) / 2.0


def _along_across(states_i, states_j, angle):
    dx = states_i[..., 0] - states_j[..., 0]
    dy = states_i[..., 1] - states_j[..., 1]
    if angle is None:
        return dx, dy
    c, s = np.cos(angle), np.sin(angle)
    return c * dx + s * dy, c * dy - s * dx


def _ellipse_offset(states_i, states_j, length, width, angle):
    """A pair's offset in units of an ellipse's semi-axes (along, across the road) and its norm."""
    along, across = _along_across(states_i, states_j, angle)
    dx, dy = along / length, across / width
    return dx, dy, np.hypot(dx, dy)


def proximity_residual(
    states_i: np.ndarray,
    states_j: np.ndarray,
    length: float,
    width: float,
    sigma: float,
    angle: np.ndarray | None = None,
) -> np.ndarray:
    """The proximity hinge ``max(0, 1 − e)/σ_p`` of each pair (module docstring), ``(..., 1)``; ``angle``
    (:func:`pair_angle`, ``None``: +x) turns the ellipse's long axis along a curved road."""
    e = _ellipse_offset(states_i, states_j, length, width, angle)[2]
    return (np.maximum(0.0, 1.0 - e) / sigma)[..., None]


def proximity_residual_jacobians(
    states_i: np.ndarray,
    states_j: np.ndarray,
    length: float,
    width: float,
    sigma: float,
    angle: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """∂r/∂x_i and ∂r/∂x_j of :func:`proximity_residual`, each ``(..., 1, 3)`` (zero outside the ellipse)."""
    dx, dy, e = _ellipse_offset(states_i, states_j, length, width, angle)
    scale = np.where(e < 1.0, -1.0 / (np.maximum(e, 1e-9) * sigma), 0.0)
    return _pair_gradient(scale * dx / length, scale * dy / width, angle)


CONTACT_FLOOR = 1e-6  # the contact distance c is floored here: two coincident centres cost 1/(1e-6·σ_c), not ∞


def contact_residual(
    states_i: np.ndarray,
    states_j: np.ndarray,
    length: float,
    width: float,
    sigma: float,
    angle: np.ndarray | None = None,
) -> np.ndarray:
    """The contact barrier ``max(0, 1/c − 1)/σ_c`` of each pair (module docstring), ``(..., 1)``: ``c``
    the distance in units of the contact ellipse (semi-axes ``length`` along the road, ``width``
    across; ``angle`` as in :func:`proximity_residual`). Exactly zero outside the ellipse, unbounded
    as ``c → 0`` (``c`` floored at :data:`CONTACT_FLOOR`)."""
    c = np.maximum(_ellipse_offset(states_i, states_j, length, width, angle)[2], CONTACT_FLOOR)
    return (np.maximum(0.0, 1.0 / c - 1.0) / sigma)[..., None]


def contact_residual_jacobians(
    states_i: np.ndarray,
    states_j: np.ndarray,
    length: float,
    width: float,
    sigma: float,
    angle: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """∂r/∂x_i and ∂r/∂x_j of :func:`contact_residual`, each ``(..., 1, 3)`` (zero outside the ellipse)."""
    dx, dy, c = _ellipse_offset(states_i, states_j, length, width, angle)
    # dr/dc = −1/(σ c²) and ∂c/∂along = dx/(length·c): together −dx/(σ c³ length)
    scale = np.where((c < 1.0) & (c > CONTACT_FLOOR), -1.0 / (np.maximum(c, CONTACT_FLOOR) ** 3 * sigma), 0.0)
    return _pair_gradient(scale * dx / length, scale * dy / width, angle)


def _pair_gradient(
    g_along: np.ndarray, g_across: np.ndarray, angle: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """``∂r/∂x_i``, ``∂r/∂x_j`` ``(..., 1, 3)`` of a residual of the pair's (along, across) offset from its
    gradients in those coordinates (turned back to x, y by ``angle``)."""
    hi = np.zeros(np.shape(g_along) + (1, 3))
    if angle is None:
        hi[..., 0, 0] = g_along
        hi[..., 0, 1] = g_across
    else:
        c, s = np.cos(angle), np.sin(angle)
        hi[..., 0, 0] = c * g_along - s * g_across
        hi[..., 0, 1] = s * g_along + c * g_across
    return hi, -hi


def close_range_residual(
    states_i: np.ndarray, states_j: np.ndarray, terms: tuple[float, ...], angle: np.ndarray | None = None
) -> np.ndarray:
    """A pair's close-range residuals ``(..., R)``: the proximity hinge (if its ellipse is set) and the
    contact barrier (if ``terms`` has its constants), stacked in that order. ``terms`` is
    :func:`stage_proximity`'s tuple ``(length, width, σ_p[, contact_length, contact_width, σ_c])``."""
    parts = []
    if terms[0] > 0.0 and terms[1] > 0.0:
        parts.append(proximity_residual(states_i, states_j, *terms[:3], angle))
    if len(terms) > 3:
        parts.append(contact_residual(states_i, states_j, *terms[3:6], angle))
    return parts[0] if len(parts) == 1 else np.concatenate(parts, axis=-1)


def close_range_residual_jacobians(
    states_i: np.ndarray, states_j: np.ndarray, terms: tuple[float, ...], angle: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """∂r/∂x_i and ∂r/∂x_j of :func:`close_range_residual`, each ``(..., R, 3)``."""
    parts = []
    if terms[0] > 0.0 and terms[1] > 0.0:
        parts.append(proximity_residual_jacobians(states_i, states_j, *terms[:3], angle))
    if len(terms) > 3:
        parts.append(contact_residual_jacobians(states_i, states_j, *terms[3:6], angle))
    if len(parts) == 1:
        return parts[0]
    return np.concatenate([p[0] for p in parts], axis=-2), np.concatenate([p[1] for p in parts], axis=-2)


def _edge_distance(y: np.ndarray, low: np.ndarray, high: np.ndarray, inset: float) -> tuple[np.ndarray, np.ndarray]:
    """The distance ``e`` of lateral offsets ``y`` to the nearer road edge (the limits ``low``/``high`` moved out by
    ``inset``) and ``∂e/∂y`` (+1 nearer the lower edge, −1 nearer the upper)."""
    below, above = y - low, high - y
    lower = below <= above
    return np.where(lower, below, above) + inset, np.where(lower, 1.0, -1.0)


def road_barrier_residual(
    y: np.ndarray, low: np.ndarray, high: np.ndarray, barrier: tuple[float, float, float, float]
) -> np.ndarray:
    """The road barrier ``max(0, w/e − 1)/σ_rb`` (module docstring) of lateral offsets ``y`` (any shape; the
    same shape back), ``barrier`` = ``(w, inset, σ_rb, δ)`` (:attr:`Game.road_barrier_terms`); below ``e = δ``
    its tangent at ``δ``."""
    width, inset, sigma, relax = barrier
    e = _edge_distance(y, low, high, inset)[0]
    clamped = np.maximum(e, relax)
    tangent = np.where(e < relax, width / (relax * relax * sigma) * (relax - e), 0.0)
    return np.maximum(0.0, width / clamped - 1.0) / sigma + tangent


def road_barrier_slope(
    y: np.ndarray, low: np.ndarray, high: np.ndarray, barrier: tuple[float, float, float, float]
) -> np.ndarray:
    """∂/∂y of :func:`road_barrier_residual` (zero where it is zero, constant below ``δ``)."""
    width, inset, sigma, relax = barrier
    e, de = _edge_distance(y, low, high, inset)
    clamped = np.maximum(e, relax)
    return np.where(e < width, -width * de / (clamped * clamped * sigma), 0.0)


def road_residual(
    states: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    sigma: float,
    frames: np.ndarray | None = None,
    barrier: tuple[float, float, float, float] | None = None,
) -> np.ndarray:
    """The road hinge ``(max(0, d_lo − d) + max(0, d − d_hi))/σ_road``, ``(..., 1)``, ``d`` the
    :func:`lateral_offset` (``p_y`` on the straight road), plus the road barrier
    (:func:`road_barrier_residual`) when ``barrier`` = ``(w, inset, σ_rb, δ)`` is given."""
    y = lateral_offset(states, frames)
    r = (np.maximum(0.0, low - y) + np.maximum(0.0, y - high)) / sigma
    if barrier is not None:
        r = r + road_barrier_residual(y, low, high, barrier)
    return r[..., None]


def road_residual_jacobian(
    states: np.ndarray,
    low: np.ndarray,
    high: np.ndarray,
    sigma: float,
    frames: np.ndarray | None = None,
    barrier: tuple[float, float, float, float] | None = None,
) -> np.ndarray:
    """∂r/∂x of :func:`road_residual`, ``(..., 1, 3)``."""
    y = lateral_offset(states, frames)
    h = np.zeros(y.shape + (1, 3))
    side = (np.where(y > high, 1.0, 0.0) - np.where(y < low, 1.0, 0.0)) / sigma
    if barrier is not None:
        side = side + road_barrier_slope(y, low, high, barrier)
    if frames is None:
        h[..., 0, 1] = side
    else:
        gx, gy = lateral_gradient(frames, y.shape)
        h[..., 0, 0] = side * gx
        h[..., 0, 1] = side * gy
    return h


def landmark_residual(states: np.ndarray, landmarks: np.ndarray, values: np.ndarray, std: np.ndarray) -> np.ndarray:
    r = sensors.range_bearing(states, landmarks) - values
    r[..., 1] = wrap_angle(r[..., 1])
    return r / std


def relative_residual(observers: np.ndarray, targets: np.ndarray, values: np.ndarray, std: np.ndarray) -> np.ndarray:
    return (sensors.relative_position(observers, targets) - values) / std


# --- objectives -------------------------------------------------------------------


def _unary_residuals(i: int, states: np.ndarray, controls: np.ndarray, game: Game) -> list[np.ndarray]:
    x, u = states[i], controls[i]
    parts = []
    if not game.fixed_initial(i):
        parts.append(initial_residual(x[0], game.initial_states[i], game.initial_std[i]))
    frames = None if game.road_frames is None else game.road_frames[i]
    ref = None if game.control_ref is None else game.control_ref[i]
    parts.append(lane_residual(x, game.lane_targets[i], game.sigma_lane[i], frames))
    parts.append(heading_residual(x, game.sigma_heading[i], frames))
    if game.speed_channel:
        yaw, v = u[..., 0], u[..., 1]
        parts.append(control_residual(yaw, game.sigma_control[i], ref))
        parts.append(speed_residual(v, game.speed[i], game.sigma_speed))
        parts.append(acceleration_residual(v, game.initial_speed[i], game.dt, game.sigma_accel))
        parts.append(dynamics_residual(x[:-1], yaw, x[1:], v, game.dt, game.sigma_dynamics))
    else:
        parts.append(control_residual(u, game.sigma_control[i], ref))
        parts.append(dynamics_residual(x[:-1], u, x[1:], game.speed[i], game.dt, game.sigma_dynamics))
    if game.road:
        parts.append(
            road_residual(x, game.road_low[i], game.road_high[i], game.sigma_road, frames, game.road_barrier_terms)
        )
    return parts


def _proximity(i: int, j: int, states_i: np.ndarray, states_j: np.ndarray, game: Game) -> np.ndarray:
    angle = None if game.road_frames is None else pair_angle(game.road_frames[i], game.road_frames[j])
    return proximity_residual(
        states_i, states_j, game.proximity_length, game.proximity_width, game.sigma_proximity, angle
    )


def _contact(i: int, j: int, states_i: np.ndarray, states_j: np.ndarray, game: Game) -> np.ndarray:
    angle = None if game.road_frames is None else pair_angle(game.road_frames[i], game.road_frames[j])
    return contact_residual(states_i, states_j, game.contact_length, game.contact_width, game.sigma_contact, angle)


def _pair_residuals(
    i: int, j: int, states: np.ndarray, game: Game, measurements: Measurements | None
) -> list[np.ndarray]:
    parts = []
    if game.interactions:
        parts.append(interaction_residual(states[i], states[j], game.sigma_interaction))
    if game.proximity:
        parts.append(_proximity(i, j, states[i], states[j], game))
    if game.contact:
        parts.append(_contact(i, j, states[i], states[j], game))
    if measurements is not None:
        rel = measurements.relative_returns
        mask = ((rel.observer == i) & (rel.target == j)) | ((rel.observer == j) & (rel.target == i))
        if np.any(mask):
            r = rel.select(mask)
            parts.append(relative_residual(states[r.observer, r.step], states[r.target, r.step], r.values, r.std))
    return parts


def _landmark_residuals(
    i: int, states: np.ndarray, landmarks: np.ndarray | None, measurements: Measurements | None
) -> list[np.ndarray]:
    if measurements is None or landmarks is None:
        return []
    lm = measurements.landmark_returns
    mask = lm.observer == i
    if not np.any(mask):
        return []
    r = lm.select(mask)
    return [landmark_residual(states[i, r.step], landmarks[r.landmark], r.values, r.std)]


def _odometry_residuals(i: int, controls: np.ndarray, measurements: Measurements | None) -> list[np.ndarray]:
    if measurements is None:
        return []
    od = measurements.odometry
    mask = od.observer == i
    if not np.any(mask):
        return []
    r = od.select(mask)
    u = controls[i, r.step]
    return [odometry_residual(u if u.ndim == 1 else u[..., 0], r.values, r.std)]


def _flat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate([p.reshape(-1) for p in parts]) if parts else np.zeros(0)


def player_residuals(
    i: int,
    states: np.ndarray,
    controls: np.ndarray,
    game: Game,
    landmarks: np.ndarray | None = None,
    measurements: Measurements | None = None,
) -> np.ndarray:
    """Whitened residuals of player ``i``'s objective ``L^i``; their squared norm is its cost.

    ``states`` ``(N, K+1, 3)``, ``controls`` ``(N, K)``. With ``measurements`` (and the
    ``landmarks`` they refer to) this is the estimation game's objective: player ``i``
    also owns its landmark and odometry returns and the inter-vehicle returns it shares with others.
    """
    parts = _unary_residuals(i, states, controls, game)
    parts += _landmark_residuals(i, states, landmarks, measurements)
    parts += _odometry_residuals(i, controls, measurements)
    for j in range(game.n_players):
        if j != i:
            parts += _pair_residuals(i, j, states, game, measurements)
    return _flat(parts)


def player_cost(i: int, states: np.ndarray, controls: np.ndarray, game: Game, **kwargs) -> float:
    """Player ``i``'s cost ``‖player_residuals(i, …)‖²``."""
    r = player_residuals(i, states, controls, game, **kwargs)
    return float(r @ r)


def potential_residuals(
    states: np.ndarray,
    controls: np.ndarray,
    game: Game,
    landmarks: np.ndarray | None = None,
    measurements: Measurements | None = None,
) -> np.ndarray:
    """Whitened residuals of the potential ``p``: every unary term, each pairwise term once."""
    parts: list[np.ndarray] = []
    for i in range(game.n_players):
        parts += _unary_residuals(i, states, controls, game)
        parts += _landmark_residuals(i, states, landmarks, measurements)
        parts += _odometry_residuals(i, controls, measurements)
        for j in range(i + 1, game.n_players):
            parts += _pair_residuals(i, j, states, game, measurements)
    return _flat(parts)


def potential(states: np.ndarray, controls: np.ndarray, game: Game, **kwargs) -> float:
    """The potential ``p = Σ_i C^i + Σ_{i<j} C^{ij}`` (squared norm of :func:`potential_residuals`)."""
    r = potential_residuals(states, controls, game, **kwargs)
    return float(r @ r)


def _sum_squares(parts: list[np.ndarray]) -> float:
    return float(sum(float(np.vdot(p, p)) for p in parts))


def _measurement_residuals(
    owns: Callable[[np.ndarray], np.ndarray],
    states: np.ndarray,
    controls: np.ndarray,
    landmarks: np.ndarray | None,
    measurements: Measurements | None,
    relative: np.ndarray | None,
) -> list[np.ndarray]:
    """The landmark and odometry returns whose observers ``owns`` (a mask of an observer array) and
    the inter-vehicle returns selected by the mask ``relative``, each type in one array call."""
    if measurements is None:
        return []
    parts = []
    lm = measurements.landmark_returns
    if landmarks is not None:
        r = lm.select(owns(lm.observer))
        if len(r):
            parts.append(landmark_residual(states[r.observer, r.step], landmarks[r.landmark], r.values, r.std))
    od = measurements.odometry.select(owns(measurements.odometry.observer))
    if len(od):
        u = controls[od.observer, od.step]
        parts.append(odometry_residual(u if u.ndim == 1 else u[..., 0], od.values, od.std))
    rel = measurements.relative_returns.select(relative)
    if len(rel):
        parts.append(
            relative_residual(states[rel.observer, rel.step], states[rel.target, rel.step], rel.values, rel.std)
        )
    return parts


def _pair_terms(a: np.ndarray, b: np.ndarray, states: np.ndarray, game: Game) -> list[np.ndarray]:
    """The interaction, proximity and contact residuals of the pairs ``(a[m], b[m])``, all pairs in one call."""
    if not len(a):
        return []
    parts = []
    if game.interactions:
        parts.append(interaction_residual(states[a], states[b], game.sigma_interaction))
    angle = None if game.road_frames is None else pair_angle(game.road_frames[a], game.road_frames[b])
    if game.proximity:
        parts.append(
            proximity_residual(
                states[a], states[b], game.proximity_length, game.proximity_width, game.sigma_proximity, angle
            )
        )
    if game.contact:
        parts.append(
            contact_residual(states[a], states[b], game.contact_length, game.contact_width, game.sigma_contact, angle)
        )
    return parts


def potential_value(
    states: np.ndarray,
    controls: np.ndarray,
    game: Game,
    landmarks: np.ndarray | None = None,
    measurements: Measurements | None = None,
) -> float:
    """:func:`potential`, equal to it to round-off, with each pair term and each return type evaluated
    for every pair (return) in one array call instead of a Python loop over pairs: the objective the
    solvers evaluate after each step (at N = 16, 120 pairs, several times faster)."""
    n = game.n_players
    parts: list[np.ndarray] = []
    for i in range(n):
        parts += _unary_residuals(i, states, controls, game)
    parts += _pair_terms(*_pairs(n), states, game)
    if measurements is not None:
        rel = measurements.relative_returns

        def owns(observer):
            return (observer >= 0) & (observer < n)

        mask = (rel.observer != rel.target) & owns(rel.observer) & owns(rel.target)
        parts += _measurement_residuals(owns, states, controls, landmarks, measurements, mask)
    return _sum_squares(parts)


def player_cost_value(
    i: int,
    states: np.ndarray,
    controls: np.ndarray,
    game: Game,
    landmarks: np.ndarray | None = None,
    measurements: Measurements | None = None,
) -> float:
    """:func:`player_cost`, equal to it to round-off, with player ``i``'s pair terms and returns
    evaluated in one array call per term type (as :func:`potential_value`)."""
    n = game.n_players
    parts = _unary_residuals(i, states, controls, game)
    others = np.array([j for j in range(n) if j != i], dtype=np.int64)
    parts += _pair_terms(np.full(len(others), i), others, states, game)
    if measurements is not None:
        rel = measurements.relative_returns
        o_i, t_i = rel.observer == i, rel.target == i
        mask = (o_i & (rel.target >= 0) & (rel.target < n)) ^ (t_i & (rel.observer >= 0) & (rel.observer < n))
        parts += _measurement_residuals(lambda observer: observer == i, states, controls, landmarks, measurements, mask)
    return _sum_squares(parts)


_PAIRS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    pairs = _PAIRS.get(n)
    if pairs is None:
        pairs = _PAIRS[n] = np.triu_indices(n, 1)
    return pairs


def stage_costs(
    states_k: np.ndarray,
    controls_prev: np.ndarray,
    k: int,
    game: Game,
    *,
    speeds_before: np.ndarray | None = None,
    active: np.ndarray | None = None,
) -> np.ndarray:
    """Each player's stage cost ``(N,)`` on reaching states ``x_k`` ``(N, 3)`` with ``u_{k-1}``.

    Lane tracking, heading and control effort (and the road term, if on) plus the interaction
    (and proximity, if on) with every other player. The dynamics term is left out: the
    simulator satisfies it by construction (process noise is the world's, not the player's). The RL
    reward (:mod:`gtpslam_env.reward`) charges a bounded transform of it. :func:`stage_costs_at` is
    the same over leading batch axes. ``active`` ``(N,)``: as :func:`stage_costs_at`'s.

    The speed channel: ``controls_prev`` ``(N, 2)`` is ``(ω_{k−1}, v_{k−1})`` and the cost adds the speed
    tracking :func:`speed_residual` of ``v_{k−1}`` and the acceleration :func:`acceleration_residual` from
    ``speeds_before`` ``(N,)``, the speeds over the step before (``v_{k−2}``; default, and at ``k = 1``,
    ``Game.initial_speed``).
    """
    controls_prev = np.asarray(controls_prev, dtype=float)
    yaw = controls_prev[..., 0] if game.speed_channel else controls_prev
    cost = stage_costs_at(
        states_k,
        yaw,
        game.lane_targets[:, k],
        game.sigma_lane,
        game.sigma_heading,
        game.sigma_control,
        game.sigma_interaction if game.interactions else None,
        active,
        road=stage_road(game, k),
        proximity=stage_proximity(game),
        **stage_frames(game, k),
    )
    if game.speed_channel:
        v = controls_prev[..., 1]
        before = game.initial_speed if speeds_before is None or k <= 1 else speeds_before
        speed = speed_residual(v, game.speed, game.sigma_speed)[..., 0]
        accel = acceleration_residual(v[:, None], before, game.dt, game.sigma_accel)[:, 0, 0]
        cost = cost + speed**2 + accel**2
    return cost


def stage_frames(game: Game, k: int) -> dict[str, np.ndarray]:
    """The road frames' arguments of :func:`stage_costs_at` at step ``k`` (empty on the straight road):
    the frames of ``x_k`` and the lane-keeping yaw rate of ``u_{k−1}``."""
    if not game.curved:
        return {}
    return {"frames": game.road_frames[:, k], "control_ref": game.control_ref[:, max(k - 1, 0)]}


def road_tuple(game: Game, low: np.ndarray, high: np.ndarray) -> tuple:
    """The road term's tuple of the limits ``low``/``high`` (any selection of ``road_low``/``road_high``):
    ``(low, high, σ_road)``, followed by the barrier's ``(w, inset, σ_rb, δ)`` when it is on. The ``road``
    argument of :func:`stage_costs_at`, the LQ approximation and the feedback drivers; :func:`road_parts`
    splits it back."""
    barrier = game.road_barrier_terms
    return (low, high, game.sigma_road) if barrier is None else (low, high, game.sigma_road, *barrier)


def road_parts(road: tuple) -> tuple[np.ndarray, np.ndarray, float, tuple[float, float, float, float] | None]:
    """``(low, high, σ_road, barrier)`` of a :func:`road_tuple` (``barrier`` ``None`` if off), the arguments of
    :func:`road_residual` after the states (and before/after its ``frames``)."""
    return road[0], road[1], road[2], (tuple(road[3:7]) if len(road) > 3 else None)


def stage_road(game: Game, k: int) -> tuple | None:
    """The road term's arguments of :func:`stage_costs_at` at step ``k`` (``None`` if it is off): the
    :func:`road_tuple` of the step's limits."""
    return road_tuple(game, game.road_low[:, k], game.road_high[:, k]) if game.road else None


def stage_proximity(game: Game) -> tuple[float, ...] | None:
    """The close-range terms' constants, the ``proximity`` argument of :func:`stage_costs_at`, the LQ
    approximation and the feedback drivers (``None`` if both are off): ``(length, width, σ_p)`` of the
    proximity hinge (``(0, 0, σ_p)`` if it is off), followed by ``(contact_length, contact_width, σ_c)``
    when the contact barrier is on. :func:`close_range_residual` takes it."""
    if not (game.proximity or game.contact):
        return None
    hinge = (game.proximity_length, game.proximity_width, game.sigma_proximity) if game.proximity else (0.0, 0.0, 1.0)
    if not game.contact:
        return hinge
    return (*hinge, game.contact_length, game.contact_width, game.sigma_contact)


def stage_costs_at(
    states_k: np.ndarray,
    controls_prev: np.ndarray,
    lane_y: np.ndarray,
    sigma_lane: np.ndarray,
    sigma_heading: np.ndarray,
    sigma_control: np.ndarray,
    sigma_interaction: float | None,
    active: np.ndarray | None = None,
    *,
    road: tuple | None = None,
    proximity: tuple[float, float, float] | None = None,
    frames: np.ndarray | None = None,
    control_ref: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`stage_costs` over leading axes: states ``(..., N, 3)``, controls, lane targets y and
    the σ's ``(..., N)``; ``sigma_interaction`` ``None``: no interaction terms. ``active``
    ``(..., N)`` (``None``: all): players still in the game; the others' costs are NaN and they
    take no part in anyone's interaction term. ``road``: the road term's :func:`road_tuple`
    ``(low, high, σ_road[, w, inset, σ_rb, δ])`` (``low``/``high`` ``(..., N)``), ``None`` if off;
    ``proximity``: the close-range terms' constants
    (:func:`stage_proximity`: the proximity hinge's and, if on, the contact barrier's), ``None`` if
    off (they apply with the interaction terms only). ``frames``
    ``(..., N, 3)`` and ``control_ref`` ``(..., N)``: the road frames of a curved road
    (:func:`stage_frames`; ``None``: the straight road)."""
    lane = lane_residual(states_k, lane_y, sigma_lane, frames)[..., 0]
    heading = heading_residual(states_k, sigma_heading, frames)[..., 0]
    effort = control_residual(controls_prev, sigma_control, control_ref)[..., 0]
    cost = lane**2 + heading**2 + effort**2
    n = states_k.shape[-2]
    if road is not None:
        low, high, sigma_road, barrier = road_parts(road)
        cost = cost + road_residual(states_k, low, high, sigma_road, frames, barrier)[..., 0] ** 2
    if sigma_interaction is not None and n > 1:
        i, j = _pairs(n)  # each pair once (1/d is symmetric, exactly), then every player's row summed in order
        b2 = interaction_residual(states_k[..., i, :], states_k[..., j, :], sigma_interaction)[..., 0] ** 2
        if proximity is not None:
            angle = None if frames is None else pair_angle(frames[..., i, :], frames[..., j, :])
            close = close_range_residual(states_k[..., i, :], states_k[..., j, :], proximity, angle)
            b2 = b2 + (close[..., 0] ** 2 if close.shape[-1] == 1 else np.sum(close**2, axis=-1))
        if active is not None:
            b2 = np.where(active[..., i] & active[..., j], b2, 0.0)
        rows = np.zeros(states_k.shape[:-1] + (n,))
        rows[..., i, j] = b2
        rows[..., j, i] = b2
        cost = cost + rows.sum(axis=-1)
    if active is not None:
        cost = np.where(active, cost, np.nan)
    return cost


def straight_stage_costs_loop(
    states_k: np.ndarray,
    controls_prev: np.ndarray,
    lane_y: np.ndarray,
    sigma_lane: np.ndarray,
    sigma_heading: np.ndarray,
    sigma_control: np.ndarray,
    sigma_interaction: float,
    active: np.ndarray,
) -> np.ndarray:
    """:func:`stage_costs_at` of one world as loops, for its simplest (the default) game only: the straight
    road without the road and close-range terms. States ``(N, 3)``; controls, lane targets, the σ's
    and ``active`` ``(N,)``; ``sigma_interaction`` ``nan``: no interaction terms. Compiled as
    :data:`STRAIGHT_STAGE_COSTS_KERNEL` (the simulator's hot path; every other game takes
    :func:`stage_costs_at`); a test holds the two equal."""
    n = states_k.shape[0]
    cost = np.empty(n)
    two_pi = 2.0 * np.pi
    for i in range(n):
        lane = (states_k[i, 1] - lane_y[i]) / sigma_lane[i]
        shifted = states_k[i, 2] + np.pi  # angles.wrap_angle; the modulo only off [0, 2π), where it is the identity
        heading = ((shifted if 0.0 <= shifted < two_pi else shifted % two_pi) - np.pi) / sigma_heading[i]
        effort = controls_prev[i] / sigma_control[i]
        cost[i] = lane * lane + heading * heading + effort * effort
    if not np.isnan(sigma_interaction) and n > 1:
        pair = np.zeros((n, n))  # each pair's (1/(d σ_b))² once (it is symmetric), then every row summed in order
        for i in range(n):
            for j in range(i + 1, n):
                if active[i] and active[j]:
                    d = math.hypot(states_k[i, 0] - states_k[j, 0], states_k[i, 1] - states_k[j, 1]) * sigma_interaction
                    b = 1.0 / d if d != 0.0 else np.inf  # NumPy's 1/0 (numba's Python semantics would raise)
                    pair[i, j] = pair[j, i] = b * b
        for i in range(n):
            total = 0.0
            for j in range(n):
                total += pair[i, j]
            cost[i] += total
    for i in range(n):
        if not active[i]:
            cost[i] = np.nan
    return cost


STRAIGHT_STAGE_COSTS_KERNEL = jit.kernel(straight_stage_costs_loop)


def __getattr__(name: str):
    # the class was named Observations before 0.2; plugins that import that name keep working
    if name == "Observations":
        import warnings

        warnings.warn(
            "gtpslam_env.game.Observations is now gtpslam_env.game.Measurements (the sensors' returns, "
            "not the RL observation); the old name goes in a later release",
            DeprecationWarning,
            stacklevel=2,
        )
        return Measurements
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
