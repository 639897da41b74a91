"""Factors on vehicle positions without a heading (``Point2`` keys ``p``, see :class:`Layout`).

The bundle-adjustment baseline estimates a non-ego vehicle only by where it is: its
heading enters no measurement (``h̄(x_o, x_t) = R(θ_o)ᵀ (p_t − p_o)`` reads only the
target's position), so without the vehicle's dynamics and priors a heading variable
would make the system singular. :class:`PointRelativeTerm` is the inter-vehicle return
with a Pose2 observer and a Point2 target; it calls :func:`gtpslam_env.game.relative_residual`
and :func:`gtpslam_env.sensors.relative_position_jacobians` (the target padded with a
zero heading, its heading column dropped), so the formula has one source.
"""

from __future__ import annotations

import numpy as np

from gtpslam_env import game as game_terms
from gtpslam_env import sensors
from gtpslam_env.measurements import RelativeReturns
from gtpslam_env.solver.factors import CustomTerm
from gtpslam_env.solver.variables import Layout, pose_array, position_key, state_key, to_pose_tangent


def _with_zero_heading(points: np.ndarray) -> np.ndarray:
    out = np.zeros(points.shape[:-1] + (3,))
    out[..., :2] = points
    return out


class PointRelativeTerm(CustomTerm):
    """Inter-vehicle returns ``(h̄(x_o, p_t) − z)/σ``: observer pose, target position.

    One 2-row factor per return, on the observer's ``state_key`` (if that state is a
    variable of ``layout``) and the target's ``position_key`` (if ``(target, step)`` is in
    ``layout.positions``); the other, if constant, comes from ``base_states``. Returns that
    touch no variable are dropped (their cost is a constant).
    """

    def __init__(self, returns: RelativeReturns, layout: Layout, base_states: np.ndarray) -> None:
        super().__init__()
        self.layout = layout
        self.base = np.array(base_states, dtype=float)
        first = np.array([layout.first_step(p) for p in range(len(layout.free_initial))])
        obs_var = np.isin(returns.observer, layout.players) & (returns.step >= first[returns.observer])
        positions = set(layout.positions)
        tgt_var = np.array(
            [(int(t), int(k)) in positions for t, k in zip(returns.target, returns.step, strict=True)], dtype=bool
        )
        keep = obs_var | tgt_var
        self.ret = returns.select(keep)
        self.obs_var, self.tgt_var = obs_var[keep], tgt_var[keep]
        r = self.ret
        for m in range(len(r)):
            o, t, k = int(r.observer[m]), int(r.target[m]), int(r.step[m])
            keys, slots = [], []
            if self.obs_var[m]:
                keys.append(state_key(o, k))
                slots.append(0)
            if self.tgt_var[m]:
                keys.append(position_key(t, k))
                slots.append(1)
            self._add(keys, tuple(slots), m, 2)

    def _arrays_inputs(self, states, controls, landmarks):
        r = self.ret
        return states[r.observer, r.step], states[r.target, r.step, :2], r.values, r.std

    def _values_inputs(self, m, values):
        r = self.ret
        o, t, k = int(r.observer[m]), int(r.target[m]), int(r.step[m])
        obs = pose_array(values.atPose2(state_key(o, k))) if self.obs_var[m] else self.base[o, k]
        tgt = values.atPoint2(position_key(t, k)) if self.tgt_var[m] else self.base[t, k, :2]
        return obs[None], np.asarray(tgt, dtype=float)[None], r.values[m : m + 1], r.std[m : m + 1]

    def _compute(self, obs, tgt, z, std):
        tgt3 = _with_zero_heading(tgt)
        res = game_terms.relative_residual(obs, tgt3, z, std)  # (M, 2)
        ho, ht = sensors.relative_position_jacobians(obs, tgt3)
        inv = 1.0 / std[..., None]
        return res, {0: to_pose_tangent(ho * inv, obs[..., 2]), 1: np.ascontiguousarray(ht[..., :2] * inv)}
