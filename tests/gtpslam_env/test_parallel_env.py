"""The PettingZoo ParallelEnv: API conformance, determinism, spaces, agents finishing."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

import gtpslam_env
from gtpslam_env import dynamics
from gtpslam_env.highway.errors import EpisodeOverError
from tests.helpers import assert_same, lane_keeping_drivers, logs_equal, run_parallel


@pytest.mark.slow
def test_parallel_api_test_passes():
    env = gtpslam_env.parallel_env()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the API test reports problems as warnings
        parallel_api_test(env, num_cycles=300)


def test_metadata_and_agents():
    env = gtpslam_env.parallel_env(config={"render_fps": 12})
    assert env.metadata["name"] == "gtpslam_env_highway_v0"
    assert env.metadata["render_modes"] == ["human", "rgb_array"]
    assert env.metadata["render_fps"] == 12
    assert env.possible_agents == ["vehicle_0", "vehicle_1", "vehicle_2", "vehicle_3"]
    assert env.agents == []
    env.reset(seed=0)
    assert env.agents == env.possible_agents
    assert env.agents is not env.possible_agents


@pytest.mark.slow
def test_spaces_are_cached_and_contain_every_observation():
    env = gtpslam_env.parallel_env()
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
    assert env.action_space("vehicle_0") is not env.action_space("vehicle_1")
    space = env.observation_space("vehicle_0")
    assert space["landmarks"].shape == (20, 2)
    assert space["landmarks_mask"].shape == (20,)
    assert space["vehicles"].shape == (3, 2)
    assert space["vehicles_mask"].shape == (3,)
    assert space["state"].shape == (3,)
    assert env.action_space("vehicle_0").shape == (1,)
    assert env.action_space("vehicle_0").high[0] == pytest.approx(0.5)

    observations, _ = env.reset(seed=1)
    drivers = lane_keeping_drivers(env)
    seen = 0
    while env.agents:
        for agent, obs in observations.items():
            assert obs in env.observation_space(agent), agent
            seen += 1
        assert env.state() in env.state_space
        observations, *_ = env.step({a: drivers[a](observations[a]) for a in env.agents})
    assert seen == 4 * 166


def test_observation_content_matches_truth_and_masks():
    env = gtpslam_env.parallel_env(config={"noise_std": 1e-6, "normalize_observation": False})
    observations, _ = env.reset(seed=2)
    states = env.state()
    sc = env.scenario
    for i, agent in enumerate(env.possible_agents):
        obs = observations[agent]
        np.testing.assert_array_equal(obs["state"], states[i])
        r = np.hypot(*(sc.landmarks - states[i, :2]).T)
        np.testing.assert_array_equal(obs["landmarks_mask"], (r <= 100.0).astype(float))
        seen = obs["landmarks_mask"] == 1
        np.testing.assert_allclose(obs["landmarks"][seen, 0], r[seen], atol=1e-4)
        assert np.all(obs["landmarks"][~seen] == 0.0)
        others = [j for j in range(4) if j != i]
        c, s = np.cos(states[i, 2]), np.sin(states[i, 2])
        d = states[others, :2] - states[i, :2]
        expected = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
        np.testing.assert_allclose(obs["vehicles"], expected, atol=1e-4)
        np.testing.assert_array_equal(obs["vehicles_mask"], np.ones(3))
        assert obs["landmarks_mask"].dtype == obs["vehicles_mask"].dtype == np.float64


@pytest.mark.slow
def test_same_seed_same_episode_different_seed_differs():
    first, log_a = run_parallel(seed=7)
    second, log_b = run_parallel(seed=7)
    assert len(first) == 167
    assert_same(first, second, "records")
    logs_equal(log_a, log_b)

    other, log_c = run_parallel(seed=8)
    assert not np.array_equal(log_a.states, log_c.states)
    assert not np.array_equal(log_a.landmarks, log_c.landmarks)
    assert not np.array_equal(first[0][0]["vehicle_0"]["state"], other[0][0]["vehicle_0"]["state"])
    rewards_a = np.array([[r[a] for a in sorted(r)] for _, r, *_ in first[1:]])
    rewards_c = np.array([[r[a] for a in sorted(r)] for _, r, *_ in other[1:]])
    assert not np.array_equal(rewards_a, rewards_c)


def test_unseeded_resets_continue_the_seeded_sequence():
    env = gtpslam_env.parallel_env()
    env.reset(seed=11)
    second, _ = env.reset()
    third, _ = env.reset()
    env.reset(seed=11)
    assert_same(env.reset()[0], second)
    assert_same(env.reset()[0], third)
    assert env.episode_log.seed != 11
    assert not np.array_equal(second["vehicle_0"]["state"], third["vehicle_0"]["state"])


@pytest.mark.slow
def test_random_policy_episode_is_deterministic():
    a, log_a = run_parallel(seed=3, drivers="random")
    b, log_b = run_parallel(seed=3, drivers="random")
    assert_same(a, b)
    logs_equal(log_a, log_b)


@pytest.mark.slow
def test_truncation_at_the_horizon():
    records, log = run_parallel(seed=0)
    _, rewards, terminations, truncations, infos = records[-1]
    assert set(truncations) == {"vehicle_0", "vehicle_1", "vehicle_2", "vehicle_3"}
    assert all(truncations.values()) and not any(terminations.values())
    assert all(info["step"] == 166 for info in infos.values())
    for _, _, terms, truncs, infos in records[1:-1]:
        assert not any(truncs.values()) and not any(terms.values())
        assert not any(i["collision"] or i["off_road"] for i in infos.values())
    assert log.steps == 166
    # a lane-keeping step on the road: progress ≈ 1 minus a bounded cost in [0, 0.5)
    assert all(0.5 < r <= 1.01 for r in rewards.values())


HAND = {
    # two vehicles two lanes apart (d = 8 m), exact starts, no process noise, no lane changes
    "start_lanes": [0, 2],
    "start_offsets": [0.0, 0.0],
    "lane_changes": [],
    "initial_state_std": [0.0, 0.0, 0.0],
    "process_noise_std": [0.0, 0.0, 0.0],
}


def test_rewards_and_stage_costs_of_hand_computed_steps():
    """Values worked out by hand from the Rewards formula (default weights) and the game's
    stage cost (σ_lane = 1, σ_heading = 0.1, σ_control = 0.03, σ_b = 0.05, v·dt = 6 m)."""
    env = gtpslam_env.parallel_env(config=HAND)
    env.reset(seed=0)
    # step 1: vehicle_0 turns at 0.3 rad/s, vehicle_1 drives straight. Euler: both gain Δx = 6 m
    # (θ_0 = 0), vehicle_0 reaches θ = 0.06 rad; their distance stays 8 m.
    _, rewards, _, _, infos = env.step({"vehicle_0": np.array([0.3]), "vehicle_1": np.array([0.0])})
    interaction = (1 / (8 * 0.05)) ** 2  # 6.25
    cost_0 = (0.06 / 0.1) ** 2 + (0.3 / 0.03) ** 2 + interaction  # 0.36 + 100 + 6.25 = 106.61
    assert infos["vehicle_0"]["stage_cost"] == pytest.approx(106.61)
    assert infos["vehicle_1"]["stage_cost"] == pytest.approx(6.25)
    assert rewards["vehicle_0"] == pytest.approx(1 - 0.5 * 106.61 / 116.61)  # 0.54288
    assert rewards["vehicle_1"] == pytest.approx(1 - 0.5 * 6.25 / 16.25)  # 0.80769
    # step 2: both straight. vehicle_0 gains 6·cos(0.06) = 5.98920 m, rises 6·sin(0.06) = 0.35978 m
    _, rewards, _, _, infos = env.step({"vehicle_0": np.array([0.0]), "vehicle_1": np.array([0.0])})
    d = np.hypot(6 * np.cos(0.06) - 6.0, 8.0 - 6 * np.sin(0.06))  # 7.64031 m
    cost_0 = 0.35978**2 + 0.6**2 + 0 + 1 / (d * 0.05) ** 2  # lane + heading + effort + interaction
    assert infos["vehicle_0"]["stage_cost"] == pytest.approx(cost_0, rel=1e-4)
    assert rewards["vehicle_0"] == pytest.approx(np.cos(0.06) - 0.5 * cost_0 / (cost_0 + 10.0), rel=1e-4)


def test_collision_and_off_road_steps_pay_their_penalties():
    env = gtpslam_env.parallel_env(config={**COLLIDE, "process_noise_std": [0.0, 0.0, 0.0]})
    observations, _ = env.reset(seed=0)
    drivers = lane_keeping_drivers(env)
    while "vehicle_0" in env.agents:
        observations, rewards, terminations, _, infos = env.step({a: drivers[a](observations[a]) for a in env.agents})
    assert infos["vehicle_0"]["collision"] and terminations["vehicle_0"]
    # the step's progress and bounded cost lie within [-0.5, 1]: the penalty of 50 dominates
    assert -50.5 <= rewards["vehicle_0"] <= -49.0
    env = gtpslam_env.parallel_env(config={**HAND, "collision_penalty": 0.0, "off_road_penalty": 7.0})
    env.reset(seed=0)
    rewards = {}
    while "vehicle_0" in env.agents:
        _, rewards, terminations, _, infos = env.step({a: np.array([-0.5]) for a in env.agents})
    assert infos["vehicle_0"]["off_road"] and terminations["vehicle_0"]
    assert -8.0 <= rewards["vehicle_0"] <= -6.0


COLLIDE = {
    # vehicles 0 and 1 side by side swap lanes at step 2 and meet in the middle; vehicle 2 is far ahead
    "start_lanes": [0, 1, 2],
    "start_offsets": [0.0, 0.0, 60.0],
    "lane_changes": [[0, 2, 1], [1, 2, 0]],
    "initial_state_std": [0.0, 0.0, 0.0],
}


@pytest.mark.slow
def test_agents_shrink_on_collision_and_the_others_continue():
    env = gtpslam_env.parallel_env(config=COLLIDE)
    observations, _ = env.reset(seed=0)
    drivers = lane_keeping_drivers(env)
    finished_at = None
    survivor_masks = [observations["vehicle_2"]["vehicles_mask"]]
    while env.agents:
        before = list(env.agents)
        observations, rewards, terms, truncs, infos = env.step({a: drivers[a](observations[a]) for a in env.agents})
        assert set(rewards) == set(before)
        survivor_masks.append(observations["vehicle_2"]["vehicles_mask"])
        if finished_at is None and any(terms.values()):
            finished_at = infos["vehicle_0"]["step"]
            assert terms == {"vehicle_0": True, "vehicle_1": True, "vehicle_2": False}
            assert infos["vehicle_0"]["collision"] and infos["vehicle_1"]["collision"]
            assert not infos["vehicle_2"]["collision"]
            assert env.agents == ["vehicle_2"]
    assert finished_at is not None and finished_at < 20
    # vehicle_2 sees both at the crash step, and nobody after it
    np.testing.assert_array_equal(survivor_masks[finished_at], [1, 1])
    np.testing.assert_array_equal(survivor_masks[finished_at + 1], [0, 0])
    log = env.episode_log
    assert log.states.shape == (3, 167, 3) and log.steps == 166
    # finished vehicles coast with zero yaw rate and are neither sensing nor sensed afterwards
    assert np.all(log.controls[:2, finished_at:] == 0.0)
    assert log.relative_returns.step.max() == finished_at  # vehicle_2 has nobody left to see
    assert not np.any(np.isin(log.landmark_returns.observer[log.landmark_returns.step > finished_at], [0, 1]))
    np.testing.assert_array_equal(env.sim.finish_steps, [finished_at, finished_at, 166])


@pytest.mark.slow
def test_collision_reported_but_not_terminal_when_disabled():
    env = gtpslam_env.parallel_env(config={**COLLIDE, "terminate_on_collision": False})
    observations, _ = env.reset(seed=0)
    drivers = lane_keeping_drivers(env)
    collided = False
    while env.agents:
        observations, rewards, terms, truncs, infos = env.step({a: drivers[a](observations[a]) for a in env.agents})
        collided |= infos["vehicle_0"]["collision"]
        assert not any(terms.values())
    assert collided
    assert env.episode_log.steps == 166


@pytest.mark.slow
def test_off_road_terminates_the_agent():
    env = gtpslam_env.parallel_env()
    observations, _ = env.reset(seed=0)
    full_left = np.array([0.5], dtype=np.float32)
    drivers = lane_keeping_drivers(env)
    ended = {}
    while env.agents:
        actions = {a: full_left if a == "vehicle_2" else drivers[a](observations[a]) for a in env.agents}
        observations, _, terms, _, infos = env.step(actions)
        ended.update({agent: infos[agent] for agent, done in terms.items() if done})
    assert list(ended) == ["vehicle_2"]
    assert ended["vehicle_2"]["off_road"] and not ended["vehicle_2"]["collision"]
    state = env.episode_log.states[2, ended["vehicle_2"]["step"]]
    assert state[1] > env.scenario.road_edges[1]


def test_off_road_not_terminal_when_disabled():
    env = gtpslam_env.parallel_env(config={"terminate_off_road": False, "horizon": 30})
    env.reset(seed=0)
    off = False
    while env.agents:
        _, _, terms, _, infos = env.step({a: np.array([0.5], dtype=np.float32) for a in env.agents})
        off |= any(i["off_road"] for i in infos.values())
        assert not any(terms.values())
    assert off


@pytest.mark.slow
def test_process_noise_on_by_default_and_off_with_zeros():
    _, log = run_parallel(seed=5)
    rollout = dynamics.rollout(log.states[:, 0], log.controls, log.config["speed"], log.dt)
    gap = np.abs(log.states - rollout)[:, 1:, :2]
    assert gap.max() > 0.01  # σ = 0.02 m per step

    _, quiet = run_parallel(config={"process_noise_std": [0.0, 0.0, 0.0]}, seed=5)
    rollout = dynamics.rollout(quiet.states[:, 0], quiet.controls, quiet.config["speed"], quiet.dt)
    np.testing.assert_array_equal(quiet.states, rollout)


@pytest.mark.slow
def test_truth_does_not_depend_on_the_noise_level():
    _, low = run_parallel(config={"noise_std": 0.05}, seed=6)
    _, high = run_parallel(config={"noise_std": 2.0}, seed=6)
    np.testing.assert_array_equal(low.states, high.states)
    np.testing.assert_array_equal(low.landmarks, high.landmarks)
    assert not np.array_equal(low.landmark_returns.values, high.landmark_returns.values)


@pytest.mark.parametrize("sensing_range", [30.0, 100.0])
@pytest.mark.slow
def test_landmark_returns_respect_the_sensing_range(sensing_range):
    _, log = run_parallel(config={"sensing_range": sensing_range}, seed=1)
    lm = log.landmark_returns
    truth = np.hypot(*(log.landmarks[lm.landmark] - log.states[lm.observer, lm.step, :2]).T)
    assert len(lm) > 0 and truth.max() <= sensing_range
    # and every landmark in range is returned: count the in-range pairs directly
    d = np.hypot(
        log.landmarks[None, None, :, 0] - log.states[:, :, None, 0],
        log.landmarks[None, None, :, 1] - log.states[:, :, None, 1],
    )
    assert len(lm) == int(np.count_nonzero(d <= sensing_range))


@pytest.mark.slow
def test_field_of_view_and_unlimited_range():
    _, log = run_parallel(config={"sensing_range": None, "field_of_view": np.pi / 2}, seed=1)
    lm = log.landmark_returns
    dx = log.landmarks[lm.landmark] - log.states[lm.observer, lm.step, :2]
    bearing = np.arctan2(dx[:, 1], dx[:, 0]) - log.states[lm.observer, lm.step, 2]
    assert np.all(np.abs((bearing + np.pi) % (2 * np.pi) - np.pi) <= np.pi / 4)
    _, everything = run_parallel(config={"sensing_range": None}, seed=1)
    assert len(everything.landmark_returns) == 4 * 167 * 20


@pytest.mark.slow
def test_episode_log_shapes_noise_and_round_trip(tmp_path):
    _, log = run_parallel(config={"noise_std": 0.3}, seed=9)
    n, k = 4, 166
    assert log.states.shape == (n, k + 1, 3) and log.controls.shape == (n, k)
    lm, rel = log.landmark_returns, log.relative_returns
    assert set(np.unique(lm.observer)) == set(range(n)) and set(np.unique(rel.observer)) == set(range(n))
    assert lm.step.min() == 0 and lm.step.max() == k
    assert len(rel) == (k + 1) * n * (n - 1)
    assert np.all(rel.observer != rel.target)
    assert lm.step.dtype == np.int64 and rel.target.dtype == np.int64
    np.testing.assert_allclose(lm.std, np.tile([0.3, 0.003], (len(lm), 1)))
    np.testing.assert_allclose(rel.std, np.full((len(rel), 2), 0.3))
    # the returns are the sensor models plus noise of the configured σ
    from gtpslam_env import sensors

    z = sensors.range_bearing(log.states[lm.observer, lm.step], log.landmarks[lm.landmark])
    err = lm.values - z
    err[:, 1] = (err[:, 1] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(err.std(axis=0), [0.3, 0.003], rtol=0.1)
    zr = sensors.relative_position(log.states[rel.observer, rel.step], log.states[rel.target, rel.step])
    np.testing.assert_allclose((rel.values - zr).std(axis=0), [0.3, 0.3], rtol=0.1)

    path = log.save(tmp_path / "episode.npz")
    logs_equal(gtpslam_env.EpisodeLog.load(path), log)
    problem = log.problem()
    assert np.all(problem.measurements.landmark_returns.observer == 0)
    assert problem.horizon == k


def test_episode_log_so_far_and_before_reset():
    env = gtpslam_env.parallel_env()
    with pytest.raises(EpisodeOverError, match="reset"):
        env.episode_log  # noqa: B018
    env.reset(seed=0)
    assert env.episode_log.states.shape == (4, 1, 3)
    env.step({a: np.zeros(1, dtype=np.float32) for a in env.agents})
    env.step({a: np.zeros(1, dtype=np.float32) for a in env.agents})
    log = env.episode_log
    assert log.states.shape == (4, 3, 3) and log.controls.shape == (4, 2)
    assert log.true_game.lane_targets.shape == (4, 3)
    assert log.landmark_returns.step.max() == 2


def test_observations_are_not_overwritten_by_later_steps():
    env = gtpslam_env.parallel_env()
    first, _ = env.reset(seed=0)
    copy = {a: {k: v.copy() for k, v in obs.items()} for a, obs in first.items()}
    for _ in range(3):
        env.step({a: np.zeros(1, dtype=np.float32) for a in env.agents})
    assert_same(first, copy)
    # and a user editing an observation does not change the simulation
    observations, *_ = env.step({a: np.zeros(1, dtype=np.float32) for a in env.agents})
    before = env.state()
    for obs in observations.values():
        for value in obs.values():
            value[...] = 0
    np.testing.assert_array_equal(env.state(), before)
    assert len(env.episode_log.landmark_returns) > 0
    np.testing.assert_array_equal(env.episode_log.states[:, -1], before)


@pytest.mark.slow
def test_the_log_records_when_vehicles_stopped():
    """Two vehicles started at the same spot collide at once; the log says when they stopped."""
    import gtpslam_env

    config = {"start_lanes": [1, 1, 0], "start_offsets": [0.0, 1.0, 40.0], "lane_changes": [],
              "initial_state_std": [0.0, 0.0, 0.0], "opponent": "lane-keeping"}  # fmt: skip
    env = gtpslam_env.parallel_env(config=config)
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.zeros(1, dtype=np.float32) for a in env.agents})
    log = env.episode_log
    assert log.finish_steps[0] == log.finish_steps[1] == 1 and log.finish_steps[2] == log.steps
    np.testing.assert_array_equal(log.ended_early, [True, True, False])
