"""Constant-speed Dubins dynamics f: the single source of the motion model.

The step is the forward-Euler Dubins step, written on SE(2) as
``x_{k+1} = x_k ∘ (v·dt, 0, ω·dt)``::

    px' = px + v·dt·cos(θ)
    py' = py + v·dt·sin(θ)
    θ'  = θ + ω·dt

The simulator, the Nash agents and every estimator call these functions; nothing
else in the package writes the motion model again. ``speed`` [m/s] is a scalar or an array
that broadcasts against the leading axes of ``states`` (each vehicle's own constant speed:
``(N,)`` for states ``(N, 3)``, ``(N, 1)`` for states ``(N, K, 3)``).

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
CONTROL_DIM = 1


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
