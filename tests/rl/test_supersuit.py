"""PettingZoo's parameter-sharing route through SuperSuit on the ParallelEnv's flat observations.

``black_death_v3`` → ``pettingzoo_env_to_vec_env_v1`` → ``concat_vec_envs_v1`` (PettingZoo's SB3
tutorial; black death is needed because agents leave on a crash), with config
``{"observation": "flat"}``. Needs the ``rl`` extra.
"""

from __future__ import annotations

import numpy as np
import pytest

import gtpslam_env
from gtpslam_env.highway.errors import EpisodeOverError

ss = pytest.importorskip("supersuit")
torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")

from gymnasium import spaces  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.utils import set_random_seed  # noqa: E402

HORIZON = 20
FLAT = {"observation": "flat", "horizon": HORIZON}
LEAVE_ROAD = -0.5  # vehicle_0 at full yaw rate: off the road within the horizon
N = 4  # vehicles per copy


def pipeline(config: dict, copies: int = 2, base_class: str = "gymnasium"):
    """The tutorial's wrapper chain: one vector slot per agent and copy (agent-major within a copy)."""
    env = ss.black_death_v3(gtpslam_env.parallel_env(config=config))
    env = ss.pettingzoo_env_to_vec_env_v1(env)
    return ss.concat_vec_envs_v1(env, copies, num_cpus=0, base_class=base_class)


def leave_road_actions(rows: int) -> np.ndarray:
    actions = np.zeros((rows, 1), dtype=np.float32)
    actions[0] = LEAVE_ROAD  # copy 0's vehicle_0
    return actions


def test_flat_parallel_env_keeps_termination_and_truncation_distinct():
    """With flat observations a crash still terminates only that agent (not truncated); the
    horizon truncates the others (not terminated); every observation is in its Box."""
    env = gtpslam_env.parallel_env(config=FLAT)
    observations, _ = env.reset(seed=0)
    space = env.observation_space("vehicle_0")
    assert isinstance(space, spaces.Box) and len(space.shape) == 1
    assert all(space.contains(o) for o in observations.values())
    ended = {}
    while env.agents:
        actions = leave_road_actions(N)
        observations, _, terminations, truncations, infos = env.step(
            {a: actions[i] for i, a in enumerate(env.possible_agents) if a in env.agents}
        )
        assert all(space.contains(o) for o in observations.values())
        for agent in terminations:
            if terminations[agent] or truncations[agent]:
                ended[agent] = (infos[agent]["step"], terminations[agent], truncations[agent])
    step0, terminated0, truncated0 = ended.pop("vehicle_0")
    assert step0 < HORIZON and terminated0 and not truncated0
    assert ended == {f"vehicle_{i}": (HORIZON, False, True) for i in range(1, N)}


def test_parameter_sharing_pipeline_runs_through_a_crash_and_the_horizon():
    """Two copies × four agents = 8 slots. Copy 0's vehicle_0 leaves the road: its slot gets the
    ParallelEnv's reward at that step, then black death's zeros; all slots end together within
    one step of the horizon and reset (SuperSuit 3.11's black death reports the end one step
    late, by an empty step of the ParallelEnv after its last agent left); rewards match the
    ParallelEnv's for the same seed and actions."""
    venv = pipeline(FLAT)
    observations, _ = venv.reset(seed=0)
    assert venv.num_envs == 2 * N and observations.shape == (2 * N, *venv.observation_space.shape)

    reference = gtpslam_env.parallel_env(config=FLAT)
    reference.reset(seed=0)
    first = leave_road_actions(N)
    expected, left_at = [], None
    while reference.agents:
        live = [a for a in reference.possible_agents if a in reference.agents]
        _, rewards, terminations, _, _ = reference.step({a: first[int(a[-1])] for a in live})
        expected.append([rewards.get(a, 0.0) for a in reference.possible_agents])
        if left_at is None and terminations.get("vehicle_0"):
            left_at = len(expected)
    assert left_at is not None and left_at < HORIZON

    rewards_seen, done_at = [], None
    for k in range(1, HORIZON + 3):
        observations, rewards, terminations, truncations, _ = venv.step(leave_road_actions(2 * N))
        done = np.logical_or(terminations, truncations)
        if done.any():
            assert done.all()  # every slot of every copy ends together
            done_at = k
            break
        rewards_seen.append(rewards[:N].copy())
        if k > left_at:
            assert not observations[0].any() and rewards[0] == 0.0  # black death: zeros for the slot that left
            assert observations[1:].any(axis=1).all()
    assert done_at in (HORIZON, HORIZON + 1)
    np.testing.assert_allclose(np.array(rewards_seen), np.array(expected)[: len(rewards_seen)], rtol=1e-5, atol=1e-5)
    # after the automatic reset every slot drives again
    observations, *_ = venv.step(leave_road_actions(2 * N))
    assert observations.any(axis=1).all()
    venv.close()


def test_parallel_env_accepts_the_empty_step_after_the_end():
    """SuperSuit's black death steps the ParallelEnv once more with no actions after the last
    agent left: that step returns five empty dicts; a step with actions still raises."""
    env = gtpslam_env.parallel_env(config={"horizon": 2})
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.zeros(1, dtype=np.float32) for a in env.agents})
    assert env.step({}) == ({}, {}, {}, {}, {})
    with pytest.raises(EpisodeOverError, match="reset"):
        env.step({"vehicle_0": np.zeros(1)})


def test_sb3_ppo_trains_through_the_pipeline():
    """The tutorial's last step: SB3 PPO with a shared MLP policy on ``base_class="stable_baselines3"``."""
    torch.set_num_threads(1)
    set_random_seed(0)  # not PPO(seed=...): SuperSuit's SB3 wrapper cannot seed Gymnasium 1.x vector envs
    venv = pipeline(FLAT, copies=1, base_class="stable_baselines3")
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=2, device="cpu")
    model.learn(total_timesteps=256)  # 4 agents × 64 steps per update
    assert model.num_timesteps == 256
    assert np.isfinite(model.logger.name_to_value["train/value_loss"])
    venv.close()
