"""gtpslam-env: the GTP-SLAM highway benchmark on highway-env.

``gym.make("gtpslam_env/Highway-v0")`` is the ego's single-agent view;
:func:`parallel_env` is the four-vehicle PettingZoo ``ParallelEnv``.
"""

from __future__ import annotations

from gtpslam_env.config import ConfigError, default_config, validate_config

__version__ = "0.1.0"

__all__ = ["ConfigError", "default_config", "validate_config", "__version__"]
