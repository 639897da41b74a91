"""Driver policies for the highway game.

- :mod:`agents.nash`: :func:`solve_equilibrium`, :class:`NashPlan`, :class:`NashAgent`
  (open-loop Nash equilibrium), :class:`RecedingHorizonNash` and
  :class:`RecedingHorizonNashAgent` (re-solve every M steps);
- :mod:`agents.episodes`: :func:`play_episode`, an episode of Nash drivers;
- :mod:`agents.scripted`: :class:`LaneKeepingAgent` and :class:`RandomAgent`.
"""

from __future__ import annotations

from agents.episodes import play_episode
from agents.nash import (
    NashAgent,
    NashPlan,
    RecedingHorizonNash,
    RecedingHorizonNashAgent,
    shared_plan,
    solve_equilibrium,
)
from agents.scripted import LaneKeepingAgent, RandomAgent

__all__ = [
    "LaneKeepingAgent",
    "NashAgent",
    "NashPlan",
    "RandomAgent",
    "RecedingHorizonNash",
    "RecedingHorizonNashAgent",
    "play_episode",
    "shared_plan",
    "solve_equilibrium",
]
