"""``examples/train_ppo_vec.py`` runs end to end on the batched env (a tiny budget) and writes its tables.

Needs torch."""

from __future__ import annotations

import csv

import pytest

from tests.helpers import load_example

pytest.importorskip("torch")


def test_tiny_training_run_writes_the_tables(tmp_path):
    train_ppo_vec = load_example("train_ppo_vec")
    out = tmp_path / "ppo_vec"
    argv = ["--timesteps", "256", "--num-envs", "4", "--num-steps", "32", "--minibatches", "2", "--update-epochs", "1",
            "--eval-episodes", "3", "--out", str(out)]  # fmt: skip
    rows = train_ppo_vec.main(argv)
    assert len(rows) == 1 and rows[0]["episodes"] == 3 and rows[0]["timesteps"] >= 256
    assert 0.0 <= rows[0]["finish_rate"] <= 1.0 and rows[0]["train_wall_s"] > 0.0
    with open(out / "results.csv", newline="") as fh:
        assert [row["policy"] for row in csv.DictReader(fh)] == ["PPO, batched env (this script)"]
    text = (out / "results.md").read_text()
    assert (
        "python examples/train_ppo_vec.py --timesteps 256" in text and "| PPO, batched env (this script) | 0 |" in text
    )
    with open(out / "training.csv", newline="") as fh:
        training = list(csv.DictReader(fh))
    assert training and all(int(row["step"]) <= rows[0]["timesteps"] for row in training)


def test_the_evaluation_is_the_single_envs_episodes():
    """The batched evaluation of a fixed policy gives the single env's episodes on the same seeds."""
    import gymnasium as gym
    import numpy as np
    import torch

    train_ppo_vec = load_example("train_ppo_vec")
    args = train_ppo_vec.parse_args(["--eval-episodes", "2", "--eval-seed", "7"])
    torch.manual_seed(0)
    agent = train_ppo_vec.build_agent(76, -1.0)
    batched = train_ppo_vec.evaluate(agent, args)
    for i, episode in enumerate(batched):
        env = gym.make(train_ppo_vec.ENV_ID, config=train_ppo_vec.CONFIG)
        obs, _ = env.reset(seed=7 + i)
        total, done, length = 0.0, False, 0
        while not done:
            with torch.no_grad():  # the env's observation as it comes (already normalised by the env)
                action = agent.actor(torch.from_numpy(np.asarray(obs, dtype=np.float32)[None])).numpy()[0]
            obs, reward, terminated, truncated, _ = env.step(np.clip(action, -1, 1) * 0.5)
            total, length, done = total + reward, length + 1, terminated or truncated
        # not 1e-9: torch's float32 network gives last-bit different actions on a batch and on one row
        assert episode.length == length and abs(episode.episode_return - total) < 1e-4 * max(1.0, abs(total))
        assert episode.finished == (truncated and not terminated)


def test_bad_arguments_are_named():
    train_ppo_vec = load_example("train_ppo_vec")
    with pytest.raises(SystemExit):
        train_ppo_vec.parse_args(["--timesteps", "0"])
    with pytest.raises(SystemExit):
        train_ppo_vec.parse_args(["--num-envs", "3", "--num-steps", "5", "--minibatches", "4"])
