"""The motion model f: the single source of the kinematics (constant-speed Dubins, and its speed channel).

The step is the forward-Euler Dubins step, written on SE(2) as
``x_{k+1} = x_k ∘ (v·dt, 0, ω·dt)``::

    px' = px + v·dt·cos(θ)
    py' = py + v·dt·sin(θ)
    θ'  = θ + ω·dt

The simulator, the Nash agents and every estimator call these functions; nothing
else in the package writes the motion model again. ``speed`` [m/s] is a scalar or an array
that broadcasts against the leading axes of ``states`` (each vehicle's own constant speed:
``(N,)`` for states ``(N, 3)``, ``(N, 1)`` for states ``(N, K, 3)``).

The speed channel (``longitudinal="acceleration"``, :data:`LONGITUDINAL`): each driver's control
over step ``k`` is the pair ``u_k = (ω_k, v_k)`` (yaw rate, speed over the step) and the motion is the
same step with ``v`` the control's speed, ``x_{k+1} = x_k ∘ (v_k·dt, 0, ω_k·dt)``: :func:`step` with
``speed`` the array of ``v_k`` (it broadcasts). With the acceleration ``(v_k − v_{k−1})/dt`` charged
in the game (:func:`gtpslam_env.game.acceleration_residual`), that is the kinematic unicycle
``(x, y, θ, v)`` with an acceleration input, reparametrised so the states stay ``Pose2``.
:func:`split_controls` turns controls of either kind into yaw rates and speeds,
:func:`speed_jacobian` is ``∂f/∂v`` and :func:`rollout_controls` rolls either kind out.

:func:`advance_loop` is the simulator's step of one world (:func:`gtpslam_env.batch.advance`: this
step plus process noise) written as a loop, and :data:`ADVANCE_KERNEL` it compiled by
:mod:`gtpslam_env.jit` (``None`` without numba); a test holds it equal to the NumPy step.
"""

from __future__ import annotations

import math

import numpy as np

from gtpslam_env import jit
from gtpslam_env.angles import wrap_angle

STATE_DIM = 3
CONTROL_DIM = 1  # a constant-speed driver's control: its yaw rate
# the longitudinal models: "constant" (each driver at its own constant speed, the paper's; controls
# (..., K) of yaw rates) and "acceleration" (the speed channel; controls (..., K, 2) of (ω_k, v_k))
LONGITUDINAL = ("constant", "acceleration")
CONTROL_DIMS = {"constant": 1, "acceleration": 2}


def split_controls(
    controls: np.ndarray, speed: float | np.ndarray, longitudinal: str = "constant"
) -> tuple[np.ndarray, np.ndarray]:
    """Yaw rates ``(..., K)`` and speeds over each step ``(..., K)`` of controls of ``longitudinal``.

    ``"constant"``: ``controls`` ``(..., K)`` are yaw rates and every step's speed is ``speed``
    (broadcast against the leading axes, as :func:`step` takes it); ``"acceleration"``: ``controls``
    ``(..., K, 2)`` carry ``(ω_k, v_k)`` and ``speed`` is not used.
    """
    controls = np.asarray(controls, dtype=float)
    if longitudinal == "constant":
        speeds = np.asarray(speed, dtype=float)
        speeds = speeds[..., None] if speeds.ndim else speeds
        return controls, np.broadcast_to(speeds, controls.shape)
    if longitudinal == "acceleration":
        if controls.shape[-1:] != (2,):
            raise ValueError(
                f"controls of the speed channel must end in (ω, v) pairs (..., K, 2), got {controls.shape}"
            )
        return controls[..., 0], controls[..., 1]
    raise ValueError(f"longitudinal must be one of {LONGITUDINAL}, got {longitudinal!r}")


def step(states: np.ndarray, controls: np.ndarray, speed: float | np.ndarray, dt: float) -> np.ndarray:
    """Propagate states ``(..., 3)`` by yaw rates ``(...)`` over one step of ``dt``."""
    states = np.asarray(states, dtype=float)
    controls = np.asarray(controls, dtype=float)
    theta = states[..., 2]
    shape = states.shape if controls.shape == theta.shape else np.broadcast_shapes(states.shape, controls.shape + (3,))
    out = np.empty(shape)
    out[..., 0] = states[..., 0] + speed * dt * np.cos(theta)
    out[..., 1] = states[..., 1] + speed * dt * np.sin(theta)
    out[..., 2] = wrap_angle(theta + controls * dt)
    return out


