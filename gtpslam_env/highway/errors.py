"""The simulator's and front ends' errors (defined in :mod:`gtpslam_env.errors`), importable from here too."""

from __future__ import annotations

from gtpslam_env.errors import ActionError, AgentKeyError, EpisodeOverError

__all__ = ["ActionError", "AgentKeyError", "EpisodeOverError"]
