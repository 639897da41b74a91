"""The RL reward of both environment front ends: progress, minus a bounded stage cost, minus penalties.

One step's reward of a vehicle that drives from ``x_{k-1}`` to ``x_k`` with yaw rate ``u_{k-1}``::

    r_k = w_p · Δx / (v·dt)                          progress along the stretch (≈ 1 per step; v its own speed)
        − w_c · c_k / (c_k + c_½)                    the game's stage cost, bounded to [0, w_c)
        − P_col · collision_k − P_off · off_road_k   penalties at the step the event is flagged

- ``Δx = px_k − px_{k-1}`` is the distance gained along the road (the stretch runs along +x):
  ``v·dt·cos θ`` plus process noise, so about 1 per step when driving along the road, 0 when
  driving across it and negative when driving backwards; on the ``ring`` it is the distance
  gained along the ring's reference line (:meth:`gtpslam_env.road.RingRoad.progress`);
- ``c_k`` is the vehicle's stage cost in its own game objective,
  :func:`gtpslam_env.game.stage_costs` (lane tracking, heading, yaw-rate effort and the
  ``(1/(d·σ_b))²`` interaction with every other driving vehicle), kept raw in
  ``info[agent]["stage_cost"]``. Its scale spans orders of magnitude (the effort term alone is
  ``(0.5/0.03)² ≈ 278`` at the action bound, the interaction grows as ``1/d²``), so it enters
  through the bounded transform ``c/(c + c_½)``: 0 for a perfect step, one half at ``c = c_½``,
  approaching 1 (never reaching it) for large costs. A driving step's reward thus stays within
  ``(w_p·cos θ − w_c, w_p·cos θ]``, of order 1;
- ``collision_k`` / ``off_road_k`` are the world's flags of that step (``info["collision"]``,
  ``info["off_road"]``). With ``terminate_on_collision`` / ``terminate_off_road`` (the
  defaults) the vehicle finishes at that step, so each penalty is paid once; with termination
  off it is paid at every step the flag is set.

With the defaults (``w_p = 1``, ``w_c = 0.5``, ``c_½ = 10``, ``P_col = P_off = 50``) every
step on the road facing forward (``|θ| < 60°``) earns a positive reward, so ending an episode
early never pays: the remaining steps' rewards are lost and the penalty is charged.

The weights are config keys (:func:`gtpslam_env.config.default_config`):

========================== ======= ===============================================
key                        default meaning
========================== ======= ===============================================
``reward_progress_weight`` 1.0     ``w_p``, per step-length of progress along +x
``reward_cost_weight``     0.5     ``w_c``, the bound of the stage-cost term
``reward_cost_scale``      10.0    ``c_½``, the stage cost charged ``w_c / 2``
``collision_penalty``      50.0    ``P_col``, charged at a collision step
``off_road_penalty``       50.0    ``P_off``, charged at a step off the road
========================== ======= ===============================================

:func:`rewards_loop` is :func:`rewards` written as a loop and :data:`REWARDS_KERNEL` it compiled
(:mod:`gtpslam_env.jit`, ``None`` without numba): the simulator's hot path; a test holds the two equal.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from gtpslam_env import jit

REWARD_KEYS = (
    "reward_progress_weight",
    "reward_cost_weight",
    "reward_cost_scale",
    "collision_penalty",
    "off_road_penalty",
)


@dataclass(frozen=True)
class RewardWeights:
    """The reward's weights (see the module docstring); :meth:`from_config` reads them."""

    progress: float = 1.0
    cost: float = 0.5
    cost_scale: float = 10.0
    collision: float = 50.0
    off_road: float = 50.0

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> RewardWeights:
        """The weights of a validated config."""
        return cls(
            progress=float(config["reward_progress_weight"]),
            cost=float(config["reward_cost_weight"]),
            cost_scale=float(config["reward_cost_scale"]),
            collision=float(config["collision_penalty"]),
            off_road=float(config["off_road_penalty"]),
        )


def cost_term(stage_cost: np.ndarray, weights: RewardWeights) -> np.ndarray:
    """The bounded stage-cost term ``w_c · c/(c + c_½)`` (an infinite cost gives ``w_c``)."""
    c = np.asarray(stage_cost, dtype=float)
    return weights.cost * (1.0 - weights.cost_scale / (c + weights.cost_scale))


def rewards(
    x_before: np.ndarray,
    x_after: np.ndarray,
    stage_cost: np.ndarray,
    collision: np.ndarray,
    off_road: np.ndarray,
    step_length: float | np.ndarray,
    weights: RewardWeights,
) -> np.ndarray:
    """Each vehicle's reward ``(N,)`` of one step (the formula of the module docstring).

    ``x_before``/``x_after``: the vehicles' x [m] before and after the step; ``stage_cost``:
    :func:`gtpslam_env.game.stage_costs` of the step; ``collision``/``off_road``: the step's
    flags; ``step_length``: each vehicle's ``v·dt`` [m], ``(N,)`` (or one for all).
    """
    w = weights
    r = (np.asarray(x_after, dtype=float) - x_before) * (w.progress / step_length) - cost_term(stage_cost, w)
    collision, off_road = np.asarray(collision), np.asarray(off_road)
    if np.count_nonzero(collision):  # .any(), with less overhead
        r = r - w.collision * collision
    if np.count_nonzero(off_road):
        r = r - w.off_road * off_road
    return r


def rewards_loop(
    x_before: np.ndarray,
    x_after: np.ndarray,
    stage_cost: np.ndarray,
    collision: np.ndarray,
    off_road: np.ndarray,
    step_length: np.ndarray,
    progress: float,
    cost: float,
    cost_scale: float,
    collision_penalty: float,
    off_road_penalty: float,
) -> np.ndarray:
    """:func:`rewards` as a loop over the vehicles (arrays ``(N,)``, ``step_length`` one per vehicle, the
    weights as numbers). Compiled as :data:`REWARDS_KERNEL`; its callers keep ``step_length`` and
    ``cost_scale`` positive (a compiled division by zero raises where NumPy's gives inf)."""
    n = x_after.shape[0]
    r = np.empty(n)
    for i in range(n):
        r[i] = (x_after[i] - x_before[i]) * (progress / step_length[i]) - cost * (
            1.0 - cost_scale / (stage_cost[i] + cost_scale)
        )
        if collision[i]:
            r[i] -= collision_penalty
        if off_road[i]:
            r[i] -= off_road_penalty
    return r


REWARDS_KERNEL = jit.kernel(rewards_loop)