def step_jacobians(
    states: np.ndarray, controls: np.ndarray, speed: float | np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`step`: ``A = ∂f/∂x`` ``(..., 3, 3)`` and ``B = ∂f/∂u`` ``(..., 3, 1)``."""
    states = np.asarray(states, dtype=float)
    controls = np.asarray(controls, dtype=float)
    theta = states[..., 2]
    shape = np.broadcast_shapes(theta.shape, controls.shape)
    a = np.zeros(shape + (3, 3))
    a[..., 0, 0] = 1.0
    a[..., 1, 1] = 1.0
    a[..., 2, 2] = 1.0
    a[..., 0, 2] = -speed * dt * np.sin(theta)
    a[..., 1, 2] = speed * dt * np.cos(theta)
    b = np.zeros(shape + (3, 1))
    b[..., 2, 0] = dt
    return a, b


def speed_jacobian(states: np.ndarray, dt: float) -> np.ndarray:
    """``∂f/∂v`` ``(..., 3, 1)`` of :func:`step` with respect to the step's speed: ``dt·(cos θ, sin θ, 0)``."""
    theta = np.asarray(states, dtype=float)[..., 2]
    b = np.zeros(theta.shape + (3, 1))
    b[..., 0, 0] = dt * np.cos(theta)
    b[..., 1, 0] = dt * np.sin(theta)
    return b


def speed_after(previous_speed: np.ndarray, acceleration: np.ndarray, dt: float) -> np.ndarray:
    """The speed over a step ``v_k = v_{k−1} + a_k·dt`` [m/s] from the speed before it and the acceleration
    over it (the speed channel's longitudinal motion; the world clips it to its speed bounds)."""
    return np.asarray(previous_speed, dtype=float) + np.asarray(acceleration, dtype=float) * dt


def acceleration_of(previous_speed: np.ndarray, speed: np.ndarray, dt: float) -> np.ndarray:
    """The acceleration ``a_k = (v_k − v_{k−1})/dt`` [m/s²] that takes ``previous_speed`` to ``speed``
    (the inverse of :func:`speed_after`)."""
    return (np.asarray(speed, dtype=float) - np.asarray(previous_speed, dtype=float)) / dt


def step_with_speed(
    states: np.ndarray,
    yaw_rates: np.ndarray,
    accelerations: np.ndarray,
    dt: float,
    speed_bounds: tuple[float, float] | None = None,
) -> np.ndarray:
    """One step of the speed channel on 4-states ``(..., 4)`` of ``(x, y, θ, v_{k−1})`` (``v`` the speed over
    the step before): ``v_k`` = :func:`speed_after` (clipped to ``speed_bounds`` ``(v_min, v_max)`` if given),
    then :func:`step` at ``v_k``; returns ``(..., 4)`` with ``v_k`` last."""
    states = np.asarray(states, dtype=float)
    v = speed_after(states[..., 3], accelerations, dt)
    if speed_bounds is not None:
        v = np.minimum(np.maximum(v, speed_bounds[0]), speed_bounds[1])
    out = np.empty(np.broadcast_shapes(states.shape, v.shape + (4,)))
    out[..., :3] = step(states[..., :3], yaw_rates, v, dt)
    out[..., 3] = v
    return out


def rollout_controls(
    initial_state: np.ndarray,
    controls: np.ndarray,
    speed: float | np.ndarray,
    dt: float,
    longitudinal: str = "constant",
) -> np.ndarray:
    """States ``(..., K+1, 3)`` from ``initial_state`` ``(..., 3)`` under controls of ``longitudinal``
    (:func:`split_controls`): :func:`rollout` for ``"constant"``, each step at its control's speed for
    ``"acceleration"``."""
    if longitudinal == "constant":
        return rollout(initial_state, controls, speed, dt)
    yaw, speeds = split_controls(controls, speed, longitudinal)
    x = np.asarray(initial_state, dtype=float)
    out = np.empty(yaw.shape + (3,))
    out = np.concatenate([x[..., None, :], out], axis=-2)
    for k in range(yaw.shape[-1]):
        out[..., k + 1, :] = step(out[..., k, :], yaw[..., k], speeds[..., k], dt)
    return out


def rollout(initial_state: np.ndarray, controls: np.ndarray, speed: float | np.ndarray, dt: float) -> np.ndarray:
    """States ``(..., K+1, 3)`` reached from ``initial_state`` ``(..., 3)`` under controls ``(..., K)``."""
    controls = np.asarray(controls, dtype=float)
    x = np.asarray(initial_state, dtype=float)
    out = np.empty(controls.shape + (3,))
    out = np.concatenate([x[..., None, :], out], axis=-2)
    for k in range(controls.shape[-1]):
        out[..., k + 1, :] = step(out[..., k, :], controls[..., k], speed, dt)
    return out


def advance_loop(
    states: np.ndarray,
    controls: np.ndarray,
    speed: np.ndarray,
    dt: float,
    process_noise: np.ndarray,
    noisy: bool,
    stepped: np.ndarray,
) -> np.ndarray:
    """:func:`gtpslam_env.batch.advance` of one world as a loop: states ``(N, 3)`` one :func:`step` on
    under yaw rates ``(N,)`` at speeds ``(N,)``, plus (``noisy``) the process noise ``(N, 3)`` of the
    vehicles that ``stepped`` ``(N,)`` bool, the heading wrapped again after it."""
    n = states.shape[0]
    out = np.empty((n, 3))
    two_pi = 2.0 * np.pi
    for i in range(n):
        theta = states[i, 2]
        step_length = speed[i] * dt
        out[i, 0] = states[i, 0] + step_length * math.cos(theta)
        out[i, 1] = states[i, 1] + step_length * math.sin(theta)
        # angles.wrap_angle, (a + π) mod 2π − π; the modulo only off [0, 2π), where it is the identity
        shifted = theta + controls[i] * dt + np.pi
        out[i, 2] = (shifted if 0.0 <= shifted < two_pi else shifted % two_pi) - np.pi
        if noisy:
            on = 1.0 if stepped[i] else 0.0
            out[i, 0] += process_noise[i, 0] * on
            out[i, 1] += process_noise[i, 1] * on
            shifted = out[i, 2] + process_noise[i, 2] * on + np.pi
            out[i, 2] = (shifted if 0.0 <= shifted < two_pi else shifted % two_pi) - np.pi
    return out


ADVANCE_KERNEL = jit.kernel(advance_loop)
