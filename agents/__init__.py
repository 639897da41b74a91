"""Driver policies for the highway game.

- :mod:`agents.nash`: :func:`solve_equilibrium`, :class:`NashPlan`, :class:`NashAgent`
  (open-loop Nash equilibrium), :class:`RecedingHorizonNash` and
  :class:`RecedingHorizonNashAgent` (re-solve every M steps);
- :mod:`agents.nash_planner`: :class:`NashPlannerAgent`, the game-theoretic planner for the ego
  (a receding-horizon game solved from what it observes, truth or online estimate);
- :mod:`agents.feedback`: :class:`FeedbackNash` (feedback Nash strategies of the LQ game around
  the nominal equilibrium, cached per scenario by :func:`feedback_strategies`) and
  :class:`NashFeedbackAgent` (the reactive opponent ``"feedback"``);
- :mod:`agents.episodes`: :func:`play_episode`, an episode of Nash drivers (open-loop or feedback);
- :mod:`agents.scripted`: :class:`LaneKeepingAgent`, :class:`RandomAgent` and the aggressive egos
  :class:`CutInAgent` and :class:`TailgateAgent` (:mod:`gtpslam_env.avoidance` measures them).

The Nash names load GTSAM on first use, so ``from agents import LaneKeepingAgent`` stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

from agents.scripted import CutInAgent, LaneKeepingAgent, RandomAgent, TailgateAgent

_LAZY = {
    "play_episode": "agents.episodes",
    "DRIVERS": "agents.episodes",
    "FeedbackNash": "agents.feedback",
    "FeedbackNashError": "agents.feedback",
    "NashFeedbackAgent": "agents.feedback",
    "feedback_strategies": "agents.feedback",
    "NashAgent": "agents.nash",
    "NashPlan": "agents.nash",
    "NashPlannerAgent": "agents.nash_planner",
    "RecedingHorizonNash": "agents.nash",
    "RecedingHorizonNashAgent": "agents.nash",
    "shared_plan": "agents.nash",
    "solve_equilibrium": "agents.nash",
}

__all__ = ["CutInAgent", "LaneKeepingAgent", "RandomAgent", "TailgateAgent", *_LAZY]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'agents' has no attribute {name!r}")
