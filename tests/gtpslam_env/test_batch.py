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
