"""The default config reproduces, to 1e-9, what the code gave before per-vehicle speeds and the
scenario suite: ``data/reference_default.npz`` was written by the original code (commit 0ca6bc4,
``play_episode`` of the paper preset's default config, open-loop drivers at σ = 0.3 and feedback
drivers, and the gtp-slam and bundle-adjustment estimates of the first).

The episodes and bundle adjustment reproduce to 1e-9. GTP-SLAM's start fixed point has since
been interleaved with its LM (issue "Speed"): it stops within the same ``start_tol`` at the same
fixed point by another path, so its estimate is held to millimetres, not 1e-9."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import agents
import estimators

REFERENCE = Path(__file__).parent / "data" / "reference_default.npz"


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


@pytest.mark.parametrize(("name", "atol"), [("bundle-adjustment", 1e-9), ("gtp-slam", 5e-3)])
def test_default_estimates_reproduce(reference, open_loop_log, name, atol):
    estimate = estimators.make(name).estimate(open_loop_log.problem())
    np.testing.assert_allclose(estimate.states, reference[f"open_{name}_states"], rtol=0, atol=atol)
    np.testing.assert_allclose(estimate.landmarks, reference[f"open_{name}_landmarks"], rtol=0, atol=atol)
    truth = open_loop_log.states[:, 1:, :2]
    rmse = np.sqrt(np.mean(np.sum((estimate.states[:, 1:, :2] - truth) ** 2, axis=-1)))
    before = np.sqrt(np.mean(np.sum((reference[f"open_{name}_states"][:, 1:, :2] - truth) ** 2, axis=-1)))
    assert abs(rmse - before) < 1e-3  # the accuracy bar of the speed work: within 1 mm


def test_default_feedback_episode_reproduces(reference):
    log = agents.play_episode(seed=3, drivers="feedback")
    np.testing.assert_allclose(log.states, reference["feedback_states"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(log.controls, reference["feedback_controls"], rtol=0, atol=1e-9)
