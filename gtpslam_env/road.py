"""The road description: the one place that says where the road is.

A road is a reference line with an arc length ``s`` along it and a lateral offset ``d``
across it (positive to the left of the driving direction). Lane ``i``'s centre is at
``d = i · lane_width`` (lane 0 is the reference line), so a lane target is an offset, and the
road's edges are offsets too. Two roads:

- :class:`StraightRoad`: the line ``y = 0`` along +x (``s = x``, ``d = y``); with ``ramp_end`` lane 0
  is an on-ramp that ends there. The paper's road, and every scenario's but ``ring``.
- :class:`RingRoad`: a closed circle of reference radius ``R`` (lane 0's centre) driven
  counter-clockwise, centred at ``(0, R)`` so that ``s = 0`` is the origin heading +x (where the
  straight road starts too). Lanes are concentric circles of radius ``R − d``, inside lane 0.

Everything that reads a position along or across the road goes through these methods: the
off-road test (:meth:`off_road`), progress (:meth:`progress`), landmark placement and start poses
(:meth:`pose_at`), the game's road frames (:func:`road_frames`: the lane, heading, effort,
road-limit and proximity terms of :mod:`gtpslam_env.game` on a curved road) and the rendering
(:mod:`gtpslam_env.highway.road`).

Road frames. On a curved road the game charges each driver's residuals in a *frame*: a pose
``(o_x, o_y, ψ)`` per driver and step, on the reference line where the driver is planned to be
at that step (its start plus its speed times the time, along its planned lane), with ``ψ`` the
heading a lane-keeping car has there. The lane term is then ``(n·(p − o) − d_target)/σ_lane``
(``n = (−sin ψ, cos ψ)``), the heading term ``wrap(θ − ψ)/σ_heading`` and the effort term
``(u − u_ref)/σ_control`` with ``u_ref`` the yaw rate that keeps the lane: all affine in the state
(linear GTSAM factors, exact LQ). The frames are consistent with the forward-Euler dynamics
(:mod:`gtpslam_env.dynamics`): a car in lane ``d`` whose yaw rate is ``u_ref = (2/dt)·asin(v·dt /
(2(R − d)))`` visits points on the circle of radius ``R − d``, and its heading there leads the
tangent by ``u_ref·dt/2`` (it steers along the chord to the next point); that is the frame's
``ψ``, so lane keeping has zero heading and effort
residuals and a lane residual of ``d·(cos(u_ref·dt/2) − 1)`` (3 mm at 8 m, R = 120 m, 30 m/s). The
straight road has no frames (``None``): its game is the paper's, term for term.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gtpslam_env.angles import wrap_angle


@dataclass(frozen=True)
class StraightRoad:
    """The straight road along +x: lane centres, edges and, for an on-ramp, where lane 0 ends.

    ``ramp_end`` (``None``: no ramp): lane 0 exists only for ``x <= ramp_end``; beyond it the
    road's lower edge is lane 1's. The off-road test (:meth:`off_road`) is the simulator's.
    """

    lane_centers: np.ndarray  # (lanes,) lateral offset (= y) of each lane centre [m]
    lane_width: float
    ramp_end: float | None = None

    kind = "straight"
    closed = False

    @property
    def edges(self) -> tuple[float, float]:
        """``(d_min, d_max)`` [m] of the widest stretch (here ``y``)."""
        half = self.lane_width / 2
        return float(self.lane_centers[0] - half), float(self.lane_centers[-1] + half)

    def lower_edge(self, s: np.ndarray) -> np.ndarray:
        """The road's lowest offset [m] at each arc length ``s`` (= x): lane 0's edge, or lane 1's beyond a ramp."""
        lo = self.edges[0]
        s = np.asarray(s, dtype=float)
        if self.ramp_end is None:
            return np.full(s.shape, lo)
        return np.where(s > self.ramp_end, lo + self.lane_width, lo)

    def frenet(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and lateral offset ``(s, d)`` of points ``(..., ≥2)``: ``(x, y)``."""
        points = np.asarray(points, dtype=float)
        return points[..., 0].copy(), points[..., 1].copy()

    def pose_at(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The pose ``(..., 3)`` at arc length ``s`` and offset ``d``, heading along the road."""
        s, d = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(d, dtype=float))
        return np.stack([s, d, np.zeros(s.shape)], axis=-1)

    def curvature(self, d: np.ndarray | float = 0.0) -> np.ndarray:
        """The curvature [1/m] of the line at offset ``d``: 0."""
        return np.zeros(np.shape(d))

    def off_road(self, states: np.ndarray) -> np.ndarray:
        """Whether each state's centre ``(..., 3)`` is beyond a road edge: ``(...)`` bool."""
        lo, hi = self.edges
        y = states[..., 1]
        off = (y < lo) | (y > hi)
        if self.ramp_end is not None:
            off |= (states[..., 0] > self.ramp_end) & (y < lo + self.lane_width)
        return off

    def progress(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        """The distance ``(...)`` [m] gained along the road from states ``before`` to ``after`` ``(..., ≥2)``."""
        return np.asarray(after, dtype=float)[..., 0] - np.asarray(before, dtype=float)[..., 0]


@dataclass(frozen=True)
class RingRoad:
    """A closed ring road: reference circle of radius ``radius`` (lane 0's centre), centre ``(0, radius)``,
    driven counter-clockwise; lane ``i`` is the circle of radius ``radius − lane_centers[i]``.

    ``s`` is the arc length along the reference circle from the origin, in ``[0, 2π·radius)``
    (:meth:`frenet`); ``d = radius − ‖p − centre‖``.
    """

    radius: float  # [m] of the reference line (lane 0's centre)
    lane_centers: np.ndarray  # (lanes,) lateral offset of each lane centre [m], toward the centre
    lane_width: float

    kind = "ring"
    closed = True
    ramp_end = None

    def __post_init__(self) -> None:
        inner = self.radius - float(self.lane_centers[-1]) - self.lane_width / 2
        if not inner > 0.0:
            raise ValueError(
                f"a ring of radius {self.radius} m cannot hold lanes up to offset {self.lane_centers[-1]} m"
            )

    @property
    def center(self) -> np.ndarray:
        return np.array([0.0, self.radius])

    @property
    def length(self) -> float:
        """One lap of the reference line [m]."""
        return 2.0 * np.pi * self.radius

    @property
    def edges(self) -> tuple[float, float]:
        """``(d_min, d_max)`` [m]: the outer and inner edges' offsets."""
        half = self.lane_width / 2
        return float(self.lane_centers[0] - half), float(self.lane_centers[-1] + half)

    def lower_edge(self, s: np.ndarray) -> np.ndarray:
        """The road's lowest offset [m] at each arc length ``s`` (the outer edge: no ramp)."""
        return np.full(np.shape(s), self.edges[0])

    def _angle(self, points: np.ndarray) -> np.ndarray:
        """The polar angle around the centre, with ``s = radius · (angle + π/2)``."""
        p = np.asarray(points, dtype=float)
        return np.arctan2(p[..., 1] - self.radius, p[..., 0])

    def frenet(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length ``s`` in ``[0, length)`` and lateral offset ``d`` of points ``(..., ≥2)``."""
        p = np.asarray(points, dtype=float)
        s = np.mod(self.radius * (self._angle(p) + np.pi / 2), self.length)
        d = self.radius - np.hypot(p[..., 0], p[..., 1] - self.radius)
        return s, d

    def pose_at(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """The pose ``(..., 3)`` at arc length ``s`` and offset ``d``, heading along the tangent (wrapped)."""
        s, d = np.broadcast_arrays(np.asarray(s, dtype=float), np.asarray(d, dtype=float))
        phi = s / self.radius - np.pi / 2
        r = self.radius - d
        return np.stack([r * np.cos(phi), self.radius + r * np.sin(phi), wrap_angle(s / self.radius)], axis=-1)

    def curvature(self, d: np.ndarray | float = 0.0) -> np.ndarray:
        """The curvature [1/m] of the lane circle at offset ``d``: ``1/(radius − d)``."""
        return 1.0 / (self.radius - np.asarray(d, dtype=float))

    def off_road(self, states: np.ndarray) -> np.ndarray:
        """Whether each state's centre ``(..., 3)`` is beyond a road edge: ``(...)`` bool."""
        lo, hi = self.edges
        _, d = self.frenet(states)
        return (d < lo) | (d > hi)

    def progress(self, before: np.ndarray, after: np.ndarray) -> np.ndarray:
        """The distance ``(...)`` [m] gained along the reference line from ``before`` to ``after``
        (less than half a lap apart)."""
        return self.radius * wrap_angle(self._angle(after) - self._angle(before))

    def lane_yaw_rate(self, d: np.ndarray, speed: np.ndarray, dt: float) -> np.ndarray:
        """The yaw rate [rad/s] whose forward-Euler steps of ``speed·dt`` stay on the lane circle at offset ``d``."""
        r = self.radius - np.asarray(d, dtype=float)
        return 2.0 / dt * np.arcsin(np.asarray(speed, dtype=float) * dt / (2.0 * r))


Road = StraightRoad | RingRoad


def lane_error(
    road: Road, states: np.ndarray, speed: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What a lane keeper reads of states ``(..., 3)`` at speeds ``(...)``: the lateral offset ``d``, the
    heading error against a lane-keeping car at the same place (the tangent there plus the Euler
    chord's lead, wrapped) and that car's yaw rate (the feed-forward): straight road ``(p_y, wrap(θ), 0)``."""
    states = np.asarray(states, dtype=float)
    if isinstance(road, StraightRoad):
        return states[..., 1], wrap_angle(states[..., 2]), np.zeros(states.shape[:-1])
    s, d = road.frenet(states)
    u_ff = road.lane_yaw_rate(d, speed, dt)
    psi = road.pose_at(s, d)[..., 2] + u_ff * dt / 2.0
    return d, wrap_angle(states[..., 2] - psi), u_ff


def road_frames(
    road: Road, start_s: np.ndarray, lane_offsets: np.ndarray, speeds: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray] | tuple[None, None]:
    """Each driver's road frames ``(N, K+1, 3)`` and lane-keeping yaw rates ``(N, K)`` (module docstring).

    ``start_s`` ``(N,)`` the drivers' start arc lengths, ``lane_offsets`` ``(N, K+1)`` their planned
    lanes' offsets at each step, ``speeds`` ``(N,)``. The straight road has none: ``(None, None)``.
    """
    if isinstance(road, StraightRoad):
        return None, None
    lanes = np.asarray(lane_offsets, dtype=float)
    u_ref = road.lane_yaw_rate(lanes[:, :-1], np.asarray(speeds, dtype=float)[:, None], dt)  # (N, K)
    lead = np.concatenate([u_ref, u_ref[:, -1:]], axis=1) * dt / 2.0  # (N, K+1): the Euler chord's heading lead
    angle = np.asarray(start_s, dtype=float)[:, None] / road.radius + np.concatenate(
        [np.zeros((lanes.shape[0], 1)), np.cumsum(u_ref * dt, axis=1)], axis=1
    )
    poses = road.pose_at(angle * road.radius, np.zeros_like(angle))
    poses[..., 2] = wrap_angle(angle + lead)
    return poses, u_ref


def lane_start_states(
    road: Road, start_s: np.ndarray, offsets: np.ndarray, speeds: np.ndarray, dt: float
) -> np.ndarray:
    """Start states ``(N, 3)`` at arc lengths ``start_s`` in lanes at ``offsets``: on the lane,
    heading as a lane-keeping car there (straight road: ``(s, d, 0)``; ring: the tangent plus the
    Euler chord's lead)."""
    states = road.pose_at(start_s, offsets)
    if isinstance(road, RingRoad):
        states[..., 2] = wrap_angle(states[..., 2] + road.lane_yaw_rate(offsets, speeds, dt) * dt / 2.0)
    return states
