"""The yaw-rate action (defined in :mod:`gtpslam_env.action`), importable from here too."""

from __future__ import annotations

from gtpslam_env.action import action_space, yaw_rate

__all__ = ["action_space", "yaw_rate"]
