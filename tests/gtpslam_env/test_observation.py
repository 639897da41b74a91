"""What a vehicle observes: lane targets, progress, and the flat Box for SuperSuit-style pipelines."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import gtpslam_env
from agents import LaneKeepingAgent
from gtpslam_env import opponents
from gtpslam_env.observation import OBSERVATION_KEYS, flat_layout, lane_target_table, unflatten
from tests.helpers import lane_keeping_drivers


@pytest.mark.slow
def test_lane_target_and_progress_show_the_plan_and_the_time():
    env = gtpslam_env.parallel_env(config={"normalize_observation": False})
    observations, _ = env.reset(seed=0)
    # default plan: vehicle_0 from lane 1 (y = 4) to lane 0 at step 40; vehicle_2 from 2 to 1 at step 90
    np.testing.assert_allclose(observations["vehicle_0"]["lane_target"], [4.0, 0.0, 40 * 0.2])
    np.testing.assert_allclose(observations["vehicle_2"]["lane_target"], [8.0, 4.0, 90 * 0.2])
    assert observations["vehicle_0"]["progress"][0] == 0.0
    drivers = lane_keeping_drivers(env)
    for k in range(1, 167):
        observations, *_ = env.step({a: drivers[a](observations[a]) for a in env.agents})
        target = observations["vehicle_0"]["lane_target"]
        assert observations["vehicle_0"]["progress"][0] == pytest.approx(k / 166)
        if k < 40:
            np.testing.assert_allclose(target, [4.0, 0.0, (40 - k) * 0.2])
        else:  # no change left: the target stays, the time is what is left of the episode
            np.testing.assert_allclose(target, [0.0, 0.0, (166 - k) * 0.2])
    np.testing.assert_array_equal(
        env.scenario.true_game.lane_targets[:, -1], [observations[a]["lane_target"][0] for a in env.possible_agents]
    )


def test_lane_target_table_with_several_changes_and_offsets():
    targets = np.array([[1.0, 1.0, 5.0, 5.0, 2.0], [0.5, 0.5, 0.5, 0.5, 0.5]])
    table = lane_target_table(targets, dt=0.5)
    np.testing.assert_allclose(table[:, 0], [[1, 5, 1.0], [1, 5, 0.5], [5, 2, 1.0], [5, 2, 0.5], [2, 2, 0.0]])
    np.testing.assert_allclose(table[:, 1], [[0.5, 0.5, 2.0], [0.5, 0.5, 1.5], [0.5, 0.5, 1.0], [0.5, 0.5, 0.5],
                                             [0.5, 0.5, 0.0]])  # fmt: skip


def test_flat_observation_is_one_box_with_the_documented_layout():
    env = gtpslam_env.parallel_env(config={"observation": "flat"})
    dict_env = gtpslam_env.parallel_env()
    observations, _ = env.reset(seed=3)
    dict_observations, _ = dict_env.reset(seed=3)
    space = env.observation_space("vehicle_0")
    assert all(env.observation_space(a) == space for a in env.possible_agents)  # the same for every agent
    assert isinstance(space, gym.spaces.Box) and space.shape == (7 + 3 * 20 + 3 * 3,) and space.dtype == np.float32
    layout = flat_layout(env.config)
    assert list(layout) == list(OBSERVATION_KEYS)
    assert layout["state"][0] == slice(0, 3) and layout["lane_target"][0] == slice(3, 6)
    assert layout["progress"][0] == slice(6, 7) and layout["landmarks"][0] == slice(7, 47)
    assert layout["vehicles_mask"][0] == slice(73, 76)
    for agent, flat in observations.items():
        assert flat in space
        back = unflatten(flat, env.config)
        for key, value in dict_observations[agent].items():
            np.testing.assert_allclose(back[key], value.astype(np.float32), rtol=1e-6, err_msg=key)
    with pytest.raises(ValueError, match="shape"):
        unflatten(np.zeros(5), env.config)


@pytest.mark.slow
def test_lane_keeping_drives_the_same_from_flat_and_dict_observations():
    logs = []
    for mode in ("dict", "flat"):
        env = gtpslam_env.parallel_env(config={"observation": mode})
        observations, _ = env.reset(seed=1)
        drivers = lane_keeping_drivers(env)
        while env.agents:
            observations, _, terminations, truncations, _ = env.step(
                {a: drivers[a](observations[a]) for a in env.agents}
            )
            assert not any(terminations.values())
        logs.append(env.episode_log)
    np.testing.assert_allclose(logs[0].states, logs[1].states, atol=1e-4)  # float32 rounding only


@pytest.mark.slow
def test_flat_gymnasium_env_terminates_and_truncates_distinctly():
    env = gym.make("gtpslam_env/Highway-v0", config={"observation": "flat", "opponent": "lane-keeping"})
    observation, _ = env.reset(seed=0)
    assert observation in env.observation_space and observation.shape == (76,)
    ego = LaneKeepingAgent(env.unwrapped.scenario, 0)
    terminated = truncated = False
    while not (terminated or truncated):
        observation, _, terminated, truncated, _ = env.step(ego(observation))
    assert truncated and not terminated
    env.reset(seed=0)
    terminated = truncated = False
    while not (terminated or truncated):
        observation, _, terminated, truncated, info = env.step(np.array([0.5], dtype=np.float32))
    assert terminated and not truncated and info["off_road"]


def test_opponents_asking_for_the_world_state_get_the_true_states(monkeypatch):
    from tests.helpers import WorldStateRecorder

    monkeypatch.setitem(opponents.OPPONENTS, "nash", ("tests.helpers", "WorldStateRecorder"))
    monkeypatch.setattr(WorldStateRecorder, "built", [])
    env = gym.make("gtpslam_env/Highway-v0", config={"opponent": "nash", "horizon": 6, "observation": "flat"})
    env.reset(seed=0)
    for _ in range(6):
        env.step(np.array([0.1], dtype=np.float32))
    states = env.unwrapped.episode_log.states  # (N, K+1, 3)
    assert [p.agent_index for p in WorldStateRecorder.built] == [1, 2, 3]
    for policy in WorldStateRecorder.built:
        assert policy.steps == list(range(6))
        np.testing.assert_array_equal(np.stack(policy.world_states), states[:, :6].transpose(1, 0, 2))


@pytest.mark.slow
def test_max_episode_steps_is_registered_and_can_follow_a_longer_horizon():
    env = gym.make("gtpslam_env/Highway-v0", config={"opponent": None})
    assert env.spec.max_episode_steps == 166
    config = {"opponent": "lane-keeping", "horizon": 200}
    env = gym.make("gtpslam_env/Highway-v0", config=config, max_episode_steps=200)
    observation, _ = env.reset(seed=0)
    ego = LaneKeepingAgent(env.unwrapped.scenario, 0)
    done, steps = False, 0
    while not done:
        observation, _, terminated, truncated, _ = env.step(ego(observation))
        steps, done = steps + 1, terminated or truncated
    assert steps == 200 and truncated and not terminated
