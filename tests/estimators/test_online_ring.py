"""The online estimators on the curved ``ring`` road: they grow the same frame-aware objectives as
their batch counterparts (lane, heading and proximity terms in each driver's road frame), so their
final estimates land where the batch solves do."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

import agents
import estimators
from gtpslam_env.metrics import rmse
from gtpslam_env.road import RingRoad


@cache
def ring_log():
    # 8 feedback drivers on the ring, 60 steps (12 s, about a third of a lap), σ = 0.3
    return agents.play_episode(config={"scenario": "ring", "horizon": 60, "noise_std": 0.3}, seed=3)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("online", "batch"), [("bundle-adjustment-online", "bundle-adjustment"), ("gtp-slam-online", "gtp-slam")]
)
def test_online_final_estimate_on_the_ring_matches_its_batch_solve(online, batch):
    log = ring_log()
    problem = log.problem()
    assert isinstance(problem.road, RingRoad)
    ours = estimators.run(online, problem).estimate
    theirs = estimators.run(batch, problem).estimate
    # Seed 3: BA-online 0.481 against 0.483 m, gtp-slam-online 0.129 against 0.146 m; the largest
    # position difference 4 cm. Curved frames charged wrong would put drivers metres off.
    ours_rmse, theirs_rmse = rmse(ours, log)["position"], rmse(theirs, log)["position"]
    assert ours_rmse < 1.1 * theirs_rmse, (ours_rmse, theirs_rmse)
    assert np.abs(ours.states[..., :2] - theirs.states[..., :2]).max() < 0.15
    assert np.all(np.isfinite(ours.landmarks))
