"""The environment front ends: :class:`HighwaySlamEnv` (Gymnasium, the ego's view),
:class:`HighwayVectorEnv` (Gymnasium ``VectorEnv``: B of the ego's worlds in one array call) and
:class:`HighwayParallelEnv` (PettingZoo, all four vehicles).

They are loaded on first attribute access (the single and parallel envs import highway-env, for drawing).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from gtpslam_env.envs.parallel import HighwayParallelEnv
    from gtpslam_env.envs.single import HighwaySlamEnv
    from gtpslam_env.envs.vector import HighwayVectorEnv

__all__ = ["HighwayParallelEnv", "HighwaySlamEnv", "HighwayVectorEnv"]


def __getattr__(name: str) -> Any:
    if name == "HighwaySlamEnv":
        from gtpslam_env.envs.single import HighwaySlamEnv

        return HighwaySlamEnv
    if name == "HighwayParallelEnv":
        from gtpslam_env.envs.parallel import HighwayParallelEnv

        return HighwayParallelEnv
    if name == "HighwayVectorEnv":
        from gtpslam_env.envs.vector import HighwayVectorEnv

        return HighwayVectorEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
