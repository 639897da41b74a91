"""Nash episodes: every vehicle driven by its share of a Nash equilibrium, open loop or in feedback.

The benchmark's episodes and the estimator tests come from :func:`play_episode`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from agents.nash import NashAgent, NashPlan
from gtpslam_env.benchmark.presets import DRIVERS
from gtpslam_env.log import EpisodeLog
from gtpslam_env.problem import FEEDBACK_LAW_KEYS


def play_episode(
    config: dict[str, Any] | None = None,
    seed: int | None = 0,
    *,
    method: str = "ibr",
    drivers: str | None = None,
    render_mode: str | None = None,
    **solver_options: Any,
) -> EpisodeLog:
    """Run one episode of the PettingZoo environment with all vehicles played by Nash
    drivers and return its :class:`~gtpslam_env.log.EpisodeLog`.

    ``drivers``: ``None`` (default) is the scenario's default drivers
    (:attr:`gtpslam_env.scenarios.ScenarioSpec.drivers`: ``"open-loop"`` for the paper's highway).
    ``drivers="open-loop"``: the drivers solve the game with their true
    objectives from their true (perturbed) initial states (one solve shared by all) and
    replay that plan; the simulator's process noise makes the world depart from it.
    ``drivers="feedback"``: every vehicle, ego included, plays its feedback Nash strategy
    (:class:`agents.feedback.FeedbackNash`, solved once per scenario content from the
    nominal starts and cached across seeds) on the true states, which corrects the
    process noise and the start perturbation. ``config``: environment overrides;
    ``seed``: the episode's seed. The log records ``drivers`` (:attr:`EpisodeLog.drivers`), so
    its problem tells the estimators the driver model.
    """
    import gtpslam_env

    if drivers is None:
        from gtpslam_env.config import validate_config
        from gtpslam_env.scenarios import SCENARIOS

        drivers = SCENARIOS[validate_config(config)["scenario"]].drivers
    if drivers not in DRIVERS:
        raise ValueError(f"drivers must be one of {DRIVERS}, got {drivers!r}")
    env = gtpslam_env.parallel_env(config=config, render_mode=render_mode)
    try:
        observations, _ = env.reset(seed=seed)
        if drivers == "feedback":
            from agents.feedback import feedback_strategies

            strategies = feedback_strategies(env.scenario, method, **solver_options)
            index = {agent: i for i, agent in enumerate(env.possible_agents)}
            k = 0
            while env.agents:
                active = np.zeros(len(index), dtype=bool)
                active[[index[a] for a in env.agents]] = True
                u = strategies.controls(k, env.state(), active, seed=seed)
                observations, *_ = env.step({a: np.array([u[index[a]]], dtype=np.float32) for a in env.agents})
                k += 1
            law = {key: getattr(strategies, key) for key in FEEDBACK_LAW_KEYS}  # as they drove, for the estimators
            return replace(env.episode_log, drivers=drivers, feedback_law=law)
        plan = NashPlan(env.scenario.true_game, method=method, **solver_options)
        players = {agent: NashAgent(plan, i) for i, agent in enumerate(env.possible_agents)}
        while env.agents:
            actions = {agent: players[agent](observations[agent]) for agent in env.agents}
            observations, *_ = env.step(actions)
        return replace(env.episode_log, drivers=drivers)
    finally:
        env.close()
