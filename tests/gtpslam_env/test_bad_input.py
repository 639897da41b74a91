"""Bad input gets a clear error naming the value and what was expected."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import gtpslam_env
from gtpslam_env.config import ConfigError
from gtpslam_env.highway.errors import ActionError, AgentKeyError, EpisodeOverError


@pytest.fixture
def penv():
    env = gtpslam_env.parallel_env()
    env.reset(seed=0)
    return env


def zeros(env):
    return {a: np.zeros(1, dtype=np.float32) for a in env.agents}


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.array([np.nan], dtype=np.float32), r"actions\['vehicle_1'\] = nan is not finite"),
        (np.array([np.inf]), r"= inf is not finite: expected a yaw rate"),
        (-np.inf, r"= -inf is not finite"),
        (np.zeros(2), r"has shape \(2,\).*expected shape \(1,\)"),
        (np.zeros((1, 1)), r"has shape \(1, 1\)"),
        ("0.1", r"is not numeric"),
        (None, r"is not numeric"),
    ],
)
def test_parallel_bad_action_values(penv, action, message):
    actions = zeros(penv)
    actions["vehicle_1"] = action
    with pytest.raises(ActionError, match=message):
        penv.step(actions)
    assert issubclass(ActionError, ValueError)
    assert penv.sim.k == 0  # nothing was applied


def test_parallel_missing_and_unknown_agents(penv):
    actions = zeros(penv)
    del actions["vehicle_2"]
    with pytest.raises(AgentKeyError, match=r"no action for agent 'vehicle_2'") as info:
        penv.step(actions)
    assert isinstance(info.value, KeyError)
    assert "vehicle_2" in str(info.value) and not str(info.value).startswith('"')
    actions = {**zeros(penv), "vehicle_9": np.zeros(1)}
    with pytest.raises(AgentKeyError, match=r"unknown agent 'vehicle_9'.*possible agents"):
        penv.step(actions)
    with pytest.raises(ActionError, match="expected a dict"):
        penv.step([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(AgentKeyError, match="unknown agent 'ego'"):
        penv.observation_space("ego")
    with pytest.raises(AgentKeyError, match="unknown agent"):
        penv.action_space(0)


def test_parallel_out_of_range_actions_are_clipped(penv):
    actions = zeros(penv)
    actions["vehicle_0"] = np.array([7.0])
    actions["vehicle_1"] = -3  # a plain number is accepted too
    penv.step(actions)
    np.testing.assert_array_equal(penv.episode_log.controls[:, 0], [0.5, -0.5, 0.0, 0.0])


def test_parallel_step_before_reset_and_after_the_end():
    env = gtpslam_env.parallel_env(config={"horizon": 3})
    with pytest.raises(EpisodeOverError, match="reset"):
        env.step({})
    env.reset(seed=0)
    for _ in range(3):
        env.step(zeros(env))
    assert env.agents == []
    with pytest.raises(EpisodeOverError, match=r"episode is over.*reset") as info:
        env.step({a: np.zeros(1) for a in env.possible_agents})
    assert isinstance(info.value, RuntimeError)
    env.reset(seed=1)  # and a new episode works
    env.step(zeros(env))


def test_actions_for_finished_agents_are_ignored():
    config = {
        "start_lanes": [0, 1, 2],
        "start_offsets": [0.0, 0.0, 60.0],
        "lane_changes": [],
        "initial_state_std": [0.0, 0.0, 0.0],
    }
    env = gtpslam_env.parallel_env(config=config)
    env.reset(seed=0)
    while env.agents == env.possible_agents:  # drive vehicle_0 off the road
        env.step({"vehicle_0": np.array([-0.5]), "vehicle_1": np.zeros(1), "vehicle_2": np.zeros(1)})
    assert env.agents == ["vehicle_1", "vehicle_2"]
    env.step({a: np.zeros(1) for a in env.possible_agents})


def test_single_bad_actions_and_end():
    env = gym.make("gtpslam_env/Highway-v0", config={"horizon": 2})
    env.reset(seed=0)
    with pytest.raises(ActionError, match=r"action = nan is not finite"):
        env.step(np.array([np.nan], dtype=np.float32))
    with pytest.raises(ActionError, match=r"action has shape \(3,\)"):
        env.step(np.zeros(3, dtype=np.float32))
    env.step(np.array([2.0], dtype=np.float32))
    assert env.unwrapped.episode_log.controls[0, 0] == 0.5
    env.step(np.zeros(1, dtype=np.float32))
    with pytest.raises(EpisodeOverError, match="over"):
        env.step(np.zeros(1, dtype=np.float32))
    with pytest.raises(EpisodeOverError, match="reset"):
        gtpslam_env.envs.HighwaySlamEnv().step(np.zeros(1))


def test_opponent_returning_nan_is_named(monkeypatch):
    from gtpslam_env import opponents

    # a registered policy (the built-in ones step through their batched forms and never return NaN)
    monkeypatch.setitem(opponents.OPPONENTS, "open-loop", ("tests.helpers", "StepRecorder"))
    env = gym.make(
        "gtpslam_env/Highway-v0", config={"opponent": "open-loop", "opponent_options": {"rate": float("nan")}}
    )
    env.reset(seed=0)
    with pytest.raises(ActionError, match="opponent vehicle_1"):
        env.step(np.zeros(1, dtype=np.float32))


def test_bad_config_and_render_mode():
    with pytest.raises(ConfigError, match=r"unknown config key 'noise'.*did you mean 'noise_std'"):
        gtpslam_env.parallel_env(config={"noise": 1.0})
    with pytest.raises(ConfigError, match=r"config\['sensing_range'\] = -1"):
        gym.make("gtpslam_env/Highway-v0", config={"sensing_range": -1})
    with pytest.raises(ValueError, match=r"render_mode = 'rgb'.*'rgb_array'"):
        gtpslam_env.parallel_env(render_mode="rgb")


def test_simulation_step_before_start_is_a_clear_error():
    from gtpslam_env.config import validate_config
    from gtpslam_env.simulation import Simulation

    with pytest.raises(EpisodeOverError, match="reset"):
        Simulation(validate_config()).step(np.zeros(4))


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("observation", "box", "one of 'dict', 'flat'"),
        ("observation", None, "one of 'dict', 'flat'"),
        ("reward_progress_weight", -1.0, "a number >= 0.0"),
        ("reward_cost_weight", float("nan"), "a finite number"),
        ("reward_cost_scale", 0.0, "a number > 0.0"),
        ("reward_cost_scale", "10", "a number"),
        ("collision_penalty", True, "a number"),
        ("off_road_penalty", -5, "a number >= 0.0"),
    ],
)
def test_bad_reward_weights_and_observation_mode(key, value, expected):
    message = rf"config\['{key}'\] = .* is invalid: expected {expected}"
    with pytest.raises(ConfigError, match=message):
        gtpslam_env.parallel_env(config={key: value})
    with pytest.raises(ConfigError, match=message):
        gym.make("gtpslam_env/Highway-v0", config={key: value})


def test_configure_cannot_switch_the_observation_mode():
    env = gym.make("gtpslam_env/Highway-v0", config={"opponent": None}).unwrapped
    with pytest.raises(ConfigError, match="observation or action spaces"):
        env.configure({"observation": "flat"})
    env.configure({"collision_penalty": 5.0})  # reward weights keep the spaces
    assert env.config["collision_penalty"] == 5.0
