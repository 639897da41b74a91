"""agents.NashPlannerAgent: the receding-horizon game planner of the ego, from what it observes."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import gtpslam_env  # noqa: F401  (registers the ids)
from agents import NashPlannerAgent
from gtpslam_env.evaluation import BUILTIN_POLICIES, evaluate
from gtpslam_env.scenarios import TASKS

# short, cheap games: two players, a few steps
SMALL = {"horizon": 6, "replan_every": 3, "players": 2}


def _env(config):
    env = gym.make("gtpslam_env/Highway-v0", config=config)
    return env


@pytest.mark.parametrize("mode", [{"observation": "dict"}, {"observation": "flat"}, {"normalize_observation": False}])
def test_it_reads_the_states_from_the_observation_in_every_mode(mode):
    env = _env({"opponent": "lane-keeping", "horizon": 12, **mode})
    observation, _ = env.reset(seed=3)
    agent = NashPlannerAgent(env.unwrapped.scenario, 0, **SMALL)
    seen = agent.states_seen(observation)
    truth = env.unwrapped.states
    assert np.allclose(seen[0], truth[0], atol=1e-5)  # its own state: the observation's true state
    # the others' positions: the noisy returns (σ = 0.1 m), headings its guess (the road's direction)
    assert np.abs(seen[1:, :2] - truth[1:, :2]).max() < 1.0
    assert np.abs(seen[1:, 2] - truth[1:, 2]).max() < 0.1
    env.close()


def test_it_replans_periodically_and_counts_its_planning_time():
    env = _env({"opponent": "lane-keeping", "horizon": 12})
    observation, _ = env.reset(seed=0)
    agent = NashPlannerAgent(env.unwrapped.scenario, 0, replan_distance=None, **SMALL)
    actions = []
    for k in range(12):
        action = agent(observation, k)
        assert action.shape == (1,) and action.dtype == np.float32 and abs(action[0]) <= 0.5
        actions.append(float(action[0]))
        observation, *_ = env.step(action)
    timing = agent.timing
    assert timing.steps == 12 and timing.solves == 4 and timing.forced == 0  # steps 0, 3, 6, 9
    assert timing.seconds > 0 and timing.seconds_per_step == pytest.approx(timing.seconds / 12)
    assert timing.cpu_seconds > 0 and timing.cpu_seconds_per_step == pytest.approx(timing.cpu_seconds / 12)
    assert agent.plan_players.tolist()[0] == 0 and agent.plan_players.size == 2
    assert agent.stats()["solves"] == 4
    env.close()


def test_a_departure_from_the_plan_forces_a_replan():
    env = _env({"opponent": "lane-keeping", "horizon": 8, "normalize_observation": False})
    observation, _ = env.reset(seed=0)
    agent = NashPlannerAgent(env.unwrapped.scenario, 0, horizon=8, replan_every=8, players=2, replan_distance=0.5)
    observation, *_ = env.step(agent(observation, 0))
    agent(observation, 1)
    assert agent.timing.solves == 1
    # the observation says the ego is 2 m off where the plan put it: replan now, not at step 8
    moved = {k: np.array(v, copy=True) for k, v in observation.items()}
    moved["state"] = moved["state"] + np.array([0.0, 2.0, 0.0])
    agent(moved, 2)
    assert agent.timing.solves == 2 and agent.timing.forced == 1 and agent.plan_start == 2
    env.close()


def test_on_a_belief_it_reads_every_vehicle_from_the_estimate():
    from tests.helpers import register_dead_reckoning_online

    name = register_dead_reckoning_online()
    env = _env({"opponent": "lane-keeping", "horizon": 6, "ego_observation": "estimate", "online_estimator": name})
    observation, _ = env.reset(seed=1)
    agent = NashPlannerAgent(env.unwrapped.scenario, 0, **SMALL)
    assert agent._belief
    seen = agent.states_seen(observation)
    assert np.all(np.isfinite(seen))
    assert np.abs(seen[:, :2] - env.unwrapped.states[:, :2]).max() < 5.0
    env.close()


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"horizon": 0}, "horizon must be an integer >= 1"),
        ({"replan_every": 9, "horizon": 5}, "replan_every 9 must be at most the horizon 5"),
        ({"players": 1.5}, "players must be an integer"),
        ({"replan_distance": -1.0}, "replan_distance must be a number > 0"),
        ({"radius": 0}, "radius must be a number > 0"),
        ({"method": "newton"}, "method must be one of"),
    ],
)
def test_bad_options_are_named(options, match):
    from gtpslam_env.config import validate_config
    from gtpslam_env.scenario import make_scenario

    scenario = make_scenario(validate_config({"opponent": "lane-keeping"}), 0)
    with pytest.raises(ValueError, match=match):
        NashPlannerAgent(scenario, 0, **options)
    with pytest.raises(ValueError, match="agent_index 4 is not a vehicle"):
        NashPlannerAgent(scenario, 4)


def test_it_is_the_builtin_nash_planner_of_gtpslam_evaluate():
    assert "nash-planner" in BUILTIN_POLICIES
    result = evaluate("nash-planner", episodes=1, config={"opponent": "lane-keeping", "horizon": 10})
    assert result.policy == "nash-planner" and result.episodes[0].steps == 10 and result.episodes[0].finished


@pytest.mark.slow
@pytest.mark.parametrize("task", ["overtake", "merge-in"])
def test_it_solves_the_tasks_that_lane_keeping_fails(task):
    spec = TASKS[task]
    planner = evaluate("nash-planner", scenario=spec.scenario, episodes=2, config={"task": task})
    lane = evaluate("lane-keeping", scenario=spec.scenario, episodes=2, config={"task": task})
    assert all(e.finished and not e.collision for e in planner.episodes)
    assert not any(e.finished for e in lane.episodes)
