"""metrics.rmse on hand-computed cases: which steps are scored, what is counted, landmarks by id."""

import math

import numpy as np
import pytest

from gtpslam_env.metrics import rmse, scored_mask
from tests.helpers import estimate, tiny_log


def test_each_vehicle_is_scored_only_up_to_its_finish_step():
    log = tiny_log(finish_steps=(3, 1))
    s = log.states.copy()
    s[:, 0, :2] += 100.0  # x_0 is never scored
    s[0, 1:, :2] += [3.0, 4.0]  # vehicle 0: 5 m at k = 1, 2, 3
    s[1, 2:, :2] += 50.0  # vehicle 1 finished at k = 1: its coasting is not scored
    s[0, 1:, 2] += 2 * math.pi - 0.1  # heading error wraps to -0.1 rad
    m = rmse(estimate(s, log.landmarks[[0, 2]]), log)
    assert m["scored_steps"] == 4 and m["vehicle_scored_steps"] == [3, 1]
    assert m["vehicle_position"] == pytest.approx([5.0, 0.0])
    assert m["ego_position"] == pytest.approx(5.0)
    assert m["position"] == pytest.approx(math.sqrt(3 * 25.0 / 4))
    assert m["heading"] == pytest.approx(math.sqrt(3 * 0.01 / 4))
    assert m["ego_heading"] == pytest.approx(0.1)
    np.testing.assert_array_equal(scored_mask(log), [[False, True, True, True], [False, True, False, False]])


def test_a_vehicle_with_no_scored_step_is_nan_and_counts_zero():
    log = tiny_log(finish_steps=(3, 0))
    s = log.states.copy()
    s[1] += 7.0
    m = rmse(estimate(s, log.landmarks[[0, 2]]), log)
    assert m["vehicle_scored_steps"] == [3, 0] and math.isnan(m["vehicle_position"][1])
    assert m["position"] == pytest.approx(0.0) and m["scored_steps"] == 3


def test_landmarks_are_matched_by_the_problem_ids():
    log = tiny_log(measured=(0, 2))
    problem = log.problem()
    np.testing.assert_array_equal(problem.landmark_ids, [0, 2])
    lms = log.landmarks[problem.landmark_ids] + [[0.0, 2.0], [0.0, 0.0]]  # 2 m off on the first, exact on the second
    m = rmse(estimate(log.states, lms), log)
    assert m["landmark"] == pytest.approx(math.sqrt(4.0 / 2)) and m["landmarks_measured"] == 2
    with pytest.raises(ValueError, match=r"estimate.landmarks has shape \(3, 2\), expected \(2, 2\)"):
        rmse(estimate(log.states, log.landmarks), log)


def test_no_measured_landmark_gives_nan():
    log = tiny_log(measured=())
    m = rmse(estimate(log.states, np.zeros((0, 2))), log)
    assert math.isnan(m["landmark"]) and m["landmarks_measured"] == 0


def test_bad_estimates_are_named():
    log = tiny_log()
    with pytest.raises(ValueError, match="estimate.states has shape"):
        rmse(estimate(log.states[:, :2], None), log)
    bad = log.states.copy()
    bad[0, 1, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        rmse(estimate(bad, None), log)
