"""What a vehicle observes: lane targets, progress, and the flat Box for SuperSuit-style pipelines."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import gtpslam_env
from agents import LaneKeepingAgent
from gtpslam_env import opponents
from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.observation import (
    OBSERVATION_KEYS,
    active_normalization,
    flat_layout,
    lane_target_table,
    normalization,
    observation_spaces,
    physical,
    unflatten,
)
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

    monkeypatch.setitem(opponents.OPPONENTS, "open-loop", ("tests.helpers", "WorldStateRecorder"))
    monkeypatch.setattr(WorldStateRecorder, "built", [])
    env = gym.make("gtpslam_env/Highway-v0", config={"opponent": "open-loop", "horizon": 6, "observation": "flat"})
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


# --- normalisation (config["normalize_observation"], on by default) ---------------------------


def play_both(config: dict, seed: int, steps: int = 30):
    """The same episode (lane-keeping drivers, which read observations in metres) with and
    without normalisation: the two envs and every step's observations."""
    runs = []
    for normalize in (True, False):
        env = gtpslam_env.parallel_env(config={**config, "normalize_observation": normalize})
        observations, _ = env.reset(seed=seed)
        drivers = lane_keeping_drivers(env)
        records = [observations]
        while env.agents and len(records) <= steps:
            observations, *_ = env.step({a: drivers[a](observations[a]) for a in env.agents})
            records.append(observations)
        runs.append((env, records))
    return runs


@pytest.mark.parametrize("mode", ["dict", "flat"])
def test_normalised_observation_is_the_physical_one_scaled_by_the_documented_constants(mode):
    (env, scaled), (raw_env, raw) = play_both({"observation": mode}, seed=4)
    assert env.config["normalize_observation"] and not raw_env.config["normalize_observation"]
    # the same episode (the flat mode's float32 rounding differs a little between the units)
    np.testing.assert_allclose(env.episode_log.states, raw_env.episode_log.states, rtol=0, atol=1e-5)
    norm = normalization(env.config)
    cfg = env.config
    half_road = cfg["lanes_count"] * cfg["lane_width"] / 2
    np.testing.assert_allclose(norm.scale["state"], [cfg["road_length"] / 2, half_road, np.pi])
    np.testing.assert_allclose(norm.offset["state"], [cfg["road_length"] / 2, (cfg["lanes_count"] - 1) * 2.0, 0.0])
    np.testing.assert_allclose(norm.scale["landmarks"], [cfg["sensing_range"], np.pi])
    np.testing.assert_allclose(norm.scale["vehicles"], [5 * cfg["speed"], 2 * half_road])
    flat = mode == "flat"
    tol, back_tol = (1e-6, 1e-3) if flat else (1e-12, 1e-9)  # float32 in the flat mode
    for step, (obs, raw_obs) in enumerate(zip(scaled, raw, strict=True)):
        for agent in obs:
            got = unflatten(obs[agent], cfg) if flat else obs[agent]
            physical_obs = unflatten(raw_obs[agent], cfg) if flat else raw_obs[agent]
            expected = norm.apply(physical_obs)
            back = physical(obs[agent], cfg)
            for key in OBSERVATION_KEYS:
                np.testing.assert_allclose(got[key], expected[key], rtol=tol, atol=tol, err_msg=f"{step} {key}")
                np.testing.assert_allclose(back[key], physical_obs[key], rtol=1e-6, atol=back_tol, err_msg=key)
            assert obs[agent] in env.observation_space(agent)
            # about [-1, 1]: the state (on the road), lane targets, bearings, ranges, nearby vehicles
            assert max(np.abs(v).max() for v in got.values()) < 1.5, (step, agent)


