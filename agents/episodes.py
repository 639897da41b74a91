"""Nash episodes: every vehicle driven by its share of the open-loop Nash equilibrium.

The benchmark's episodes and the estimator tests come from :func:`play_episode`.
"""

from __future__ import annotations

from typing import Any

from agents.nash import NashAgent, NashPlan
from gtpslam_env.log import EpisodeLog


def play_episode(
    config: dict[str, Any] | None = None,
    seed: int | None = 0,
    *,
    method: str = "ibr",
    render_mode: str | None = None,
    **solver_options: Any,
) -> EpisodeLog:
    """Run one episode of the PettingZoo environment with all vehicles played by Nash
    agents and return its :class:`~gtpslam_env.log.EpisodeLog`.

    The drivers solve the game with their true objectives from their true (perturbed)
    initial states (one solve shared by all); the simulator adds its process noise.
    ``config``: environment overrides; ``seed``: the episode's seed.
    """
    import gtpslam_env

    env = gtpslam_env.parallel_env(config=config, render_mode=render_mode)
    try:
        observations, _ = env.reset(seed=seed)
        plan = NashPlan(env.scenario.true_game, method=method, **solver_options)
        drivers = {agent: NashAgent(plan, i) for i, agent in enumerate(env.possible_agents)}
        while env.agents:
            actions = {agent: drivers[agent](observations[agent]) for agent in env.agents}
            observations, *_ = env.step(actions)
        return env.episode_log
    finally:
        env.close()
