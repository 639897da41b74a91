"""Stable-Baselines3 and Gymnasium's vector envs on ``gym.make("gtpslam_env/Highway-v0")``.

What an RL user runs first: SB3's ``check_env``, a short PPO run, SB3's ``SubprocVecEnv``
and ``gymnasium.make_vec(..., vectorization_mode="async")``. Needs the ``rl`` extra.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import gtpslam_env  # noqa: F401  (registers the env)

sb3 = pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.env_checker import check_env  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.vec_env import SubprocVecEnv  # noqa: E402

ENV_ID = "gtpslam_env/Highway-v0"
SHORT = {"horizon": 20}  # episodes that reach the horizon within a few steps
LEAVE_ROAD = -0.5  # full yaw rate to the right: off the road within the 20 steps
STRAIGHT = 0.0  # zero yaw rate: no vehicle leaves its lane within the 20 steps


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def test_check_env_passes_on_dict_and_flat_observations():
    """SB3's checker accepts both observation modes; the flat one is a 1-D Box it has no advice for."""
    check_env(gym.make(ENV_ID).unwrapped)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(ENV_ID, config={"observation": "flat"})
        check_env(env.unwrapped)
    assert isinstance(env.observation_space, gym.spaces.Box) and len(env.observation_space.shape) == 1
    about_observations = [str(w.message) for w in caught if "observation" in str(w.message).lower()]
    assert about_observations == []


@pytest.mark.parametrize(
    ("config", "policy"), [({}, "MultiInputPolicy"), ({"observation": "flat"}, "MlpPolicy")], ids=["dict", "flat"]
)
def test_short_ppo_run_learns_and_predicts_in_bounds(config, policy):
    """PPO trains for 256 steps (2 updates) with the default opponents and acts within the bound."""
    env = gym.make(ENV_ID, config=config)
    model = PPO(policy, env, n_steps=128, batch_size=64, n_epochs=2, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=256)
    assert model.num_timesteps == 256
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))
    observation, _ = env.reset(seed=0)
    action, _ = model.predict(observation, deterministic=True)
    assert action.shape == (1,) and np.all(np.abs(action) <= env.action_space.high)
    assert np.isfinite(model.logger.name_to_value["train/value_loss"])


def _same_start_as_in_process(observations, seeds, config):
    for i, seed in enumerate(seeds):
        expected, _ = gym.make(ENV_ID, config=config).reset(seed=seed)
        np.testing.assert_array_equal(observations["state"][i], expected["state"])
        np.testing.assert_array_equal(observations["landmarks"][i], expected["landmarks"])


def test_subproc_vec_env_separates_termination_from_truncation():
    """In SB3's SubprocVecEnv env i is seeded ``seed + i`` like an in-process env; leaving the road
    ends an episode as a termination (``TimeLimit.truncated`` False), the horizon as a truncation.

    The id is given as ``"gtpslam_env:gtpslam_env/Highway-v0"``: SB3's workers start fresh
    interpreters (forkserver) that import the module before ``gym.make`` looks the id up."""
    venv = make_vec_env(
        f"gtpslam_env:{ENV_ID}", n_envs=2, seed=7, vec_env_cls=SubprocVecEnv, env_kwargs={"config": SHORT}
    )
    try:
        _same_start_as_in_process(venv.reset(), [7, 8], SHORT)
        actions = np.array([[LEAVE_ROAD], [STRAIGHT]], dtype=np.float32)
        ended: dict[int, tuple[int, dict]] = {}
        for k in range(1, SHORT["horizon"] + 1):
            _, _, dones, infos = venv.step(actions)
            for i in np.flatnonzero(dones):
                ended.setdefault(int(i), (k, infos[i]))
        k0, info0 = ended[0]
        k1, info1 = ended[1]
        assert k0 < SHORT["horizon"] and info0["off_road"] and not info0["TimeLimit.truncated"]
        assert k1 == SHORT["horizon"] and info1["TimeLimit.truncated"] and not info1["off_road"]
        for info in (info0, info1):
            assert set(info["terminal_observation"]) == set(venv.observation_space.spaces)
            assert info["episode"]["l"] in (k0, k1)  # SB3's Monitor saw the episode end
    finally:
        venv.close()


def test_gymnasium_async_vector_env_passes_config_and_separates_termination_from_truncation():
    """``gym.make_vec(..., vectorization_mode="async")``: worker processes get the config, seeds
    match in-process envs, and the terminated/truncated arrays keep the two endings apart."""
    envs = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="async", config=SHORT)
    try:
        observations, _ = envs.reset(seed=[3, 4])
        _same_start_as_in_process(observations, [3, 4], SHORT)
        actions = np.array([[LEAVE_ROAD], [STRAIGHT]], dtype=np.float32)
        terminated_at, truncated_at = {}, {}
        for k in range(1, SHORT["horizon"] + 1):
            _, _, terminated, truncated, infos = envs.step(actions)
            for i in range(2):
                if terminated[i]:
                    terminated_at.setdefault(i, (k, bool(infos["off_road"][i])))
                if truncated[i]:
                    truncated_at.setdefault(i, k)
            if 1 in truncated_at:
                break
        assert terminated_at[0][0] < SHORT["horizon"] and terminated_at[0][1]  # off the road: terminated
        assert 0 not in truncated_at and 1 not in terminated_at
        assert truncated_at[1] == SHORT["horizon"]  # the config's horizon reached the worker
    finally:
        envs.close()
