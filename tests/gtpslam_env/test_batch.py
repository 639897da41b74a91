"""The batched world's building blocks (:mod:`gtpslam_env.batch`)."""

from __future__ import annotations

import numpy as np
import pytest

from gtpslam_env.batch import world_stream
from gtpslam_env.scenario import STREAMS, random_streams


@pytest.mark.parametrize("seed", [0, 7, 2**31 - 2])
def test_a_world_stream_is_the_scenarios_stream(seed):
    """:func:`world_stream` builds one stream alone, and it draws what :func:`random_streams` gives."""
    streams = random_streams(seed)
    for name in STREAMS:
        np.testing.assert_array_equal(world_stream(seed, name).standard_normal(64), streams[name].standard_normal(64))


@pytest.mark.parametrize("normalize", [True, False])
def test_every_worlds_ego_observation_is_fresh_arrays(normalize):
    """The ego observation of every world is taken from views of the returns; it is still new arrays: changing
    them changes neither the world nor a later observation, and none shares memory with the world's returns."""
    from gtpslam_env.batch import WorldBatch
    from gtpslam_env.config import validate_config
    from gtpslam_env.opponents import batch_opponent

    config = validate_config({"opponent": "lane-keeping", "normalize_observation": normalize})
    world = WorldBatch(config, 3, batch_opponent("lane-keeping", config, 3))
    world.reset(np.arange(3), [1, 2, 3])
    world.step(np.zeros(3), np.ones(3, dtype=bool))
    first = world.ego_observation()
    again = world.ego_observation()
    for key, value in first.items():
        assert not any(np.shares_memory(value, ret) for ret in world._obs.values()), key
        np.testing.assert_array_equal(value, again[key])
        value[...] = 7.0
    later = world.ego_observation()
    for key, value in later.items():
        np.testing.assert_array_equal(value, again[key], err_msg=key)
    subset = world.ego_observation(np.array([2, 0]))
    for key, value in subset.items():
        np.testing.assert_array_equal(value, again[key][[2, 0]], err_msg=key)


@pytest.mark.parametrize("opponent", ["feedback", "lane-keeping"])
def test_a_worlds_scenario_is_its_seeds_scenario(opponent):
    """A reset draws the worlds' arrays only; ``scenario(w)`` is then world ``w``'s ``make_scenario(config, seed)``
    (built at the first call), and the world's states and landmarks are that scenario's. Before any reset: an error
    naming the world."""
    from gtpslam_env.batch import WorldBatch
    from gtpslam_env.config import validate_config
    from gtpslam_env.errors import EpisodeOverError
    from gtpslam_env.opponents import batch_opponent
    from gtpslam_env.scenario import make_scenario
    from tests.gtpslam_env.test_scenario import assert_same

    config = validate_config({"opponent": opponent})
    b = 10
    world = WorldBatch(config, b, batch_opponent(opponent, config, b, **config["opponent_options"]))
    with pytest.raises(EpisodeOverError, match="world 2 has no episode yet"):
        world.scenario(2)
    world.reset(np.arange(b), [100 + w for w in range(b)])
    world.reset(np.array([4, 1]), [7, 8])
    for w in range(b):
        seed = {4: 7, 1: 8}.get(w, 100 + w)
        reference = make_scenario(config, seed)
        assert_same(world.scenario(w), reference, f"world {w}")
        assert world.scenario(w) is world.scenario(w)
        np.testing.assert_array_equal(world.landmarks[w], reference.landmarks)
        np.testing.assert_array_equal(world.lane_targets[w], reference.true_game.lane_targets.T)
