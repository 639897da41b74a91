"""The Gymnasium single-agent env: registration, env_checker, opponents, consistency with the ParallelEnv."""

from __future__ import annotations

import doctest
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gtpslam_env
from agents import LaneKeepingAgent
from gtpslam_env import opponents
from gtpslam_env.config import ConfigError
from tests.helpers import assert_same, logs_equal, run_parallel


def play(env, seed: int, ego=None):
    observation, info = env.reset(seed=seed)
    ego = ego or LaneKeepingAgent(env.unwrapped.scenario, 0)
    records = [(observation, info)]
    done = False
    while not done:
        observation, reward, terminated, truncated, info = env.step(ego(observation))
        records.append((observation, reward, terminated, truncated, info))
        done = terminated or truncated
    return records


@pytest.mark.parametrize(
    "modules, forbidden",
    [
        # importing the package imports no simulator, agents or estimators
        ("gtpslam_env", ("agents", "estimators", "highway_env", "pygame")),
        # the simulator and its models import no highway-env
        (
            "gtpslam_env.simulation, gtpslam_env.observation, gtpslam_env.reward, gtpslam_env.recorder, "
            "agents.scripted",
            ("highway_env", "pygame"),
        ),
    ],
    ids=["the package", "the simulator"],
)
@pytest.mark.slow
def test_imports_stay_light(modules, forbidden):
    import subprocess

    code = (
        f"import sys, {modules}; bad = [m for m in sys.modules if m.split('.')[0] in {forbidden!r}]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert result.returncode == 0, result.stdout + result.stderr


@pytest.mark.slow
def test_check_env_passes():
    env = gym.make("gtpslam_env/Highway-v0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker reports most problems as warnings
        warnings.filterwarnings("ignore", message=".*infinity.*")  # noisy returns are unbounded, on purpose
        check_env(env.unwrapped)
    env.close()


@pytest.mark.slow
def test_registration_spaces_and_episode():
    env = gym.make("gtpslam_env/Highway-v0", config={"noise_std": 0.2})
    assert env.spec.max_episode_steps == 166  # the default horizon
    assert env.observation_space["landmarks"].shape == (20, 2)
    assert env.action_space.shape == (1,)
    records = play(env, seed=0)
    assert len(records) == 167
    observation, reward, terminated, truncated, info = records[-1]
    assert truncated and not terminated
    assert info.keys() == {"step", "collision", "off_road", "stage_cost"}
    assert (info["step"], info["collision"], info["off_road"]) == (166, False, False)
    for obs, *_ in records:
        assert obs in env.observation_space
    log = env.unwrapped.episode_log
    assert log.states.shape == (4, 167, 3)
    with pytest.raises(RuntimeError, match="over"):
        env.step(np.zeros(1, dtype=np.float32))


LANE_KEEPING = {"opponent": "lane-keeping"}


@pytest.mark.slow
def test_single_env_is_the_ego_view_of_the_parallel_env():
    records = play(gym.make("gtpslam_env/Highway-v0", config=LANE_KEEPING), seed=5)
    parallel, parallel_log = run_parallel(config=LANE_KEEPING, seed=5)
    env = gym.make("gtpslam_env/Highway-v0", config=LANE_KEEPING)
    play(env, seed=5)
    logs_equal(env.unwrapped.episode_log, parallel_log)
    for single, multi in zip(records[1:], parallel[1:], strict=True):
        assert_same(single[0], multi[0]["vehicle_0"])
        assert single[1] == multi[1]["vehicle_0"]


@pytest.mark.slow
def test_terminates_when_the_ego_leaves_the_road():
    env = gym.make("gtpslam_env/Highway-v0")
    records = play(env, seed=0, ego=lambda obs: np.array([-0.5], dtype=np.float32))
    _, _, terminated, truncated, info = records[-1]
    assert terminated and not truncated and info["off_road"] and not info["collision"]
    assert info["step"] < 40
    assert env.unwrapped.episode_log.steps == info["step"]


@pytest.mark.slow
def test_random_opponents_are_seeded():
    config = {"opponent": "random", "opponent_options": {"max_yaw_rate": 0.05}}
    a = play(gym.make("gtpslam_env/Highway-v0", config=config), seed=2)
    b = play(gym.make("gtpslam_env/Highway-v0", config=config), seed=2)
    assert_same(a, b)
    env = gym.make("gtpslam_env/Highway-v0", config=config)
    play(env, seed=2)
    controls = env.unwrapped.episode_log.controls
    assert np.all(np.abs(controls[1:]) <= 0.05) and np.std(controls[1:]) > 0.01
    assert not np.array_equal(controls[1], controls[2])  # each vehicle draws its own sequence


def test_straight_opponents():
    env = gym.make("gtpslam_env/Highway-v0", config={"opponent": None, "horizon": 10})
    play(env, seed=0)
    assert np.all(env.unwrapped.episode_log.controls[1:] == 0.0)


def test_unknown_opponent_is_a_clear_error():
    with pytest.raises(ConfigError, match="'kamikaze' is not a known opponent") as info:
        gym.make("gtpslam_env/Highway-v0", config={"opponent": "kamikaze"})
    assert all(repr(name) in str(info.value) for name in opponents.names())
    assert {"lane-keeping", "open-loop", "random"} <= set(opponents.names())


def test_unavailable_opponent_module_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(opponents.OPPONENTS, "open-loop", ("agents.not_written_yet", "NashAgent"))
    with pytest.raises(ConfigError, match="agents.not_written_yet.NashAgent"):
        gym.make("gtpslam_env/Highway-v0", config={"opponent": "open-loop"})


def test_opponent_protocol_from_scenario_and_step(monkeypatch):
    from tests.helpers import StepRecorder

    monkeypatch.setitem(opponents.OPPONENTS, "open-loop", ("tests.helpers", "StepRecorder"))
    monkeypatch.setattr(StepRecorder, "built", [])
    env = gym.make(
        "gtpslam_env/Highway-v0", config={"opponent": "open-loop", "opponent_options": {"rate": 0.01}, "horizon": 5}
    )
    play(env, seed=0)
    assert [p.agent_index for p in StepRecorder.built] == [1, 2, 3]
    assert all(p.steps == [0, 1, 2, 3, 4] for p in StepRecorder.built)
    np.testing.assert_allclose(env.unwrapped.episode_log.controls[1:], 0.01)


def test_bad_opponent_options_are_a_clear_error():
    env = gym.make("gtpslam_env/Highway-v0", config={**LANE_KEEPING, "opponent_options": {"gain": 1.0}})
    with pytest.raises(ConfigError, match="gain"):
        env.reset(seed=0)


def test_configure_keeps_spaces():
    env = gym.make("gtpslam_env/Highway-v0", config=LANE_KEEPING).unwrapped
    env.configure({"noise_std": 2.0})
    env.reset(seed=0)
    assert env.episode_log.landmark_returns.std[0, 0] == 2.0
    with pytest.raises(ConfigError, match="spaces"):
        env.configure({"landmarks_count": 5})
    with pytest.raises(ConfigError, match="kamikaze"):
        env.configure({"opponent": "kamikaze"})
    assert env.env_config["opponent"] == "lane-keeping" and env.env_config["noise_std"] == 2.0
    env.reset(seed=0)


@pytest.mark.slow
def test_docstring_examples_run():
    from gtpslam_env.envs import parallel, single

    for module in (single, parallel):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert result.attempted > 0 and result.failed == 0, module.__name__


def test_parallel_env_factory_and_exports():
    env = gtpslam_env.parallel_env(config={"landmarks_count": 3})
    assert env.observation_space("vehicle_0")["landmarks"].shape == (3, 2)
    assert gtpslam_env.EpisodeLog is gtpslam_env.log.EpisodeLog
    assert issubclass(gtpslam_env.LogFormatError, ValueError)
