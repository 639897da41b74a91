"""The RL tasks (config key ``task``): the config layer and its errors, the Gymnasium ids, and per
task that lane keeping does not finish, that a driver who does what the task asks finishes, and
that finishing pays most."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import gtpslam_env
from agents.scripted import lane_keeping_yaw_rate, road_lane_keeping_yaw_rate
from gtpslam_env.config import ConfigError, default_config, validate_config
from gtpslam_env.evaluation import EVALUATION_SEED
from gtpslam_env.observation import physical
from gtpslam_env.scenarios import ROAD_BARRIER, TASKS, task_names

# a driver that does what each task asks: lane keeping on a lane schedule [(from step, lane)]
# (overtake: out to the free lane 2 at once, back to lane 1 after passing; merge-in: merge
# once the car beside has gone by; lane-change: the planned change, 20 steps late, once the
# car beside has been passed; thread: out to lane 2 at once, back once past the car in lane 1;
# pass-twice: the first pass on the inside, the second on the outside)
SOLUTIONS = {
    "overtake": [(0, 1), (3, 2), (45, 1)],
    "merge-in": [(0, 0), (28, 1)],
    "lane-change": [(0, 1), (60, 0)],
    "thread": [(0, 2), (28, 1)],
    "pass-twice": [(0, 1), (20, 2), (62, 1), (162, 0), (207, 1)],
}
SEEDS = (EVALUATION_SEED, EVALUATION_SEED + 1, 7)


def _drive(task: str, policy, seed: int, config: dict | None = None) -> tuple[float, bool, bool, bool]:
    """(return, finished, collision, off_road) of one episode of ``task`` driven by ``policy(obs, k, scenario)``
    (``config``: on top of the task's)."""
    env = gym.make(TASKS[task].gym_id, config=config)
    observation, _ = env.reset(seed=seed)
    scenario = env.unwrapped.scenario
    total, k, done, info = 0.0, 0, False, {}
    while not done:
        action = np.asarray(policy(observation, k, scenario), dtype=np.float32).reshape(1)
        observation, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        k += 1
        done = terminated or truncated
    env.close()
    return total, bool(truncated and not terminated), bool(info["collision"]), bool(info["off_road"])


def _keep(state, target: float, scenario) -> float:
    """The lane-keeping law to lateral offset ``target`` (on the ring, in the road's frame)."""
    if scenario.road.kind == "straight":
        return float(lane_keeping_yaw_rate(state[1], state[2], target, 0.06, 2.7, 0.5))
    speed, dt = float(scenario.true_game.speed[0]), float(scenario.config["dt"])
    return float(road_lane_keeping_yaw_rate(scenario.road, state, target, speed, dt, (0.06, 2.7, 0.5)))


def _schedule(task: str):
    plan = SOLUTIONS[task]

    def policy(observation, k, scenario):
        state = physical(observation, scenario.config)["state"]
        lane = [lane for start, lane in plan if k >= start][-1]
        return _keep(state, lane * scenario.config["lane_width"], scenario)

    return policy


def _lane_keeping(observation, k, scenario):
    obs = physical(observation, scenario.config)
    return _keep(obs["state"], obs["lane_target"][0], scenario)


def _random(seed: int):
    rng = np.random.default_rng(seed)
    return lambda observation, k, scenario: rng.uniform(-0.5, 0.5)


def _off_the_road(observation, k, scenario):
    return -0.5 if k < 8 else 0.0  # steer right until off the road's edge


# --- the config -----------------------------------------------------------------------


@pytest.mark.parametrize("task", task_names())
def test_a_task_picks_its_scenario_and_layers_on_it(task):
    spec = TASKS[task]
    config = validate_config({"task": task})
    assert config["scenario"] == spec.scenario and config["task"] == task
    assert validate_config(config) == config
    assert validate_config({"task": task, "scenario": spec.scenario}) == config
    scenario = validate_config({"scenario": spec.scenario})
    for key, value in spec.defaults.items():
        assert config[key] == value, key
    # the scenario's road and landmarks stay the scenario's; the user's keys win over the task's
    for key in ("road_length", "lanes_count", "ramp_end", "landmarks_count", "proximity"):
        assert config[key] == scenario[key], key
    assert validate_config({"task": task, "noise_std": 0.5})["noise_std"] == 0.5
    assert validate_config({"task": task, "opponent": "feedback"})["opponent"] == "feedback"
    assert len(config["start_lanes"]) == spec.n_vehicles


def test_no_task_is_the_default_and_changes_nothing():
    assert default_config()["task"] is None
    assert validate_config() == default_config()
    merge = validate_config({"scenario": "merge"})
    assert merge["task"] is None and merge["opponent"] == "feedback"


def test_bad_tasks_are_named():
    with pytest.raises(ConfigError, match="config\\['task'\\] = 'overtaking' is invalid: expected None or one of"):
        validate_config({"task": "overtaking"})
    with pytest.raises(ConfigError, match="'overtake' is a task of scenario 'overtaking', but config\\['scenario'\\]"):
        validate_config({"task": "overtake", "scenario": "merge"})
    with pytest.raises(ConfigError, match="config\\['task'\\] = 3 is invalid"):
        validate_config({"task": 3})
    with pytest.raises(ConfigError, match="speeds"):  # a per-vehicle key of another length than the task's
        validate_config({"task": "merge-in", "speeds": [30.0, 30.0]})


@pytest.mark.parametrize("task", task_names())
def test_each_task_has_a_gymnasium_id_that_passes_the_checker(task):
    spec = TASKS[task]
    env = gym.make(spec.gym_id)
    assert env.unwrapped.config["task"] == task and env.unwrapped.config["scenario"] == spec.scenario
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped, skip_render_check=True)
    env.close()
    with pytest.raises(ConfigError, match="contradicts the task"):
        gtpslam_env.make_env(spec.scenario, config={"task": "other"}, task=task)


