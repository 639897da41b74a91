"""GTSAM keys and the conversion between ``gtsam.Values`` and the solver's arrays.

States are ``gtsam.Pose2`` (key ``x``), controls 1-dim vectors (key ``u``), landmarks
``Point2`` (key ``l``), and, for problems that estimate only where a vehicle is (the
bundle-adjustment baseline), vehicle positions ``Point2`` (key ``p``). A :class:`Layout`
says which of them are variables of one least-squares problem (a best response, the
joint potential, a bundle adjustment); everything else is a constant taken from the
base arrays.

GTSAM's Pose2 tangent is the body frame: a pose ``(p, θ)`` retracted by ``δ`` has world
position ``p + R(θ) δ_xy``, so a Jacobian taken w.r.t. the world-frame state ``(px, py, θ)``
becomes a tangent Jacobian by right-multiplying ``blockdiag(R(θ), 1)``
(:func:`to_pose_tangent`).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

# Index stride between players in a key: a player's step k has index player * STRIDE + k.
STRIDE = 1 << 24
# gtsam.symbol(c, j) is (ord(c) << 56) | j; the arithmetic is ~5x cheaper than the binding call,
# and graph building makes tens of thousands of keys (tests/gtpslam_env/solver/test_solver_factors.py holds them equal).
_X, _U, _L, _P = (ord(c) << 56 for c in "xulp")


def state_key(player: int, step: int) -> int:
    """Key of player ``player``'s state ``x_step`` (``gtsam.symbol("x", player * STRIDE + step)``)."""
    return _X | (player * STRIDE + step)


def control_key(player: int, step: int) -> int:
    """Key of player ``player``'s control ``u_step`` (``gtsam.symbol("u", player * STRIDE + step)``)."""
    return _U | (player * STRIDE + step)


def landmark_key(index: int) -> int:
    """Key of landmark ``index`` (``gtsam.symbol("l", index)``)."""
    return _L | index


def position_key(player: int, step: int) -> int:
    """Key of player ``player``'s planar position ``p_step`` (a Point2; no heading)."""
    return _P | (player * STRIDE + step)


def to_pose_tangent(jac_world: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Turn Jacobians ``(..., d, 3)`` w.r.t. world-frame states into Pose2 tangent Jacobians.

    ``theta`` ``(...)`` are the headings of the states the Jacobians are taken at.
    """
    c = np.cos(theta)[..., None]
    s = np.sin(theta)[..., None]
    out = np.empty(np.broadcast_shapes(jac_world.shape, c.shape[:-1] + (1, 3)))
    jx = jac_world[..., 0]
    jy = jac_world[..., 1]
    out[..., 0] = jx * c + jy * s
    out[..., 1] = -jx * s + jy * c
    out[..., 2] = jac_world[..., 2]
    return out


def pose_array(pose: gtsam.Pose2) -> np.ndarray:
    """``(px, py, θ)`` of a Pose2."""
    return np.array([pose.x(), pose.y(), pose.theta()])


@dataclass(frozen=True)
class Layout:
    """Which variables one problem optimises.

    ``players``: the players whose trajectories are variables, in increasing order;
    ``free_initial[i]``: whether player ``i``'s ``x_0`` is a variable (its initial state
    is not fixed); ``landmarks``: indices of the landmarks that are variables;
    ``positions``: sorted ``(player, step)`` pairs whose planar position alone is a
    variable (a Point2 written to ``states[player, step, :2]``; the heading stays a
    constant). A player in ``players`` must not appear in ``positions``. ``control_dim``: each
    control's dimension (1: a yaw rate, the controls ``(N, K)``; 2: the speed channel's
    ``(ω_k, v_k)``, the controls ``(N, K, 2)``).
    """

    players: tuple[int, ...]
    free_initial: tuple[bool, ...]  # indexed by player, all N players
    horizon: int
    landmarks: tuple[int, ...] = ()
    positions: tuple[tuple[int, int], ...] = ()
    control_dim: int = 1

    def __post_init__(self) -> None:
        if list(self.positions) != sorted(set(self.positions)):
            raise ValueError("Layout.positions must be sorted (player, step) pairs without repeats")

    def first_step(self, player: int) -> int:
        """The first step whose state is a variable (0, or 1 when ``x_0`` is fixed)."""
        return 0 if self.free_initial[player] else 1

    def state_keys(self, player: int) -> list[int]:
        return [state_key(player, k) for k in range(self.first_step(player), self.horizon + 1)]

    def control_keys(self, player: int) -> list[int]:
        return [control_key(player, k) for k in range(self.horizon)]

    def keys_with_dims(self) -> list[tuple[int, int]]:
        """Every variable's key and tangent dimension."""
        out = []
        for i in self.players:
            out += [(key, 3) for key in self.state_keys(i)]
            out += [(key, self.control_dim) for key in self.control_keys(i)]
        out += [(landmark_key(j), 2) for j in self.landmarks]
        out += [(position_key(i, k), 2) for i, k in self.positions]
        return out

    def to_values(self, states: np.ndarray, controls: np.ndarray, landmarks: np.ndarray | None) -> gtsam.Values:
        """A fresh ``Values`` with the variables' entries of the full arrays."""
        values = gtsam.Values()
        insert, pose = values.insert, gtsam.Pose2
        for i in self.players:
            first = self.first_step(i)
            # Python floats from tolist(): a Pose2 from them costs a third of one from NumPy scalars
            for key, (x, y, theta) in zip(self.state_keys(i), np.asarray(states[i, first:]).tolist(), strict=True):
                insert(key, pose(x, y, theta))
            u = np.asarray(controls[i], dtype=float).reshape(-1, self.control_dim)
            for key, row in zip(self.control_keys(i), u, strict=True):
                insert(key, row)
        for j in self.landmarks:
            values.insert(landmark_key(j), np.asarray(landmarks[j], dtype=float).copy())
        for i, k in self.positions:
            values.insert(position_key(i, k), np.array(states[i, k, :2], dtype=float))
        return values

    def from_values(
        self, values: gtsam.Values, states: np.ndarray, controls: np.ndarray, landmarks: np.ndarray | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Copies of the full arrays with the variables replaced by their entries in ``values``."""
        states = np.array(states, dtype=float)
        controls = np.array(controls, dtype=float)
        landmarks = None if landmarks is None else np.array(landmarks, dtype=float)
        poses = gtsam.utilities.extractPose2(values)  # key order: player-major, then step
        us = gtsam.utilities.extractVectors(values, "u")
        start_pose = 0
        start_u = 0
        for i in self.players:
            first = self.first_step(i)
            n = self.horizon + 1 - first
            states[i, first:] = poses[start_pose : start_pose + n]
            start_pose += n
            if self.horizon:  # with no controls extractVectors returns a flat empty array
                u = us[start_u : start_u + self.horizon]
                controls[i] = u[:, 0] if self.control_dim == 1 else u
            start_u += self.horizon
        if self.landmarks:
            ls = gtsam.utilities.extractVectors(values, "l")
            landmarks[list(self.landmarks)] = ls
        if self.positions:
            ps = gtsam.utilities.extractVectors(values, "p")  # key order: player-major, then step
            i, k = np.array(self.positions).T
            states[i, k, :2] = ps
        return states, controls, landmarks
