"""The multi-agent form of the data: every agent's view read from an episode log (docs/datasets.md)."""

from __future__ import annotations

import numpy as np

from gtpslam_env.datasets import load_logs
from gtpslam_env.observation import physical
from tests.helpers import run_parallel


def test_every_agents_observation_is_in_the_log():
    """The recipe of docs/datasets.md: agent j's PettingZoo observation at step k (in metres) from the log's returns."""
    records, log = run_parallel({"horizon": 10, "noise_std": 0.5}, seed=3)
    for k in (0, 5, 10):
        observations = records[k][0]
        for j in range(log.n_vehicles):
            obs = physical(observations[f"vehicle_{j}"], log.config)  # normalised by default
            lm = log.landmark_returns.select((log.landmark_returns.observer == j) & (log.landmark_returns.step == k))
            assert np.array_equal(np.flatnonzero(obs["landmarks_mask"]), np.sort(lm.landmark))
            assert np.allclose(obs["landmarks"][lm.landmark], lm.values)
            rel = log.relative_returns.select((log.relative_returns.observer == j) & (log.relative_returns.step == k))
            others = [i for i in range(log.n_vehicles) if i != j]
            assert np.allclose(obs["vehicles"][[others.index(t) for t in rel.target]], rel.values)
            assert np.allclose(obs["state"], log.states[j, k])


def test_a_train_split_gives_every_vehicles_problem(tmp_path):
    from gtpslam_env.datasets import make_dataset

    make_dataset("highway", [0.5], 1, "train", tmp_path, config={"horizon": 10})
    (log,) = load_logs(tmp_path).values()
    for j in range(log.n_vehicles):
        view = log.problem(observer=j)
        assert view.observer == j and np.all(view.measurements.landmark_returns.observer == j)
        assert view.game.initial_std[j].max() == 0.0  # its own start is known to it
