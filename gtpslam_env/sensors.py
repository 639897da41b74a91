"""Sensor models: landmark lidar h and inter-vehicle position h̄, with Jacobians.

``h(x, ℓ) = (‖ℓ − p‖, wrap(atan2(Δy, Δx) − θ))`` is a range-bearing return of landmark
``ℓ`` seen from state ``x = (px, py, θ)``; ``h̄(x_i, x_j) = R(θ_i)ᵀ (p_j − p_i)`` is
vehicle ``j``'s planar position in vehicle ``i``'s frame. The simulator, the
estimators and the tests call these functions and nothing else.

The compiled sensing of one world (the ``fast`` extra, :mod:`gtpslam_env.jit`):
:func:`landmark_returns_loop` and :func:`vehicle_returns_loop` are h and h̄ with the noise, the
field of view, the sensing range and the finished vehicles of
:func:`gtpslam_env.batch.landmark_returns` and :func:`gtpslam_env.batch.vehicle_returns`, written as
loops over one world's ``(N, 3)`` states; :data:`LANDMARK_RETURNS_KERNEL` and
:data:`VEHICLE_RETURNS_KERNEL` are them compiled (``None`` without numba or with ``GTPSLAM_JIT=0``,
and the simulator then calls the NumPy kernels). The NumPy functions stay the reference: a test holds
the loops equal to them on many random worlds, edge cases included. The noise is an input, drawn
outside (the random streams do not change).
"""

from __future__ import annotations

import math

import numpy as np

from gtpslam_env import jit
from gtpslam_env.angles import wrap_angle

LANDMARK_MEASUREMENT_DIM = 2  # (range [m], bearing [rad])
RELATIVE_MEASUREMENT_DIM = 2  # (x, y) in the observer's frame [m]


