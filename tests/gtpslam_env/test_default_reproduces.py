"""The default config reproduces, to 1e-9, what the code gave before per-vehicle speeds and the
scenario suite: ``data/reference_default.npz`` was written by the original code (commit 0ca6bc4,
``play_episode`` of the paper preset's default config, open-loop drivers at σ = 0.3 and feedback
drivers, and the gtp-slam and bundle-adjustment estimates of the first).

The episodes and bundle adjustment reproduce to 1e-9. GTP-SLAM's start fixed point has since
been interleaved with its LM (issue "Speed"): it stops within the same ``start_tol`` at the same
fixed point by another path, so that estimate, now ``gtp-slam:start_method=fixed-point``, is held
to millimetres, not 1e-9. Since 2026-12-18 the default start fit is the Newton loop
(``start_method="auto"``), which converges to the fixed point itself: the default ``gtp-slam``
estimate is held to ``data/reference_gtp_slam.npz`` (written deliberately by
``data/make_reference_gtp_slam.py``) to 1e-5 m, and to within 1 mm of the original's RMSE."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import agents
import estimators

REFERENCE = Path(__file__).parent / "data" / "reference_default.npz"
GTP_SLAM_DEFAULT = Path(__file__).parent / "data" / "reference_gtp_slam.npz"


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE) as data:
        return {k: data[k] for k in data.files}


@pytest.fixture(scope="module")
def open_loop_log():
    return agents.play_episode(config={"noise_std": 0.3}, seed=50811456)


def test_default_open_loop_episode_reproduces(reference, open_loop_log):
    np.testing.assert_allclose(open_loop_log.states, reference["open_states"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(open_loop_log.controls, reference["open_controls"], rtol=0, atol=1e-9)


def _rmse(states, truth):
    return np.sqrt(np.mean(np.sum((states[:, 1:, :2] - truth[:, 1:, :2]) ** 2, axis=-1)))


@pytest.mark.parametrize(
    ("spec", "name", "atol"),
    [
        ("bundle-adjustment", "bundle-adjustment", 1e-9),
        # the original code's gtp-slam, the default until 2026-12-18
        ("gtp-slam:start_method=fixed-point", "gtp-slam", 5e-3),
    ],
)
def test_default_estimates_reproduce(reference, open_loop_log, spec, name, atol):
    estimate = estimators.make(spec).estimate(open_loop_log.problem())
    np.testing.assert_allclose(estimate.states, reference[f"open_{name}_states"], rtol=0, atol=atol)
    np.testing.assert_allclose(estimate.landmarks, reference[f"open_{name}_landmarks"], rtol=0, atol=atol)
    before = _rmse(reference[f"open_{name}_states"], open_loop_log.states)
    assert abs(_rmse(estimate.states, open_loop_log.states) - before) < 1e-3  # the speed work's bar: within 1 mm


def test_default_gtp_slam_reproduces_the_newton_reference(reference, open_loop_log):
    """The default gtp-slam runs the Newton start loop and reproduces its committed estimate; its
    accuracy stays within 1 mm of the original (fixed-point) estimate's on this episode."""
    estimate = estimators.make("gtp-slam").estimate(open_loop_log.problem())
    assert estimate.diagnostics.extra["start_method"] == "newton"
    with np.load(GTP_SLAM_DEFAULT) as data:
        assert str(data["start_method"]) == "newton"
        np.testing.assert_allclose(estimate.states, data["states"], rtol=0, atol=1e-5)
        np.testing.assert_allclose(estimate.landmarks, data["landmarks"], rtol=0, atol=1e-5)
    before = _rmse(reference["open_gtp-slam_states"], open_loop_log.states)
    assert abs(_rmse(estimate.states, open_loop_log.states) - before) < 1e-3


def test_default_feedback_episode_reproduces(reference):
    log = agents.play_episode(seed=3, drivers="feedback")
    np.testing.assert_allclose(log.states, reference["feedback_states"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(log.controls, reference["feedback_controls"], rtol=0, atol=1e-9)
