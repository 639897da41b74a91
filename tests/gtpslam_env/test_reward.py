"""The RL reward: finishing the stretch pays more than ending early, in the default Gymnasium env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import gtpslam_env  # noqa: F401  (registers the env)
from agents import LaneKeepingAgent, RandomAgent
from gtpslam_env.reward import RewardWeights, cost_term, rewards
from tests.helpers import check_measured


def episode(env, seed: int, make_policy) -> tuple[float, bool, int]:
    """(return, finished, steps) of one episode with the ego driven by ``make_policy(scenario)``."""
    observation, _ = env.reset(seed=seed)
    policy = make_policy(env.unwrapped.scenario)
    total, terminated, truncated = 0.0, False, False
    while not (terminated or truncated):
        observation, reward, terminated, truncated, info = env.step(policy(observation))
        total += reward
    return total, truncated and not terminated, info["step"]


def constant(yaw_rate: float):
    action = np.array([yaw_rate], dtype=np.float32)
    return lambda scenario: lambda observation: action


@pytest.mark.parametrize("opponent", ["open-loop", "default"])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.regression
@pytest.mark.slow
def test_finishing_beats_every_constant_yaw_and_the_random_policy_that_end_early(seed, opponent):
    """The lane-keeping ego finishes the stretch; every constant yaw rate and the random policy
    leave the road, with a lower return. Measured: the lane-keeping return and the number of the 12
    policies that end early (``reward.<opponent>.seed<seed>.finish_return_and_ended_early``). When
    first measured ("open-loop" opponents, seeds 0-2) the constant yaw rates left the road within 5-139
    steps with -48 to +36 (zero yaw drifts off last), random within 11-39 steps with -44 to -27."""
    env = gym.make("gtpslam_env/Highway-v0", config={} if opponent == "default" else {"opponent": opponent})
    finish, finished, steps = episode(env, seed, lambda sc: LaneKeepingAgent(sc, 0))
    assert finished and steps == 166
    m = env.unwrapped.env_config["max_yaw_rate"]
    ended_early = 0
    for name, make in [(f"yaw {w:+.1f}", constant(w)) for w in np.linspace(-m, m, 11)] + [
        ("random", lambda sc: RandomAgent(sc, 0))
    ]:
        total, done_whole, _ = episode(env, seed, make)
        if not done_whole:
            ended_early += 1
            assert total < finish, f"{name} ended early with {total:.2f} >= {finish:.2f} of the lane-keeping ego"
    assert ended_early >= 11  # every turning policy leaves the road
    key = f"reward.{opponent}.seed{seed}.finish_return_and_ended_early"
    was = check_measured(key, [finish, ended_early], margin=1.02, kind="within")
    assert ended_early == was[1]
    env.close()


def test_reward_formula_on_hand_values():
    w = RewardWeights()
    # Δx = 6 m of v·dt = 6 m, cost 10 (= c_half): 1 - 0.25; a collision costs 50 more
    r = rewards(np.array([0.0, 0.0]), np.array([6.0, 3.0]), np.array([10.0, 0.0]), [True, False], [False, True], 6.0, w)
    np.testing.assert_allclose(r, [1.0 - 0.25 - 50.0, 0.5 - 0.0 - 50.0])
    np.testing.assert_allclose(cost_term(np.array([0.0, 30.0, np.inf]), w), [0.0, 0.375, 0.5])
    custom = RewardWeights(progress=2.0, cost=1.0, cost_scale=1.0, collision=3.0, off_road=4.0)
    np.testing.assert_allclose(rewards([0.0], [6.0], [1.0], [True], [True], 6.0, custom), [2.0 - 0.5 - 7.0])


def test_weights_come_from_the_config():
    env = gym.make("gtpslam_env/Highway-v0", config={"opponent": None, "collision_penalty": 3.0})
    weights = RewardWeights.from_config(env.unwrapped.env_config)
    assert weights == RewardWeights(collision=3.0)
    env.close()