def test_normalised_spaces_are_the_physical_bounds_scaled_and_masks_are_float():
    cfg = validate_config({})
    raw = observation_spaces({**cfg, "normalize_observation": False})
    scaled = observation_spaces(cfg)
    norm = normalization(cfg)
    low = norm.apply({k: s.low for k, s in raw.items()})
    high = norm.apply({k: s.high for k, s in raw.items()})
    for key, space in scaled.items():
        assert space.dtype == np.float64, key
        np.testing.assert_array_equal(space.low, low[key])
        np.testing.assert_array_equal(space.high, high[key])
    assert scaled["state"].low[2] == -1.0 and scaled["state"].high[2] == 1.0  # heading over π
    assert scaled["landmarks_mask"] == gym.spaces.Box(0.0, 1.0, (20,), np.float64)
    assert raw["vehicles_mask"] == gym.spaces.Box(0.0, 1.0, (3,), np.float64)  # float in either units
    env = gym.make("gtpslam_env/Highway-v0", config={"opponent": None})
    observation, _ = env.reset(seed=0)
    assert observation["landmarks_mask"].dtype == np.float64 and set(np.unique(observation["landmarks_mask"])) <= {0, 1}
    # the road's edges map to ±1 in y
    road_edges = np.array([-cfg["lane_width"] / 2, (cfg["lanes_count"] - 0.5) * cfg["lane_width"]])
    np.testing.assert_allclose(norm.apply({"state": np.stack([[0, y, 0] for y in road_edges])})["state"][:, 1], [-1, 1])


def test_normalisation_follows_the_config_and_its_key_is_validated():
    cfg = validate_config({"sensing_range": None, "vehicle_sensing_range": 40.0, "road_length": 600.0})
    norm = normalization(cfg)
    np.testing.assert_allclose(norm.scale["landmarks"], [600.0, np.pi])  # unlimited sensing: the road length
    np.testing.assert_allclose(norm.scale["vehicles"][0], 40.0)  # a shorter vehicle sensing range wins
    assert active_normalization({**cfg, "normalize_observation": False}) is None
    with pytest.raises(ConfigError, match="normalize_observation.*True or False"):
        validate_config({"normalize_observation": "yes"})


def test_lane_keeping_drives_the_same_from_normalised_and_physical_observations():
    for mode in ("dict", "flat"):
        episodes = []
        for normalize in (True, False):
            env = gym.make(
                "gtpslam_env/Highway-v0",
                config={"observation": mode, "normalize_observation": normalize, "opponent": "lane-keeping"},
            )
            observation, _ = env.reset(seed=5)
            ego = LaneKeepingAgent(env.unwrapped.scenario, 0)
            done = False
            while not done:
                observation, _, terminated, truncated, _ = env.step(ego(observation))
                done = terminated or truncated
            assert truncated and not terminated
            episodes.append(env.unwrapped.episode_log.states)
        np.testing.assert_allclose(episodes[0], episodes[1], rtol=0, atol=1e-4 if mode == "flat" else 1e-9)


@pytest.mark.parametrize("config", [{}, {"road_shape": "ring"}])
def test_normalisation_of_a_batch_is_the_broadcast_expression_bit_for_bit(config):
    """``apply`` and ``invert`` take each column alone (for speed on a batch of worlds): the same numbers as
    ``(v − offset) / scale`` and ``v · scale + offset`` broadcast, for one vehicle's vectors and batches alike,
    float32 inputs included, and new arrays."""
    norm = normalization(validate_config(config))
    rng = np.random.default_rng(3)
    for lead in [(), (1,), (5,), (1024,), (64, 20), (256, 20)]:  # the last by columns
        for key, scale in norm.scale.items():
            offset = norm.offset[key]
            for dtype in (np.float64, np.float32):
                v = (rng.normal(size=(*lead, scale.size)) * 50).astype(dtype)
                got = norm.apply({key: v})[key]
                want = (v - offset) / scale if np.any(offset) else v / scale
                assert got.dtype == want.dtype and not np.shares_memory(got, v)
                np.testing.assert_array_equal(got, want, err_msg=f"{key} {lead} {dtype}")
                back = norm.invert({key: v})[key]
                np.testing.assert_array_equal(back, v.astype(float) * scale + offset, err_msg=f"{key} {lead}")
    masks = {"landmarks_mask": np.ones((4, 20))}
    assert norm.apply(masks)["landmarks_mask"] is masks["landmarks_mask"]  # unscaled keys pass as they are
