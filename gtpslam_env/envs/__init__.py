"""The environment front ends: :class:`HighwaySlamEnv` (Gymnasium, the ego's view) and
:class:`HighwayParallelEnv` (PettingZoo, all four vehicles).

Both import highway-env (for drawing); they are loaded on first attribute access.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from gtpslam_env.envs.parallel import HighwayParallelEnv
    from gtpslam_env.envs.single import HighwaySlamEnv

__all__ = ["HighwayParallelEnv", "HighwaySlamEnv"]


def __getattr__(name: str) -> Any:
    if name == "HighwaySlamEnv":
        from gtpslam_env.envs.single import HighwaySlamEnv

        return HighwaySlamEnv
    if name == "HighwayParallelEnv":
        from gtpslam_env.envs.parallel import HighwayParallelEnv

        return HighwayParallelEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