def range_bearing(states: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """Range and bearing ``(..., 2)`` of landmarks ``(..., 2)`` from states ``(..., 3)``.

    Shapes broadcast: states ``(N, 1, 3)`` against landmarks ``(L, 2)`` give ``(N, L, 2)``.
    """
    states = np.asarray(states, dtype=float)
    landmarks = np.asarray(landmarks, dtype=float)
    dx = landmarks[..., 0] - states[..., 0]
    dy = landmarks[..., 1] - states[..., 1]
    out = np.empty(dx.shape + (2,))  # dx and dy broadcast alike
    out[..., 0] = np.hypot(dx, dy)
    out[..., 1] = wrap_angle(np.arctan2(dy, dx) - states[..., 2])
    return out


def range_bearing_jacobians(states: np.ndarray, landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`range_bearing`: ``∂h/∂x`` ``(..., 2, 3)`` and ``∂h/∂ℓ`` ``(..., 2, 2)``."""
    states = np.asarray(states, dtype=float)
    landmarks = np.asarray(landmarks, dtype=float)
    dx = landmarks[..., 0] - states[..., 0]
    dy = landmarks[..., 1] - states[..., 1]
    r2 = dx * dx + dy * dy
    r = np.sqrt(r2)
    shape = dx.shape
    hx = np.zeros(shape + (2, 3))
    hl = np.zeros(shape + (2, 2))
    hl[..., 0, 0] = dx / r
    hl[..., 0, 1] = dy / r
    hl[..., 1, 0] = -dy / r2
    hl[..., 1, 1] = dx / r2
    hx[..., :, :2] = -hl
    hx[..., 1, 2] = -1.0
    return hx, hl


def landmark_from_range_bearing(states: np.ndarray, returns: np.ndarray) -> np.ndarray:
    """The landmark position ``(..., 2)`` that a (range, bearing) return places: the inverse of h."""
    states = np.asarray(states, dtype=float)
    returns = np.asarray(returns, dtype=float)
    angle = states[..., 2] + returns[..., 1]
    return np.stack(
        [states[..., 0] + returns[..., 0] * np.cos(angle), states[..., 1] + returns[..., 0] * np.sin(angle)], axis=-1
    )


def position_from_relative(observers: np.ndarray, returns: np.ndarray) -> np.ndarray:
    """The world position ``(..., 2)`` that an inter-vehicle return places: the inverse of h̄."""
    observers = np.asarray(observers, dtype=float)
    returns = np.asarray(returns, dtype=float)
    c = np.cos(observers[..., 2])
    s = np.sin(observers[..., 2])
    return np.stack(
        [observers[..., 0] + c * returns[..., 0] - s * returns[..., 1],
         observers[..., 1] + s * returns[..., 0] + c * returns[..., 1]],
        axis=-1,
    )  # fmt: skip


def relative_position(observers: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Targets' planar positions ``(..., 2)`` in the observers' frames: ``R(θ_i)ᵀ (p_j − p_i)``."""
    observers = np.asarray(observers, dtype=float)
    targets = np.asarray(targets, dtype=float)
    dx = targets[..., 0] - observers[..., 0]
    dy = targets[..., 1] - observers[..., 1]
    c = np.cos(observers[..., 2])
    s = np.sin(observers[..., 2])
    out = np.empty((dx.shape if dx.shape == c.shape else np.broadcast(dx, c).shape) + (2,))
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    return out


def relative_position_jacobians(observers: np.ndarray, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`relative_position`: w.r.t. the observer and the target, each ``(..., 2, 3)``."""
    observers = np.asarray(observers, dtype=float)
    targets = np.asarray(targets, dtype=float)
    z = relative_position(observers, targets)
    c = np.cos(observers[..., 2])
    s = np.sin(observers[..., 2])
    shape = z.shape[:-1]
    ht = np.zeros(shape + (2, 3))
    ht[..., 0, 0] = c
    ht[..., 0, 1] = s
    ht[..., 1, 0] = -s
    ht[..., 1, 1] = c
    ho = np.zeros(shape + (2, 3))
    ho[..., :, :2] = -ht[..., :, :2]
    ho[..., 0, 2] = z[..., 1]
    ho[..., 1, 2] = -z[..., 0]
    return ho, ht


def in_view(
    ranges: np.ndarray,
    bearings: np.ndarray,
    sensing_range: float | None,
    field_of_view: float | None,
) -> np.ndarray:
    """Mask of returns inside the sensing range and the (centred) field of view [rad]."""
    if field_of_view is None:
        if sensing_range is None:
            return np.ones(np.shape(ranges), dtype=bool)
        return np.asarray(ranges) <= sensing_range
    mask = np.abs(np.asarray(bearings)) <= 0.5 * field_of_view
    if sensing_range is not None:
        mask &= np.asarray(ranges) <= sensing_range
    return mask


def kernel_limits(sensing_range: float | None, field_of_view: float | None) -> tuple[float, float]:
    """The compiled loops' form of a sensing limit: ``(range, half field of view)``, ``inf`` for unlimited
    (``None``); half the field of view because that is the comparison :func:`in_view` makes."""
    return (
        math.inf if sensing_range is None else float(sensing_range),
        math.inf if field_of_view is None else 0.5 * field_of_view,
    )


# --- one world's returns as loops (compiled by gtpslam_env.jit) -----------------------------


def landmark_returns_into(
    observers: np.ndarray,
    landmarks: np.ndarray,
    noise: np.ndarray,
    sensing_range: float,
    half_field_of_view: float,
    active: np.ndarray,
    z: np.ndarray,
    mask: np.ndarray,
) -> None:
    """:func:`landmark_returns_loop` written into ``z`` ``(M, L, 2)`` and ``mask`` ``(M, L)`` (zeros on entry;
    only the returns are written): the one body of the one-world and the many-world loops."""
    m, n_lm = observers.shape[0], landmarks.shape[0]
    two_pi = 2.0 * np.pi
    # surely out of range: the squared distance past the squared range by far more than its rounding (a few
    # ulps), so the (slower) hypot is taken only near or within range; NaN and an infinite range fall through
    far = sensing_range * sensing_range * (1.0 + 1e-9)
    for i in range(m):
        if not active[i]:
            continue
        px, py, theta = observers[i, 0], observers[i, 1], observers[i, 2]
        for j in range(n_lm):
            dx = landmarks[j, 0] - px
            dy = landmarks[j, 1] - py
            if dx * dx + dy * dy > far:
                continue
            r = math.hypot(dx, dy)
            if not r <= sensing_range:  # out of range (or NaN): no return, no bearing needed
                continue
            # angles.wrap_angle, (a + π) mod 2π − π; the modulo only off [0, 2π), where it is the identity
            shifted = math.atan2(dy, dx) - theta + np.pi
            bearing = (shifted if 0.0 <= shifted < two_pi else shifted % two_pi) - np.pi
            if not abs(bearing) <= half_field_of_view:
                continue
            mask[i, j] = True
            z[i, j, 0] = r + noise[i, j, 0]
            shifted = bearing + noise[i, j, 1] + np.pi
            z[i, j, 1] = (shifted if 0.0 <= shifted < two_pi else shifted % two_pi) - np.pi


def vehicle_returns_into(
    states: np.ndarray,
    others: np.ndarray,
    noise: np.ndarray,
    sensing_range: float,
    half_field_of_view: float,
    active: np.ndarray,
    z: np.ndarray,
    mask: np.ndarray,
) -> None:
    """:func:`vehicle_returns_loop` written into ``z`` ``(N, T, 2)`` and ``mask`` ``(N, T)`` (zeros on entry; only
    the returns are written)."""
    n, t = others.shape
    limited = sensing_range < np.inf or half_field_of_view < np.inf
    for i in range(n):
        if not active[i]:
            continue
        px, py, theta = states[i, 0], states[i, 1], states[i, 2]
        c, s = math.cos(theta), math.sin(theta)
        for k in range(t):
            j = others[i, k]
            if not active[j]:
                continue
            dx = states[j, 0] - px
            dy = states[j, 1] - py
            x = c * dx + s * dy
            y = -s * dx + c * dy
            if limited and not (math.hypot(x, y) <= sensing_range and abs(math.atan2(y, x)) <= half_field_of_view):
                continue
            mask[i, k] = True
            z[i, k, 0] = x + noise[i, k, 0]
            z[i, k, 1] = y + noise[i, k, 1]


# the bodies the loops call: compiled and inlined into them when numba is there (a compiled loop can call only
# compiled functions), else the plain functions (the loops then run as plain Python, as the tests do)
_landmark_into_kernel = jit.kernel(landmark_returns_into, inline=True)
_landmark_into = _landmark_into_kernel if _landmark_into_kernel is not None else landmark_returns_into
_vehicle_into_kernel = jit.kernel(vehicle_returns_into, inline=True)
_vehicle_into = _vehicle_into_kernel if _vehicle_into_kernel is not None else vehicle_returns_into


def landmark_returns_loop(
    observers: np.ndarray,
    landmarks: np.ndarray,
    noise: np.ndarray,
    sensing_range: float,
    half_field_of_view: float,
    active: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gtpslam_env.batch.landmark_returns` of one world as loops: noisy (range, bearing) returns
    ``(M, L, 2)`` (zeros where none) and their mask ``(M, L)`` of landmarks ``(L, 2)`` seen from
    observers ``(M, 3)``; ``noise`` ``(M, L, 2)``, ``active`` ``(M,)`` bool.

    ``sensing_range``: ``inf`` for unlimited; ``half_field_of_view``: half the field of view [rad]
    (``0.5 * field_of_view``, the comparison :func:`in_view` makes), ``inf`` for unlimited.
    """
    m, n_lm = observers.shape[0], landmarks.shape[0]
    z = np.zeros((m, n_lm, 2))
    mask = np.zeros((m, n_lm), dtype=np.bool_)
    _landmark_into(observers, landmarks, noise, sensing_range, half_field_of_view, active, z, mask)
    return z, mask


def vehicle_returns_loop(
    states: np.ndarray,
    others: np.ndarray,
    noise: np.ndarray,
    sensing_range: float,
    half_field_of_view: float,
    active: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gtpslam_env.batch.vehicle_returns` of one world as loops: every vehicle's returns
    ``(N, T, 2)`` (zeros where none) of the vehicles ``others`` ``(N, T)`` (indices into ``states``
    ``(N, 3)``) in its frame, and their mask ``(N, T)``; ``noise`` ``(N, T, 2)``; ``active`` ``(N,)``
    bool: a pair returns only if observer and target both still drive. ``sensing_range`` and
    ``half_field_of_view`` as in :func:`landmark_returns_loop` (``inf``: unlimited).
    """
    n, t = others.shape
    z = np.zeros((n, t, 2))
    mask = np.zeros((n, t), dtype=np.bool_)
    _vehicle_into(states, others, noise, sensing_range, half_field_of_view, active, z, mask)
    return z, mask


LANDMARK_RETURNS_KERNEL = jit.kernel(landmark_returns_loop)
VEHICLE_RETURNS_KERNEL = jit.kernel(vehicle_returns_loop)


# --- many worlds' returns: the one-world bodies over a leading world axis ------------------------


def landmark_returns_batch_loop(
    observers: np.ndarray,
    landmarks: np.ndarray,
    noise: np.ndarray,
    sensing_range: float,
    half_field_of_view: float,
    active: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`landmark_returns_loop` of ``W`` worlds: observers ``(W, M, 3)``, landmarks ``(W, L, 2)``, noise
    ``(W, M, L, 2)``, ``active`` ``(W, M)`` bool; returns ``(W, M, L, 2)`` and the mask ``(W, M, L)``, world ``w``'s
    rows exactly :func:`landmark_returns_loop` of its arrays. Compiled as :data:`LANDMARK_RETURNS_BATCH_KERNEL`
    (the batched env's sensing in one call; each world's returns written in place, no array per world)."""
    w_count, m = observers.shape[0], observers.shape[1]
    n_lm = landmarks.shape[1]
    z = np.zeros((w_count, m, n_lm, 2))
    mask = np.zeros((w_count, m, n_lm), dtype=np.bool_)
    for w in range(w_count):
        _landmark_into(
            observers[w], landmarks[w], noise[w], sensing_range, half_field_of_view, active[w], z[w], mask[w]
        )
    return z, mask


def vehicle_returns_batch_loop(
    states: np.ndarray,
    others: np.ndarray,
    noise: np.ndarray,
    sensing_range: float,
    half_field_of_view: float,
    active: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`vehicle_returns_loop` of ``W`` worlds: states ``(W, N, 3)``, ``others`` ``(M, T)`` (the same in
    every world; its rows are the observers ``0..M-1``), noise ``(W, M, T, 2)``, ``active`` ``(W, N)`` bool;
    returns ``(W, M, T, 2)`` and the mask ``(W, M, T)``, world by world :func:`vehicle_returns_loop`. Compiled as
    :data:`VEHICLE_RETURNS_BATCH_KERNEL`."""
    w_count = states.shape[0]
    m, t = others.shape
    z = np.zeros((w_count, m, t, 2))
    mask = np.zeros((w_count, m, t), dtype=np.bool_)
    for w in range(w_count):
        _vehicle_into(states[w], others, noise[w], sensing_range, half_field_of_view, active[w], z[w], mask[w])
    return z, mask


LANDMARK_RETURNS_BATCH_KERNEL = jit.kernel(landmark_returns_batch_loop)
VEHICLE_RETURNS_BATCH_KERNEL = jit.kernel(vehicle_returns_batch_loop)
