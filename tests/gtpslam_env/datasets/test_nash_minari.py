"""``gtpslam dataset minari``: Minari datasets of the Nash drivers load offline and recover their env."""

from __future__ import annotations

import numpy as np
import pytest

minari = pytest.importorskip("minari")
pytest.importorskip("h5py")

from gtpslam_env import cli  # noqa: E402
from gtpslam_env.datasets.nash_minari import (  # noqa: E402
    CODE_PERMALINK,
    MinariError,
    datasets_root,
    make_minari_datasets,
)

SHORT = {"horizon": 40}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    return root, make_minari_datasets("highway", 3, root=root, config=SHORT)


def test_datasets_load_offline_and_recover_their_env(written, monkeypatch):
    root, (clean, noisy) = written
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    assert (clean.dataset_id, noisy.dataset_id) == ("gtpslam/highway/nash-v0", "gtpslam/highway/nash-noisy-v0")
    dataset = minari.load_dataset("gtpslam/highway/nash-v0")
    assert dataset.total_episodes == 3 and dataset.total_steps == clean.steps == 120
    for env in (dataset.recover_environment(), dataset.recover_environment(eval_env=True)):
        assert env.spec.id == "gtpslam_env/Highway-v0"
        assert env.unwrapped.config["horizon"] == 40 and env.unwrapped.config["scenario"] == "highway"
        assert env.observation_space == dataset.observation_space and env.action_space == dataset.action_space
    meta = dataset.storage.metadata
    assert meta["ref_min_score"] == pytest.approx(clean.ref_min_score)
    assert meta["ref_min_score"] < meta["ref_max_score"]
    assert meta["code_permalink"] == CODE_PERMALINK and "feedback Nash" in meta["algorithm_name"]
    assert any(r.startswith("gtpslam-env==") for r in meta["requirements"])
    returns = np.array([ep.rewards.sum() for ep in dataset.iterate_episodes()])
    assert meta["ref_max_score"] == pytest.approx(returns.mean())  # the expert's own mean return
    assert np.mean(minari.get_normalized_score(dataset, returns)) == pytest.approx(1.0)


def test_an_episode_replays_in_the_recovered_env(written, monkeypatch):
    """The recorded observations, rewards and ends are the env's: replaying the actions from the seed gives them."""
    root, _ = written
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    for dataset_id in ("gtpslam/highway/nash-v0", "gtpslam/highway/nash-noisy-v0"):
        dataset = minari.load_dataset(dataset_id)
        env = dataset.recover_environment()
        episode = next(dataset.iterate_episodes())
        seed = int(next(iter(dataset.storage.get_episode_metadata([0])))["seed"])
        obs, _ = env.reset(seed=seed)
        for key in obs:
            assert np.array_equal(obs[key], episode.observations[key][0]), key
        for k, action in enumerate(episode.actions):
            obs, reward, terminated, truncated, _ = env.step(action)
            assert reward == pytest.approx(episode.rewards[k], abs=1e-9)
            assert (terminated, truncated) == (episode.terminations[k], episode.truncations[k])
        assert np.array_equal(obs["state"], episode.observations["state"][-1])


def test_the_noisy_variant_plays_the_same_worlds_with_noisy_actions(written, monkeypatch):
    root, (clean, noisy) = written
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    a, b = minari.load_dataset(clean.dataset_id), minari.load_dataset(noisy.dataset_id)
    seeds = [int(e["seed"]) for e in a.storage.get_episode_metadata(range(3))]
    assert seeds == [int(e["seed"]) for e in b.storage.get_episode_metadata(range(3))]
    ea, eb = next(a.iterate_episodes()), next(b.iterate_episodes())
    assert np.array_equal(ea.observations["state"][0], eb.observations["state"][0])  # the same start
    assert np.std(eb.actions[:30] - ea.actions[:30]) > 0.02  # σ = 0.05 rad/s of noise (and the reactions to it)
    assert b.storage.metadata["ref_max_score"] == a.storage.metadata["ref_max_score"]


def test_an_existing_dataset_needs_force(written):
    root, _ = written
    with pytest.raises(MinariError, match=r"nash-v0 exists: pass force"):
        make_minari_datasets("highway", 1, root=root, config=SHORT)


def test_a_flat_observation_is_recorded_as_the_env_emits_it(tmp_path):
    (clean, _) = make_minari_datasets("highway", 1, root=tmp_path, config={"horizon": 10, "observation": "flat"})
    with datasets_root(tmp_path):
        dataset = minari.load_dataset(clean.dataset_id)
        env = dataset.recover_environment()
    episode = next(dataset.iterate_episodes())
    assert episode.observations.shape == (11, *env.observation_space.shape)
    assert env.unwrapped.config["observation"] == "flat"


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--scenario", "moon"], "scenario 'moon' is unknown"),
        (["--episodes", "0"], "episodes = 0 is invalid"),
        (["--action-noise", "-1"], "action noise"),
    ],
)
def test_bad_minari_requests(tmp_path, capsys, args, match):
    assert cli.main(["dataset", "minari", "--root", str(tmp_path), *args]) == 2
    assert match in capsys.readouterr().err
