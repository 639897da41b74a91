"""A small ``test`` split shared by the dataset tests: 2 noise levels × 1 episode of 20 steps."""

from __future__ import annotations

import pytest

SHORT = {"horizon": 20}  # 20 steps: an episode plays and estimates in well under a second


@pytest.fixture(scope="session")
def split(tmp_path_factory):
    """``(root, made)`` of a written ``test`` split (its ``public/`` and ``truth/`` parts)."""
    from gtpslam_env.datasets import make_dataset

    root = tmp_path_factory.mktemp("split")
    made = make_dataset("highway", [0.5, 1.0], 1, "test", root, config=SHORT)
    return root, made
