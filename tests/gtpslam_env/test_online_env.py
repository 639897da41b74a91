"""config["online_estimator"]: an online estimator runs during the episode; its estimate is in
the infos and, with ego_observation="estimate", in the observer's observation."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import estimators
import gtpslam_env
from gtpslam_env import ConfigError, sensors
from gtpslam_env.benchmark import SPARSE_SENSING
from gtpslam_env.benchmark.presets import DRIVER_VARIATION
from gtpslam_env.observation import normalization, physical, unflatten
from tests.helpers import DeadReckoningOnline, lane_keeping_drivers, register_dead_reckoning_online

NAME = register_dead_reckoning_online()

# odometry on, landmarks within 60 m: every kind of return, arriving and leaving during the episode
CONFIG = {"online_estimator": NAME, "ego_odometry_std": 0.01, "noise_std": 0.3, "sensing_range": 60.0}


def play_parallel(config: dict, seed: int, steps: int | None = None, lane_keeping: bool = True):
    """One episode of the ParallelEnv, lane keeping (or at zero yaw rate); the env and every (observations, infos)."""
    env = gtpslam_env.parallel_env(config=config)
    obs, infos = env.reset(seed=seed)
    records = [(obs, infos)]
    drivers = lane_keeping_drivers(env)
    zero = np.zeros(1, dtype=np.float32)
    while env.agents and (steps is None or len(records) <= steps):
        obs, _, _, _, infos = env.step({a: drivers[a](obs[a]) if lane_keeping else zero for a in env.agents})
        records.append((obs, infos))
    return env, records


def assert_same_run(run, ref) -> None:
    for name in ("states", "controls", "landmarks"):
        np.testing.assert_allclose(getattr(run.estimate, name), getattr(ref.estimate, name), rtol=0, atol=1e-9)
    np.testing.assert_allclose(run.filtered, ref.filtered, rtol=0, atol=1e-9)
    assert run.estimate.diagnostics.extra["failed_updates"] == ref.estimate.diagnostics.extra["failed_updates"]


# no odometry, inter-vehicle returns within 15 m and ±60°: the other vehicles drop in and out of view
SPARSE = {"online_estimator": NAME, "noise_std": 0.3, **SPARSE_SENSING}


@pytest.mark.parametrize("config", [CONFIG, SPARSE], ids=["odometry", "sparse"])
@pytest.mark.slow
def test_parallel_episode_ends_with_estimators_run_of_its_log(config):
    env, records = play_parallel(config, seed=3)
    log = env.episode_log
    first = records[0][1]["vehicle_0"]["estimate"]["landmarks_mask"]
    assert log.steps == 166 and first.sum() < log.measured_landmarks().size  # the map grows
    assert bool(len(log.odometry)) == (config is CONFIG)
    if config is SPARSE:  # some steps without a return of some vehicle
        assert len(log.problem().measurements.relative_returns) < 3 * 167
    assert_same_run(env.online_run(), estimators.run(NAME, log).online)
    # each step's info held the estimate of x_k then, which is the filtered trajectory's row k
    filtered = env.online_run().filtered
    for k, (_, infos) in enumerate(records):
        estimate = infos["vehicle_0"]["estimate"]
        assert estimate["step"] == k and estimate["converged"] and estimate["latency"] >= 0.0
        np.testing.assert_array_equal(estimate["states"], filtered[:, k])
        assert all("estimate" not in info for agent, info in infos.items() if agent != "vehicle_0")
    # the ego's start is known exactly; the map is the landmarks seen so far
    np.testing.assert_array_equal(records[0][1]["vehicle_0"]["estimate"]["states"][0], log.states[0, 0])
    last = records[-1][1]["vehicle_0"]["estimate"]
    np.testing.assert_array_equal(np.flatnonzero(last["landmarks_mask"]), log.measured_landmarks())
    np.testing.assert_array_equal(last["landmarks"][log.measured_landmarks()], env.online_run().estimate.landmarks)


@pytest.mark.slow
def test_an_episode_cut_short_matches_its_cut_log_and_a_new_episode_restarts():
    env, _ = play_parallel(CONFIG, seed=4, steps=30)
    assert env.episode_log.steps == 30
    assert_same_run(env.online_run(), estimators.run(NAME, env.episode_log).online)
    obs, infos = env.reset(seed=5)
    assert infos["vehicle_0"]["estimate"]["step"] == 0 and env.online_run().latencies.shape == (1,)


@pytest.mark.slow
def test_gymnasium_episode_ends_with_estimators_run_of_its_log_also_when_the_ego_crashes():
    env = gym.make("gtpslam_env/Highway-v0", config={**CONFIG, "opponent": "lane-keeping"})
    for seed, yaw_rate in ((0, None), (1, 0.3)):  # lane keeping to the end; steering off the road
        obs, info = env.reset(seed=seed)
        assert info["estimate"]["step"] == 0
        ego = agents_lane_keeping(env)
        done, k = False, 0
        while not done:
            action = ego(obs) if yaw_rate is None else np.array([yaw_rate], dtype=np.float32)
            obs, _, terminated, truncated, info = env.step(action)
            done, k = terminated or truncated, k + 1
            assert info["estimate"]["step"] == k
        log = env.unwrapped.episode_log
        assert (log.steps == 166) == (yaw_rate is None)  # the crash ends the episode early
        run = env.unwrapped.online_run()
        assert_same_run(run, estimators.run(NAME, log).online)
        np.testing.assert_array_equal(info["estimate"]["states"], run.estimate.states[:, -1])
    env.close()


def agents_lane_keeping(env):
    from agents import LaneKeepingAgent

    return LaneKeepingAgent(env.unwrapped.scenario, 0)


@pytest.mark.slow
def test_estimate_observation_carries_the_belief_in_dict_and_flat_form():
    raw = {**CONFIG, "normalize_observation": False}
    config = {**raw, "ego_observation": "estimate"}
    # zero yaw rates: the same episode whatever the observations (a policy would act on the belief)
    env, records = play_parallel(config, seed=3, steps=40, lane_keeping=False)
    _, true_records = play_parallel(raw, seed=3, steps=40, lane_keeping=False)
    _, flat_records = play_parallel({**config, "observation": "flat"}, seed=3, steps=40, lane_keeping=False)
    for (obs, infos), (true_obs, _), (flat_obs, _) in zip(records, true_records, flat_records, strict=True):
        states = infos["vehicle_0"]["estimate"]["states"]
        ego = obs["vehicle_0"]
        np.testing.assert_allclose(ego["state"], states[0], atol=1e-12)
        np.testing.assert_allclose(ego["vehicles"], sensors.relative_position(states[0], states[1:]), atol=1e-12)
        for key in ("lane_target", "progress", "landmarks", "landmarks_mask", "vehicles_mask"):
            np.testing.assert_array_equal(ego[key], true_obs["vehicle_0"][key])
        for agent in ("vehicle_1", "vehicle_2", "vehicle_3"):  # only the observer's belief changes
            np.testing.assert_array_equal(obs[agent]["state"], true_obs[agent]["state"])
        flat = unflatten(flat_obs["vehicle_0"], env.config)
        for key in ego:
            np.testing.assert_allclose(flat[key], ego[key], rtol=1e-6, atol=1e-4)  # float32
    # the belief differs from the truth (dead reckoning drifts), so the observation really is the estimate
    assert np.abs(records[-1][0]["vehicle_0"]["state"] - env.state()[0]).max() > 1e-3
    # normalised (the default), dict and flat: the same entries scaled by the config's constants
    scaled_env, scaled_records = play_parallel({**CONFIG, "ego_observation": "estimate"}, seed=3, steps=40)
    _, scaled_flat = play_parallel({**CONFIG, "ego_observation": "estimate", "observation": "flat"}, seed=3, steps=40)
    _, raw_records = play_parallel(config, seed=3, steps=40)
    norm = normalization(scaled_env.config)
    for (obs, _), (flat_obs, _), (raw_obs, _) in zip(scaled_records, scaled_flat, raw_records, strict=True):
        for agent, ego in obs.items():
            expected = norm.apply(raw_obs[agent])
            flat = unflatten(flat_obs[agent], scaled_env.config)
            for key in ego:
                np.testing.assert_allclose(ego[key], expected[key], rtol=0, atol=1e-12)
                np.testing.assert_allclose(flat[key], expected[key], rtol=1e-6, atol=1e-6)  # float32


@pytest.mark.slow
def test_gymnasium_estimate_observation_and_its_space():
    env = gym.make("gtpslam_env/Highway-v0", config={**CONFIG, "ego_observation": "estimate", "opponent": None})
    obs, info = env.reset(seed=2)
    assert env.observation_space.contains(obs)
    for _ in range(20):
        obs, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
        seen = physical(obs, env.unwrapped.config)  # normalised by default
        np.testing.assert_allclose(seen["state"], info["estimate"]["states"][0], atol=1e-12)
        assert env.observation_space.contains(obs)
    env.close()


@pytest.mark.slow
def test_an_update_that_does_not_converge_is_flagged_and_the_episode_goes_on():
    config = {**CONFIG, "online_estimator_options": {"fail_steps": [10, 11]}}
    env, records = play_parallel(config, seed=3)
    flags = [infos["vehicle_0"]["estimate"]["converged"] for _, infos in records]
    assert len(records) == 167 and [k for k, ok in enumerate(flags) if not ok] == [10, 11]
    assert [infos["vehicle_0"]["estimate"]["failed_updates"] for _, infos in records[9:13]] == [0, 1, 2, 2]
    run = env.online_run()
    assert run.estimate.diagnostics.extra["failed_updates"] == [10, 11]
    assert_same_run(run, estimators.run(estimators.make(NAME, fail_steps=[10, 11]), env.episode_log).online)


@pytest.mark.parametrize(
    "config, match",
    [
        ({"online_estimator": "gtp-slam-onlin"}, "unknown estimator 'gtp-slam-onlin'"),
        ({"online_estimator": "gtp-slam"}, "a batch estimator"),
        ({"online_estimator": 3}, r"config\['online_estimator'\] = 3 is invalid"),
        ({"online_estimator": NAME, "online_estimator_options": {"bogus": 1}}, "does not take the options bogus"),
        ({"online_estimator": NAME, "online_estimator_options": [1]}, "expected a dict of options"),
        ({"ego_observation": "belief"}, "expected one of 'true', 'estimate'"),
        ({"ego_observation": "estimate"}, "needs an online estimator"),
    ],
)
@pytest.mark.slow
def test_bad_online_config_is_refused_when_the_env_is_built(config, match):
    with pytest.raises(ConfigError, match=match):
        gtpslam_env.parallel_env(config=config)
    with pytest.raises(ConfigError, match=match):
        gym.make("gtpslam_env/Highway-v0", config=config)


def test_gymnasium_estimate_observation_needs_the_ego_as_observer():
    with pytest.raises(ConfigError, match="expected observer 0"):
        gym.make("gtpslam_env/Highway-v0", config={**CONFIG, "ego_observation": "estimate", "observer": 2})


def test_no_online_estimator_no_estimate():
    env = gtpslam_env.parallel_env()
    _, infos = env.reset(seed=0)
    assert all("estimate" not in info for info in infos.values()) and env.online_estimate is None
    with pytest.raises(ConfigError, match="online_estimator"):
        env.online_run()


@pytest.mark.slow
def test_vector_envs_stack_the_estimates():
    """Different seeds see different landmarks at the same step: the info shapes must not depend on it."""
    config = {**CONFIG, "opponent": None, "sensing_range": 40.0}
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("gtpslam_env/Highway-v0", config=config)] * 2)
    envs.reset(seed=[0, 7])
    masks = []
    for _ in range(30):
        *_, info = envs.step(np.zeros((2, 1), dtype=np.float32))
        masks.append(info["estimate"]["landmarks_mask"])
    assert info["estimate"]["states"].shape == (2, 4, 3) and info["estimate"]["landmarks"].shape == (2, 20, 2)
    assert any((m[0] != m[1]).any() for m in masks)  # the two maps differed on the way
    envs.close()


@pytest.mark.parametrize("observation", ["dict", "flat"])
@pytest.mark.slow
def test_the_api_checkers_pass_with_estimate_observations(observation, monkeypatch):
    """Gymnasium's check_env and PettingZoo's parallel_api_test. check_env compares the infos of two
    runs of one seed: everything in them is deterministic but the latency (wall time), set to 0 here."""
    from gymnasium.utils.env_checker import check_env
    from pettingzoo.test import parallel_api_test

    from gtpslam_env.envs._online_hook import OnlineHook

    info = OnlineHook.info
    monkeypatch.setattr(OnlineHook, "info", lambda self: {**info(self), "latency": 0.0})
    config = {"online_estimator": NAME, "ego_observation": "estimate", "observation": observation}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the unbounded noisy returns' Box: the plain env's warning too
        check_env(gym.make("gtpslam_env/Highway-v0", config=config).unwrapped, skip_render_check=True)
        parallel_api_test(gtpslam_env.parallel_env(config=config), num_cycles=200)


class _NaNAfter(DeadReckoningOnline):
    """Answers non-finite states from step 5 on: a broken estimator."""

    def update(self, returns):
        answer = super().update(returns)
        if returns.step >= 5:
            answer.states[:, returns.step] = np.nan
        return answer


def test_a_non_finite_estimate_is_an_error_naming_the_step():
    estimators.register("test-nan-after-5", _NaNAfter, kind="online")
    env = gtpslam_env.parallel_env(config={"online_estimator": "test-nan-after-5"})
    env.reset(seed=0)
    zero = {a: np.zeros(1, dtype=np.float32) for a in env.agents}
    for _ in range(4):
        env.step(zero)
    with pytest.raises(estimators.EstimatorError, match="'test-nan-after-5' answered step 5 with non-finite states"):
        env.step(zero)


@pytest.mark.slow
def test_configure_switches_the_online_estimator_at_the_next_reset():
    env = gym.make("gtpslam_env/Highway-v0", config={"opponent": None})
    _, info = env.reset(seed=0)
    assert "estimate" not in info
    with pytest.raises(ConfigError, match="unknown estimator 'nope'"):
        env.unwrapped.configure({"online_estimator": "nope"})
    env.unwrapped.configure({"online_estimator": NAME, "ego_observation": "estimate"})
    obs, info = env.reset(seed=0)
    state = physical(obs, env.unwrapped.config)["state"]  # normalised by default
    np.testing.assert_allclose(state, info["estimate"]["states"][0], atol=1e-12)
    env.close()


@pytest.mark.parametrize(
    ("name", "variation"),
    [("bundle-adjustment-online", {}), ("gtp-slam-online", DRIVER_VARIATION)],
    ids=["bundle-adjustment-online", "gtp-slam-online-driver-variation"],
)
@pytest.mark.slow
def test_the_built_in_online_estimators_in_the_env_match_estimators_run(name, variation):
    """The built-ins through the env and through estimators.run on its log. The env
    and estimators.run both tell the estimator the configured horizon's objectives at step 0, which
    gtp-slam-online uses, also for an episode cut short. With driver variation the ego is told
    its own true objective in both, the others' nominal ones."""
    env, records = play_parallel({**CONFIG, **variation, "online_estimator": name}, seed=3)
    assert env.episode_log.steps == 166
    assert_same_run(env.online_run(), estimators.run(name, env.episode_log).online)
    # an episode stopped early: estimators.run tells the estimator the whole horizon's objectives too
    cut, _ = play_parallel({**CONFIG, **variation, "online_estimator": name}, seed=3, steps=25)
    assert cut.episode_log.steps == 25
    assert_same_run(cut.online_run(), estimators.run(name, cut.episode_log).online)
    assert all(infos["vehicle_0"]["estimate"]["converged"] for _, infos in records)
