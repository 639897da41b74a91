"""``gtpslam evaluate PATH.zip``: Stable-Baselines3 models as evaluation policies. Needs the ``rl`` extra."""

from __future__ import annotations

import gymnasium as gym
import pytest

import gtpslam_env  # noqa: F401  (registers the env)

sb3 = pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from stable_baselines3 import PPO, SAC  # noqa: E402

from gtpslam_env.evaluation import EvaluationError, evaluate, load_policy  # noqa: E402

ENV_ID = "gtpslam_env/Highway-v0"
FAST = {"opponent": "lane-keeping", "horizon": 20}


def saved(tmp_path, algorithm, config: dict, name: str) -> str:
    env = gym.make(ENV_ID, config={**FAST, **config})
    policy = "MultiInputPolicy" if config.get("observation", "dict") == "dict" else "MlpPolicy"
    model = algorithm(policy, env, seed=0, device="cpu", **({"buffer_size": 100} if algorithm is SAC else {}))
    path = tmp_path / name
    model.save(path)
    return str(path)


def test_a_saved_model_loads_and_drives_deterministically(tmp_path):
    path = saved(tmp_path, PPO, {}, "ppo_dict.zip")
    policy = load_policy(path)
    assert policy.config == {"observation": "dict"}
    first = evaluate(policy, episodes=2, config=FAST)
    again = evaluate(path, episodes=2, config=FAST)
    assert first.episodes == again.episodes and all(e.steps >= 1 for e in first.episodes)


def test_the_observation_mode_follows_the_model_and_the_algorithm_is_read_from_the_file(tmp_path):
    flat = saved(tmp_path, PPO, {"observation": "flat"}, "ppo_flat.zip")
    assert load_policy(flat).config == {"observation": "flat"}
    assert evaluate(flat, episodes=1, config=FAST).config["observation"] == "flat"
    with pytest.raises(EvaluationError, match="needs config\\['observation'\\] = 'flat'"):
        evaluate(flat, episodes=1, config={**FAST, "observation": "dict"})
    sac = saved(tmp_path, SAC, {"observation": "flat"}, "sac_flat.zip")
    assert evaluate(sac, episodes=1, config=FAST).episodes[0].steps >= 1


def test_a_model_trained_on_other_units_is_refused(tmp_path):
    path = saved(tmp_path, PPO, {"normalize_observation": False}, "ppo_raw.zip")
    with pytest.raises(EvaluationError, match="another observation space"):
        evaluate(path, episodes=1, config=FAST)
    assert evaluate(path, episodes=1, config={**FAST, "normalize_observation": False}).episodes[0].steps >= 1
