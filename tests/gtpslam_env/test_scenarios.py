"""The scenario suite and per-vehicle speeds: config layering and its errors, the registered ids
and PettingZoo constructors (API checks), the on-ramp road, speeds through the simulator, the
reward and the log."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test

import gtpslam_env
from gtpslam_env import scenarios
from gtpslam_env.config import ConfigError, validate_config, vehicle_speeds
from gtpslam_env.log import EpisodeLog
from gtpslam_env.scenario import make_scenario
from gtpslam_env.simulation import Simulation

SUITE = ("overtaking", "merge", "dense", "ring")
CHEAP = {"opponent": "lane-keeping"}  # API checks need no equilibrium solve


# --- the config ---------------------------------------------------------------------


def test_unknown_scenario_lists_the_choices():
    with pytest.raises(ConfigError, match="'highway', 'overtaking', 'merge', 'dense'"):
        validate_config({"scenario": "roundabout"})


@pytest.mark.parametrize("name", scenarios.names())
def test_each_scenario_validates_and_revalidates_unchanged(name):
    config = validate_config({"scenario": name})
    assert config["scenario"] == name
    assert validate_config(config) == config
    assert len(vehicle_speeds(config)) == len(config["start_lanes"])


def test_highway_is_the_default_config():
    assert validate_config({"scenario": "highway"}) == validate_config() == gtpslam_env.default_config()
    assert validate_config()["speeds"] is None and validate_config()["proximity"] is None


def test_user_keys_override_the_scenario():
    config = validate_config({"scenario": "overtaking", "noise_std": 0.4, "landmarks_count": 5})
    assert config["noise_std"] == 0.4 and config["landmarks_count"] == 5
    assert config["start_lanes"] == scenarios.defaults("overtaking")["start_lanes"]


def test_speeds_of_the_wrong_length_name_the_length_expected():
    with pytest.raises(ConfigError, match="expected a list of 8 speeds.*scenario 'overtaking'"):
        validate_config({"scenario": "overtaking", "speeds": [30.0, 31.0]})
    with pytest.raises(ConfigError, match="expected a list of 4 speeds"):
        validate_config({"speeds": [30.0, 31.0, 29.0]})


def test_a_scenario_contradicted_by_the_vehicle_count_is_an_error():
    with pytest.raises(ConfigError, match="scenario 'dense'"):
        validate_config({"scenario": "dense", "start_lanes": [0, 1]})


def test_scalar_speed_means_all_alike_and_speed_with_speeds_must_agree():
    config = validate_config({"scenario": "overtaking", "speed": 25.0})
    np.testing.assert_array_equal(vehicle_speeds(config), np.full(8, 25.0))
    assert validate_config({"speed": 25.0, "speeds": [25.0] * 4})["speeds"] == [25.0] * 4
    with pytest.raises(ConfigError, match="disagree"):
        validate_config({"speed": 25.0, "speeds": [25.0, 26.0, 25.0, 25.0]})
    with pytest.raises(ConfigError, match="speeds"):
        validate_config({"speeds": [30.0, -1.0, 30.0, 30.0]})


def test_first_vehicles_keeps_the_road_and_the_first_drivers():
    config = validate_config(scenarios.first_vehicles("dense", 8))
    full = validate_config({"scenario": "dense"})
    assert len(config["start_lanes"]) == 8
    assert config["start_offsets"] == full["start_offsets"][:8]
    assert all(c[0] < 8 for c in config["lane_changes"])
    assert config["road_length"] == full["road_length"] and config["lanes_count"] == full["lanes_count"]
    with pytest.raises(ValueError, match="17"):
        scenarios.first_vehicles("dense", 17)


# --- the front ends --------------------------------------------------------------------


@pytest.mark.parametrize("name", SUITE)
def test_the_scenario_ids_are_registered_and_pass_check_env(name):
    spec = scenarios.SCENARIOS[name]
    assert spec.gym_id in gym.registry
    env = gym.make(spec.gym_id, config=CHEAP)
    assert env.unwrapped.env_config["scenario"] == name
    assert env.spec.max_episode_steps == gtpslam_env.horizon(validate_config({"scenario": name}))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the checker reports most problems as warnings
        warnings.filterwarnings("ignore", message=".*infinity.*")  # noisy returns are unbounded, on purpose
        check_env(env.unwrapped, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("name", SUITE)
def test_the_scenario_parallel_envs_pass_the_api_test(name):
    env = gtpslam_env.parallel_env(config={"scenario": name})
    assert len(env.possible_agents) == len(validate_config({"scenario": name})["start_lanes"])
    parallel_api_test(env, num_cycles=60)
    env.close()
    env = gtpslam_env.parallel_env(scenario=name)
    assert env.config["scenario"] == name
    env.close()


def test_a_constructor_scenario_contradicted_by_the_config_is_an_error():
    with pytest.raises(ConfigError, match="contradicts"):
        gtpslam_env.parallel_env(config={"scenario": "dense"}, scenario="merge")
    with pytest.raises(ConfigError, match="contradicts"):
        gym.make("gtpslam_env/Merge-v0", config={"scenario": "dense"})


def test_the_merge_scene_renders_with_its_ramp():
    from gtpslam_env.highway.road import highway_network

    config = validate_config({"scenario": "merge"})
    net = highway_network(config)
    ramp = net.get_lane(("0", "ramp", 0))
    assert ramp.end[0] == pytest.approx(config["ramp_end"])
    env = gtpslam_env.parallel_env(config={**config, **CHEAP}, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (config["screen_height"], config["screen_width"], 3) and frame.std() > 0
    env.close()


# --- the road, the speeds, the reward and the log -------------------------------------------


def test_the_ramp_ends_off_road():
    sc = make_scenario(validate_config({"scenario": "merge"}), 0)
    end = sc.config["ramp_end"]
    states = np.array([[end - 1.0, 0.0, 0.0], [end + 1.0, 0.0, 0.0], [end + 1.0, 4.0, 0.0], [end + 1.0, 1.9, 0.0]])
    np.testing.assert_array_equal(sc.road.off_road(states), [False, True, False, True])
    # the drivers' road limits follow it: a ramp driver's lowest y rises once it is nominally past the end
    g = sc.true_game
    ramp_driver = int(np.flatnonzero(np.asarray(sc.config["start_lanes"]) == 0)[0])
    assert g.road_low[ramp_driver, 0] < 0.0 < g.road_low[ramp_driver, -1]


def test_each_vehicle_drives_at_its_own_speed_and_is_rewarded_per_its_own_step():
    speeds = [24.0, 30.0, 36.0, 27.0]
    config = validate_config({"speeds": speeds, "process_noise_std": [0.0, 0.0, 0.0], "initial_state_std": [0, 0, 0]})
    sim = Simulation(config)
    sim.start(seed=0)
    x0 = sim.states[:, 0].copy()
    out = sim.step(np.zeros(4))
    np.testing.assert_allclose(sim.states[:, 0] - x0, np.asarray(speeds) * config["dt"], rtol=1e-12)
    np.testing.assert_array_less(np.zeros(4), out.rewards)
    # progress is per step length v·dt of each vehicle: equal for all when driving straight
    cost = out.costs / (out.costs + config["reward_cost_scale"]) * config["reward_cost_weight"]
    np.testing.assert_allclose(out.rewards + cost, np.ones(4), rtol=1e-9)
    np.testing.assert_array_equal(sim.game.speed, speeds)


def test_a_log_keeps_per_vehicle_speeds_and_the_traffic_terms(tmp_path):
    config = {"scenario": "merge", "opponent": "lane-keeping", "horizon": 5}
    env = gtpslam_env.parallel_env(config=config)
    env.reset(seed=1)
    while env.agents:
        env.step({a: np.zeros(1, dtype=np.float32) for a in env.agents})
    log = env.episode_log
    loaded = EpisodeLog.load(log.save(tmp_path / "merge.npz"))
    for game, original in ((loaded.true_game, log.true_game), (loaded.nominal_game, log.nominal_game)):
        np.testing.assert_array_equal(game.speed, original.speed)
        np.testing.assert_array_equal(game.road_low, original.road_low)
        assert game.proximity_length == original.proximity_length > 0


def test_an_old_log_with_one_scalar_speed_loads(tmp_path):
    import json
    import zipfile

    env = gtpslam_env.parallel_env(config={"horizon": 3})
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.zeros(1, dtype=np.float32) for a in env.agents})
    path = env.episode_log.save(tmp_path / "new.npz")
    old = tmp_path / "old.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(old, "w") as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename.endswith("game/speed.npy"):
                buf = __import__("io").BytesIO()
                np.save(buf, np.array(30.0))
                data = buf.getvalue()
            dst.writestr(item, data)
        names = src.namelist()
    assert any(n.endswith("game/speed.npy") for n in names), names
    loaded = EpisodeLog.load(old)
    np.testing.assert_array_equal(loaded.true_game.speed, np.full(4, 30.0))
    assert json.dumps(loaded.config)  # the header survived