# --- headroom and the reward ------------------------------------------------------------


@pytest.mark.parametrize("task", task_names())
def test_lane_keeping_does_not_finish_and_the_tasks_solution_does(task):
    for seed in SEEDS:
        _, finished, collision, _ = _drive(task, _lane_keeping, seed)
        assert not finished and collision, seed  # it keeps its lane plan into another car
        _, finished, collision, off_road = _drive(task, _schedule(task), seed)
        assert finished and not collision and not off_road, seed


def _finishing_pays_most(task: str, config: dict | None = None) -> None:
    for seed in SEEDS:
        finish = _drive(task, _schedule(task), seed, config)
        crash = _drive(task, _lane_keeping, seed, config)
        off_road = _drive(task, _off_the_road, seed, config)
        random = _drive(task, _random(seed), seed, config)
        assert finish[1] and crash[2] and off_road[3] and not random[1]
        assert finish[0] > max(crash[0], off_road[0], random[0]) + 40.0, seed


@pytest.mark.parametrize("task", task_names())
def test_finishing_pays_most(task):
    _finishing_pays_most(task)


# the road barrier (opt-in) charges the reward's stage cost near the road's edge too: finishing must still pay most
@pytest.mark.parametrize("task", [t for t in task_names() if validate_config({"task": t})["road_margin"] is not None])
def test_finishing_pays_most_with_the_road_barrier(task):
    assert validate_config({"task": task, **ROAD_BARRIER})["road_barrier"] is not None
    _finishing_pays_most(task, dict(ROAD_BARRIER))


@pytest.mark.parametrize("task", task_names())
def test_each_task_is_a_pettingzoo_env_with_one_agent_per_vehicle(task):
    from pettingzoo.test import parallel_api_test

    env = gtpslam_env.parallel_env(config={"task": task})
    env.reset(seed=EVALUATION_SEED)
    assert len(env.agents) == TASKS[task].n_vehicles
    assert env.unwrapped.config["task"] == task
    parallel_api_test(gtpslam_env.parallel_env(config={"task": task}), num_cycles=5)
