"""The ``ring`` scenario: its config, road, starts, landmarks and frames; its logs (schema 3) and
older logs; the batched env's transitions; loop closures (revisited landmark ids, one variable each);
and feedback Nash drivers driving two laps on it."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

import estimators
from gtpslam_env import log_io
from gtpslam_env.config import ConfigError, horizon, validate_config
from gtpslam_env.log import EpisodeLog
from gtpslam_env.loop_closures import lap_steps, measure_seed, revisited_landmarks, without_revisits
from gtpslam_env.road import RingRoad
from gtpslam_env.scenario import make_scenario
from tests.helpers import run_parallel

# the ego alone on the ring, lane keeping: two laps of returns without an equilibrium solve
SOLO = {"scenario": "ring", "start_lanes": [1], "start_offsets": [0.0], "speeds": [31.0], "lane_changes": []}


def test_the_ring_config_covers_two_laps_and_checks_its_road():
    config = validate_config({"scenario": "ring"})
    road = make_scenario(config, 0).road
    assert isinstance(road, RingRoad) and road.radius == 120.0
    assert horizon(config) * config["speed"] * config["dt"] >= 2 * road.length - config["speed"] * config["dt"]
    assert horizon(validate_config({"scenario": "ring", "laps": 3.0})) > 1.4 * horizon(config)
    with pytest.raises(ConfigError, match="no on-ramp"):
        validate_config({"scenario": "ring", "ramp_end": 100.0})
    with pytest.raises(ConfigError, match="cannot hold 3 lanes"):
        validate_config({"scenario": "ring", "ring_radius": 20.0, "lane_width": 8.0})
    with pytest.raises(ConfigError, match="max_yaw_rate"):
        validate_config({"scenario": "ring", "ring_radius": 40.0})
    with pytest.raises(ConfigError, match="'straight' or 'ring'"):
        validate_config({"road_shape": "oval"})


def test_ring_starts_landmarks_and_frames():
    sc = make_scenario(validate_config({"scenario": "ring", "initial_state_std": [0.0, 0.0, 0.0]}), 3)
    road = sc.road
    s, d = road.frenet(sc.initial_states)
    np.testing.assert_allclose(d, sc.lane_centers[sc.lane_plan[:, 0]], atol=1e-9)
    np.testing.assert_allclose(s, sc.config["start_offsets"], atol=1e-9)
    assert not road.off_road(sc.initial_states).any()
    ls, ld = road.frenet(sc.landmarks)
    lo, hi = road.edges
    assert np.all((ld < lo) | (ld > hi))  # beyond the edges, outside and inside the ring
    assert (ld < lo).sum() == (ld > hi).sum() == len(ld) // 2
    assert np.ptp(ls) > 0.9 * road.length  # all around it
    for game in (sc.true_game, sc.nominal_game):
        assert game.curved and game.road_frames.shape == (sc.n_vehicles, sc.horizon + 1, 3)
    assert not make_scenario(validate_config({"scenario": "overtaking"}), 0).true_game.curved


def test_ring_start_perturbation_is_along_and_across_the_road():
    config = validate_config({"scenario": "ring", "initial_state_std": [1.0, 0.0, 0.0]})
    sc = make_scenario(config, 0)
    _, d = sc.road.frenet(sc.initial_states)
    # along the start heading (the tangent plus the Euler lead of ~0.03 rad): centimetres across
    np.testing.assert_allclose(d, sc.lane_centers[sc.lane_plan[:, 0]], atol=0.1)
    assert np.abs(np.hypot(*(sc.initial_states - sc.nominal_initial_states)[:, :2].T)).max() > 0.1


def test_a_ring_log_keeps_its_frames_and_older_logs_still_load(tmp_path):
    _, log = run_parallel({**SOLO, "horizon": 12}, seed=1)
    path = log.save(tmp_path / "ring.npz")
    back = EpisodeLog.load(path)
    np.testing.assert_array_equal(back.true_game.road_frames, log.true_game.road_frames)
    np.testing.assert_array_equal(back.nominal_game.control_ref, log.nominal_game.control_ref)
    assert isinstance(back.problem().road, RingRoad)
    # a version-2 file (before the road frames) is a straight road's log: it loads as it is
    _, straight = run_parallel({"horizon": 8}, seed=0)
    old = _with_header(straight.save(tmp_path / "v3.npz"), tmp_path / "v2.npz", version=2)
    loaded = EpisodeLog.load(old)
    assert not loaded.true_game.curved and loaded.problem().road.kind == "straight"
    # a ring log whose frames are missing is refused with what to do
    broken = _with_header(path, tmp_path / "broken.npz", drop=("true_game/road_frames", "true_game/control_ref"))
    with pytest.raises(log_io.LogFormatError, match="road_shape is 'ring'.*re-record"):
        EpisodeLog.load(broken)


def _with_header(src, dst, version=None, drop=()):
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files if k not in drop}
    header = json.loads(str(arrays.pop("header")))
    if version is not None:
        header["version"] = version
    np.savez(dst, header=np.array(json.dumps(header)), **arrays)
    assert zipfile.is_zipfile(dst)
    return dst


def test_the_batched_env_makes_the_single_envs_transitions_on_the_ring():
    from tests.gtpslam_env.envs.test_vector_env import run_against_single_envs

    run_against_single_envs({"scenario": "ring", "horizon": 40, "opponent": "lane-keeping"}, 2, 45)


def test_the_ego_revisits_its_lap_1_landmarks_under_their_ids():
    _, log = run_parallel(SOLO, seed=2)
    road = make_scenario(log.config, 2).road
    assert not road.off_road(log.states).any()
    laps = lap_steps(log.states[0], road)
    assert laps.size == 2 and 0 < laps[0] < laps[1] <= log.steps
    problem = log.problem()
    revisited = revisited_landmarks(problem, int(laps[0]))
    assert revisited.size >= 0.8 * problem.n_landmarks  # nearly every landmark is seen on both laps
    lm = problem.measurements.landmark_returns
    for m in revisited[:3]:  # the same local index (one id) on both laps
        steps = lm.step[lm.landmark == m]
        assert steps.min() < laps[0] <= steps.max()
    cut = without_revisits(problem, int(laps[0]))
    kept = cut.measurements.landmark_returns
    assert cut.n_landmarks == problem.n_landmarks
    assert not np.isin(kept.landmark[kept.step >= laps[0]], revisited).any()
    assert len(kept) < len(lm)


@pytest.mark.slow
def test_estimators_take_a_revisited_landmark_as_one_variable():
    _, log = run_parallel(SOLO, seed=2)
    problem = log.problem()
    est = estimators.run("bundle-adjustment", problem).estimate
    assert est.landmarks.shape == (problem.n_landmarks, 2)  # one variable per id, whatever the laps
    truth = log.landmarks[problem.landmark_ids]
    assert np.median(np.hypot(*(est.landmarks - truth).T)) < 1.0
    result = measure_seed(log, estimators.make("bundle-adjustment"))
    assert result.revisit_returns > 0 and result.revisited > 0
    assert np.isfinite(result.error_with) and np.isfinite(result.error_without)


@pytest.mark.slow
def test_feedback_drivers_drive_two_laps_of_the_ring_without_collision_or_leaving_it():
    import agents
    from gtpslam_env.interaction import measure_seed as interaction

    config = validate_config({"scenario": "ring"})
    road = make_scenario(config, 0).road
    for seed in range(3):
        result = interaction(config, seed, solve=False)
        assert not result.collided and not result.off_road, seed
    log = agents.play_episode(config={"scenario": "ring"}, seed=0)
    assert lap_steps(log.states[0], road).size == 2
    assert result.lane_changes > 0  # faster drivers pass slower ones
