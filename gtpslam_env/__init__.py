"""gtpslam-env: the GTP-SLAM highway benchmark on highway-env.

``gym.make("gtpslam_env/Highway-v0")`` is the ego's single-agent view;
``gym.make_vec("gtpslam_env/Highway-v0", num_envs=B, vectorization_mode="vector_entry_point")``
steps ``B`` of its worlds in one array call (:class:`gtpslam_env.envs.vector.HighwayVectorEnv`);
:func:`parallel_env` is the four-vehicle PettingZoo ``ParallelEnv``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium

from gtpslam_env.config import ConfigError, default_config, horizon, validate_config
from gtpslam_env.log import EpisodeLog, LogFormatError

if TYPE_CHECKING:
    from gtpslam_env.envs.parallel import HighwayParallelEnv

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "EpisodeLog",
    "LogFormatError",
    "default_config",
    "parallel_env",
    "validate_config",
    "__version__",
]

# max_episode_steps: the default horizon (166 steps). The env truncates at its configured horizon
# itself; for a longer one, pass max_episode_steps=... to gym.make as well.
if "gtpslam_env/Highway-v0" not in gymnasium.registry:
    gymnasium.register(
        id="gtpslam_env/Highway-v0",
        entry_point="gtpslam_env.envs.single:HighwaySlamEnv",
        vector_entry_point="gtpslam_env.envs.vector:HighwayVectorEnv",
        max_episode_steps=horizon(default_config()),
    )


def parallel_env(config: dict[str, Any] | None = None, render_mode: str | None = None) -> HighwayParallelEnv:
    """The four-vehicle PettingZoo ``ParallelEnv`` (:class:`gtpslam_env.envs.HighwayParallelEnv`)."""
    from gtpslam_env.envs.parallel import HighwayParallelEnv

    return HighwayParallelEnv(config=config, render_mode=render_mode)
