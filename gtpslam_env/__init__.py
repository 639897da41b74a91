"""gtpslam-env: the GTP-SLAM highway benchmark on highway-env.

``gym.make("gtpslam_env/Highway-v0")`` is the ego's single-agent view;
:func:`parallel_env` is the PettingZoo ``ParallelEnv`` (one agent per vehicle);
``gym.make_vec("gtpslam_env/Highway-v0", num_envs=B, vectorization_mode="vector_entry_point")``
steps ``B`` of its worlds in one array call (:class:`gtpslam_env.envs.vector.HighwayVectorEnv`).
The scenario suite (:mod:`gtpslam_env.scenarios`) has one Gymnasium id per scenario
(``gtpslam_env/Overtaking-v0``, ``gtpslam_env/Merge-v0``, ``gtpslam_env/Dense-v0``) and
``parallel_env(config={"scenario": "merge"})`` (or ``parallel_env(scenario="merge")``). The RL
tasks (config key ``task``, :data:`gtpslam_env.scenarios.TASKS`) have theirs too
(``gtpslam_env/Overtaking-Task-v0``, ``gtpslam_env/Merge-Task-v0``, ``gtpslam_env/Highway-Task-v0``,
``gtpslam_env/Dense-Task-v0``, ``gtpslam_env/Ring-Task-v0``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium

from gtpslam_env.config import ConfigError, default_config, horizon, validate_config
from gtpslam_env.log import EpisodeLog, LogFormatError
from gtpslam_env.scenarios import SCENARIOS, TASKS

if TYPE_CHECKING:
    from gtpslam_env.envs.parallel import HighwayParallelEnv

__version__ = "0.1.0"

__all__ = [
    "ConfigError",
    "EpisodeLog",
    "LogFormatError",
    "default_config",
    "make_env",
    "make_vector_env",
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
for _spec in SCENARIOS.values():
    if _spec.name != "highway" and _spec.gym_id not in gymnasium.registry:
        gymnasium.register(
            id=_spec.gym_id,
            entry_point="gtpslam_env:make_env",
            vector_entry_point="gtpslam_env:make_vector_env",
            kwargs={"scenario": _spec.name},
            max_episode_steps=horizon(validate_config({"scenario": _spec.name})),
        )
for _task in TASKS.values():
    if _task.gym_id not in gymnasium.registry:
        gymnasium.register(
            id=_task.gym_id,
            entry_point="gtpslam_env:make_env",
            vector_entry_point="gtpslam_env:make_vector_env",
            kwargs={"scenario": _task.scenario, "task": _task.name},
            max_episode_steps=horizon(validate_config({"task": _task.name})),
        )


def _with_scenario(config: dict[str, Any] | None, scenario: str | None) -> dict[str, Any] | None:
    if scenario is None:
        return config
    given = (config or {}).get("scenario", scenario)
    if given != scenario:
        raise ConfigError(
            f"config['scenario'] = {given!r} contradicts the scenario {scenario!r} of this constructor: "
            "leave it out, or use the constructor of that scenario"
        )
    return {**(config or {}), "scenario": scenario}


def _with_task(config: dict[str, Any] | None, scenario: str, task: str | None) -> dict[str, Any] | None:
    config = _with_scenario(config, scenario)
    if task is None:
        return config
    given = config.get("task", task)
    if given != task:
        raise ConfigError(f"config['task'] = {given!r} contradicts the task {task!r} of this constructor: leave it out")
    return {**config, "task": task}


def make_env(scenario: str = "highway", config: dict[str, Any] | None = None, task: str | None = None, **kwargs: Any):
    """The single-agent env of ``scenario`` (the entry point of the suite's Gymnasium ids):
    :class:`gtpslam_env.envs.HighwaySlamEnv` with ``config["scenario"] = scenario`` (and
    ``config["task"] = task`` when a task is given; a config naming another task is an error)."""
    from gtpslam_env.envs.single import HighwaySlamEnv

    return HighwaySlamEnv(config=_with_task(config, scenario, task), **kwargs)


def make_vector_env(
    num_envs: int = 1,
    scenario: str = "highway",
    config: dict[str, Any] | None = None,
    task: str | None = None,
    **kwargs: Any,
):
    """The batched env of ``scenario`` (the vector entry point of the suite's Gymnasium ids, for
    ``gym.make_vec(id, num_envs=B, vectorization_mode="vector_entry_point")``):
    :class:`gtpslam_env.envs.HighwayVectorEnv` with the scenario (and task) set as :func:`make_env` sets them."""
    from gtpslam_env.envs.vector import HighwayVectorEnv

    return HighwayVectorEnv(num_envs, config=_with_task(config, scenario, task), **kwargs)


def parallel_env(
    config: dict[str, Any] | None = None, render_mode: str | None = None, *, scenario: str | None = None
) -> HighwayParallelEnv:
    """The PettingZoo ``ParallelEnv`` (:class:`gtpslam_env.envs.HighwayParallelEnv`), one agent per
    vehicle; ``scenario`` (or ``config["scenario"]``) picks the scenario (default ``"highway"``)."""
    from gtpslam_env.envs.parallel import HighwayParallelEnv

    return HighwayParallelEnv(config=_with_scenario(config, scenario), render_mode=render_mode)
