"""Shared test set-up: headless rendering, non-interactive plotting, and the slow tier.

Tests marked ``slow`` are left out of the fast tier (``python -m pytest -m "not slow" -n 2``).
Every test under the paths of :data:`SLOW_PATHS` is slow: they import the RL clients or Ray, whose
imports alone (torch, torchrl, ray) take longer than the fast tier's budget, so when the marker
expression leaves slow tests out those paths are not even collected.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("MPLBACKEND", "Agg")

TESTS = Path(__file__).parent
SLOW_PATHS = tuple(TESTS / p for p in ("rl", "gtpslam_env/benchmark/test_ray_backend.py"))


def _under_slow_path(path: Path) -> bool:
    return any(path == p or p in path.parents for p in SLOW_PATHS)


def _leaves_out_slow(config: pytest.Config) -> bool:
    """Whether the ``-m`` expression deselects a test marked ``slow`` (and nothing else)."""
    markexpr = config.getoption("markexpr")
    if not markexpr:
        return False
    from _pytest.mark.expression import Expression  # pytest's own evaluation of -m

    return not Expression.compile(markexpr).evaluate(lambda name, **kwargs: name == "slow")


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    if _under_slow_path(collection_path) and _leaves_out_slow(config):
        return True
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if _under_slow_path(Path(item.path)):
            item.add_marker(pytest.mark.slow)
