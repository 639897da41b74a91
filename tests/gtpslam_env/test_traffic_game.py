"""The traffic extensions make drivers pass on the road: a faster driver behind a slower one in the
edge lane of a 2-lane road. The paper's game passes too, but pushes a driver off the road; with the
proximity and road terms the equilibrium passes a lane apart and keeps both on the road."""

from __future__ import annotations

import numpy as np
import pytest

from agents.nash import solve_equilibrium
from gtpslam_env.config import validate_config
from gtpslam_env.scenario import make_scenario
from gtpslam_env.scenarios import TRAFFIC
from gtpslam_env.simulation import VEHICLE_LENGTH, VEHICLE_WIDTH, rectangles_overlap

PASS = {
    "lanes_count": 2,
    "start_lanes": [0, 0, 1],
    "start_offsets": [0.0, 25.0, 60.0],
    "speeds": [33.0, 27.0, 30.0],
    "lane_changes": [],
    "horizon": 40,
    "landmarks_count": 0,
}


def _pass(extra: dict, seed: int):
    sc = make_scenario(validate_config({**PASS, **extra}), seed)
    solution = solve_equilibrium(sc.true_game)
    assert solution.converged
    return sc, solution.states


@pytest.mark.parametrize("seed", range(2))
def test_with_the_traffic_terms_the_faster_driver_passes_on_the_road(seed):
    sc, s = _pass(TRAFFIC, seed)
    assert s[0, -1, 0] > s[1, -1, 0] + 10.0  # it passed
    assert not rectangles_overlap(s[0], s[1], VEHICLE_LENGTH, VEHICLE_WIDTH).any()
    assert not sc.road.off_road(s).any()
    alongside = np.argmin(np.abs(s[0, :, 0] - s[1, :, 0]))
    assert abs(s[0, alongside, 1] - s[1, alongside, 1]) > 3.0  # about a lane apart


def test_the_papers_game_pushes_a_driver_off_the_road_to_pass():
    off = [bool(sc.road.off_road(s).any()) for sc, s in (_pass({}, seed) for seed in range(2))]
    assert any(off)
