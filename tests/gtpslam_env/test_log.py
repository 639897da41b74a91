"""Episode logs: round trip, atomic writes, clear errors on bad files, version-1 migration,
what a problem reveals (for any observer), and the odometry returns."""

import dataclasses
import json
import zipfile

import numpy as np
import pytest

from gtpslam_env import sensors
from gtpslam_env.config import validate_config
from gtpslam_env.dynamics import rollout
from gtpslam_env.log import EpisodeLog, LogFormatError
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns
from gtpslam_env.recorder import draw_odometry
from gtpslam_env.scenario import STREAMS, make_scenario, nominal_initial_states, random_streams


@pytest.fixture(scope="module")
def log():
    config = validate_config({"noise_std": 0.2})
    scenario = make_scenario(config, seed=11)
    g = scenario.true_game
    controls = np.full((g.n_players, g.horizon), 0.001)
    states = rollout(g.initial_states, controls, g.speed, g.dt)
    steps = np.arange(g.horizon + 1)
    z = sensors.range_bearing(states[:, :, None, :], scenario.landmarks)  # (N, K+1, L, 2)
    obs, st, lm = np.meshgrid(np.arange(g.n_players), steps, np.arange(len(scenario.landmarks)), indexing="ij")
    keep = sensors.in_view(z[..., 0], z[..., 1], config["sensing_range"], config["field_of_view"])
    landmark_returns = LandmarkReturns(st[keep], obs[keep], lm[keep], z[keep], np.full((keep.sum(), 2), 0.2))
    rel = sensors.relative_position(states[0], states[1])
    relative_returns = RelativeReturns(
        steps, np.zeros_like(steps), np.ones_like(steps), rel, np.full((len(steps), 2), 0.2)
    )
    return EpisodeLog.from_episode(
        config=config,
        seed=11,
        states=states,
        controls=controls,
        landmarks=scenario.landmarks,
        landmark_kinds=scenario.landmark_kinds,
        landmark_returns=landmark_returns,
        relative_returns=relative_returns,
        true_game=scenario.true_game,
        nominal_game=scenario.nominal_game,
    )


def test_round_trip_preserves_every_field(log, tmp_path):
    path = log.save(tmp_path / "episode.npz")
    loaded = EpisodeLog.load(path)
    assert loaded.config == log.config and loaded.seed == 11
    np.testing.assert_array_equal(loaded.states, log.states)
    np.testing.assert_array_equal(loaded.controls, log.controls)
    np.testing.assert_array_equal(loaded.landmark_kinds, log.landmark_kinds)
    np.testing.assert_array_equal(loaded.landmark_returns.values, log.landmark_returns.values)
    np.testing.assert_array_equal(loaded.relative_returns.target, log.relative_returns.target)
    np.testing.assert_array_equal(loaded.nominal_game.initial_std, log.nominal_game.initial_std)
    assert loaded.true_game.sigma_interaction == log.true_game.sigma_interaction
    np.testing.assert_array_equal(loaded.finish_steps, log.finish_steps)
    assert not loaded.ended_early.any()
    assert not list(tmp_path.glob(".*.tmp")), "no temporary file is left behind"


def test_problem_holds_only_what_an_estimator_may_see(log):
    problem = log.problem()
    assert problem.observer == 0
    assert set(np.unique(problem.measurements.landmark_returns.observer)) == {0}
    measured = np.unique(log.landmark_returns.landmark[log.landmark_returns.observer == 0])
    assert problem.n_landmarks == len(measured)
    np.testing.assert_array_equal(problem.landmark_ids, measured)
    # the initial-state knowledge: the ego's true state, the others' nominal ones with a prior
    np.testing.assert_array_equal(problem.game.initial_states[0], log.states[0, 0])
    assert np.all(problem.game.initial_std[0] == 0) and np.all(problem.game.initial_std[1:] > 0)
    assert not np.allclose(problem.game.initial_states[1:], log.states[1:, 0])
    for name in vars(problem):
        value = getattr(problem, name)
        assert not (isinstance(value, np.ndarray) and value.shape == log.states.shape)
    assert not hasattr(problem, "states") and not hasattr(problem, "landmarks")


def test_truncated_file_raises_log_format_error(log, tmp_path):
    path = log.save(tmp_path / "episode.npz")
    data = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(LogFormatError, match="cut.npz"):
        EpisodeLog.load(tmp_path / "cut.npz")


def test_foreign_files_raise_log_format_error(tmp_path):
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(LogFormatError, match="no header"):
        EpisodeLog.load(tmp_path / "other.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(LogFormatError, match="not a readable episode log"):
        EpisodeLog.load(tmp_path / "text.npz")
    np.savez(tmp_path / "schema.npz", header=np.array(json.dumps({"schema": "something-else"})))
    with pytest.raises(LogFormatError, match="something-else"):
        EpisodeLog.load(tmp_path / "schema.npz")


def _rewrite(path, out, **changes):
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    arrays.update(changes)
    np.savez(out, **arrays)


@pytest.mark.slow
def test_other_version_and_bad_shapes_are_named(log, tmp_path):
    path = log.save(tmp_path / "episode.npz")
    header = json.loads(str(np.load(path)["header"]))
    header["version"] = 99
    _rewrite(path, tmp_path / "v99.npz", header=np.array(json.dumps(header)))
    with pytest.raises(LogFormatError, match="version 99.*reads versions 1, 2"):
        EpisodeLog.load(tmp_path / "v99.npz")
    _rewrite(path, tmp_path / "shape.npz", controls=np.zeros((4, 3)))
    with pytest.raises(LogFormatError, match="'controls' has shape"):
        EpisodeLog.load(tmp_path / "shape.npz")
    _rewrite(path, tmp_path / "dtype.npz", states=log.states.astype(np.int64))
    with pytest.raises(LogFormatError, match="'states' has dtype"):
        EpisodeLog.load(tmp_path / "dtype.npz")
    bad_index = log.landmark_returns.landmark.copy()
    bad_index[0] = 999
    _rewrite(path, tmp_path / "index.npz", **{"landmark_returns/landmark": bad_index})
    with pytest.raises(LogFormatError, match="index outside"):
        EpisodeLog.load(tmp_path / "index.npz")


def test_save_failure_leaves_no_partial_file(log, tmp_path, monkeypatch):
    target = tmp_path / "episode.npz"
    log.save(target)
    before = target.read_bytes()

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez_compressed", boom)
    with pytest.raises(KeyboardInterrupt):
        log.save(target)
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["episode.npz"]
    assert zipfile.is_zipfile(target)


def test_problem_of_another_observer_knows_only_its_own_start(log):
    """Observer 2: its own true start is known; every other start, the configured observer's
    included, is the nominal start with the initial_state_std prior."""
    problem = log.problem(observer=2)
    g, cfg = problem.game, log.config
    np.testing.assert_array_equal(g.initial_states[2], log.states[2, 0])
    assert np.all(g.initial_std[2] == 0.0)
    nominal = nominal_initial_states(cfg)
    for i in (0, 1, 3):
        np.testing.assert_array_equal(g.initial_states[i], nominal[i])
        np.testing.assert_array_equal(g.initial_std[i], cfg["initial_state_std"])
    np.testing.assert_array_equal(nominal[0], [cfg["start_offsets"][0], cfg["start_lanes"][0] * cfg["lane_width"], 0.0])
    assert not np.allclose(g.initial_states[0], log.states[0, 0])  # vehicle 0's true start is not handed out
    assert set(problem.measurements.landmark_returns.observer.tolist()) == {2}
    # the configured observer's problem is the scenario's told game (no driver variation here:
    # its own objective, which it is told, is the nominal one)
    told = log.problem().game
    for f in dataclasses.fields(told):
        np.testing.assert_array_equal(getattr(told, f.name), getattr(log.nominal_game, f.name))


def test_known_initial_states_all_tells_every_start_to_every_observer():
    config = validate_config({"known_initial_states": "all", "horizon": 5})
    sc = make_scenario(config, seed=4)
    controls = np.zeros((sc.n_vehicles, 5))
    states = rollout(sc.initial_states, controls, config["speed"], config["dt"])
    empty = LandmarkReturns(*(np.zeros(0, np.int64),) * 3, np.zeros((0, 2)), np.zeros((0, 2)))
    rel = RelativeReturns(*(np.zeros(0, np.int64),) * 3, np.zeros((0, 2)), np.zeros((0, 2)))
    log = EpisodeLog.from_episode(
        config=config, seed=4, states=states, controls=controls, landmarks=sc.landmarks,
        landmark_kinds=sc.landmark_kinds, landmark_returns=empty, relative_returns=rel,
        true_game=sc.true_game, nominal_game=sc.nominal_game,
    )  # fmt: skip
    for j in range(sc.n_vehicles):
        g = log.problem(observer=j).game
        np.testing.assert_array_equal(g.initial_states, states[:, 0])
        assert np.all(g.initial_std == 0.0)


def test_unmeasured_landmarks_are_not_revealed(log):
    """The problem holds the measured landmarks only, re-indexed 0..M-1: adding landmarks the
    observer never measured (other kinds, other count) changes nothing in it."""
    problem = log.problem()
    ids = problem.landmark_ids
    lm = problem.measurements.landmark_returns
    assert lm.landmark.max() == problem.n_landmarks - 1 and len(np.unique(lm.landmark)) == problem.n_landmarks
    np.testing.assert_array_equal(ids[lm.landmark], log.landmark_returns.landmark[log.landmark_returns.observer == 0])
    np.testing.assert_array_equal(problem.landmark_kinds, log.landmark_kinds[ids])
    more = dataclasses.replace(
        log,
        landmarks=np.vstack([log.landmarks, [[5000.0, 50.0], [6000.0, -50.0]]]),
        landmark_kinds=np.append(log.landmark_kinds, ["exit_sign", "exit_sign"]),
    )
    other = more.problem()
    assert other.n_landmarks == problem.n_landmarks
    np.testing.assert_array_equal(other.landmark_kinds, problem.landmark_kinds)
    np.testing.assert_array_equal(other.measurements.landmark_returns.landmark, lm.landmark)


def test_last_sensed_steps(log):
    k = log.steps
    # observer 0 sees vehicle 1 at every step and never 2 or 3; its own entry is its finish step
    np.testing.assert_array_equal(log.problem().last_sensed_steps, [k, k, -1, -1])
    cut = dataclasses.replace(
        log,
        relative_returns=log.relative_returns.select(log.relative_returns.step <= 7),
        finish_steps=np.array([k, 7, k, k]),
    )
    np.testing.assert_array_equal(cut.problem().last_sensed_steps, [k, 7, -1, -1])
    np.testing.assert_array_equal(cut.problem(observer=1).last_sensed_steps, [-1, 7, -1, -1])


def _unlimited_log(finish, controls_after=0.0):
    """A log whose inter-vehicle returns are those of version 1 (unlimited sensing): every pair
    of vehicles still driving at a step, both ways; states coast on after a vehicle finishes."""
    config = validate_config({"horizon": 12, "noise_std": 0.2})
    sc = make_scenario(config, seed=2)
    n, k = sc.n_vehicles, 12
    controls = np.full((n, k), 0.001)
    for i, f in enumerate(finish):
        controls[i, f:] = controls_after
    states = rollout(sc.initial_states, controls, config["speed"], config["dt"])
    rows = [
        (s, o, t) for s in range(k + 1) for o in range(n) for t in range(n) if o != t and s <= min(finish[o], finish[t])
    ]
    step, obs, tgt = (np.array(c, dtype=np.int64) for c in zip(*rows, strict=True))
    rel = RelativeReturns(
        step, obs, tgt, sensors.relative_position(states[obs, step], states[tgt, step]), np.full((len(step), 2), 0.2)
    )
    empty = LandmarkReturns(*(np.zeros(0, np.int64),) * 3, np.zeros((0, 2)), np.zeros((0, 2)))
    return EpisodeLog.from_episode(
        config=config, seed=2, states=states, controls=controls, landmarks=sc.landmarks,
        landmark_kinds=sc.landmark_kinds, landmark_returns=empty, relative_returns=rel,
        true_game=sc.true_game, nominal_game=sc.nominal_game, finish_steps=np.array(finish),
    )  # fmt: skip


def _as_version_1(log, path, out, keep_finish=False):
    """Rewrite a saved log in the version-1 layout: version 1, no odometry, no finish_steps
    (files written before ff90d24) unless ``keep_finish``."""
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files if not name.startswith("odometry/")}
    if not keep_finish:
        del arrays["finish_steps"]
    header = json.loads(str(arrays["header"]))
    header["version"] = 1
    del header["config"]["ego_odometry_std"]
    arrays["header"] = np.array(json.dumps(header))
    np.savez(out, **arrays)
    return out


@pytest.mark.parametrize("finish", [(12, 12, 12, 12), (12, 5, 9, 5), (7, 7, 3, 12), (12, 4, 9, 9)])
@pytest.mark.slow
def test_version_1_files_are_migrated(finish, tmp_path):
    log = _unlimited_log(finish)
    v1 = _as_version_1(log, log.save(tmp_path / "v2.npz"), tmp_path / "v1.npz")
    loaded = EpisodeLog.load(v1)
    np.testing.assert_array_equal(loaded.finish_steps, finish)
    assert len(loaded.odometry) == 0
    np.testing.assert_array_equal(loaded.states, log.states)
    kept = EpisodeLog.load(_as_version_1(log, tmp_path / "v2.npz", tmp_path / "v1f.npz", keep_finish=True))
    np.testing.assert_array_equal(kept.finish_steps, finish)


def test_version_1_files_that_cannot_be_migrated_say_what_to_do(tmp_path):
    # vehicles 0 and 2 last seen together at step 9 and neither steers after: which drove on is unknown
    log = _unlimited_log((12, 4, 9, 9))
    log = dataclasses.replace(log, controls=np.where(np.arange(12) >= 9, 0.0, log.controls))
    v1 = _as_version_1(log, log.save(tmp_path / "v2.npz"), tmp_path / "v1.npz")
    with pytest.raises(LogFormatError, match="cannot be recovered: re-record the episode"):
        EpisodeLog.load(v1)


def test_odometry_is_off_by_default_and_drawn_from_its_own_stream(log, tmp_path):
    assert len(log.odometry) == 0 and len(log.problem().measurements.odometry) == 0
    sigma = 0.5
    config = {**log.config, "ego_odometry_std": sigma}
    fields = {f.name: getattr(log, f.name) for f in dataclasses.fields(log)}
    fields.pop("dt"), fields.pop("odometry")
    finish = np.array([log.steps, 9, log.steps, 4])
    drawn = draw_odometry(config, log.seed, log.controls, finish)
    on = EpisodeLog.from_episode(**{**fields, "config": config, "finish_steps": finish, "odometry": drawn})
    od = on.odometry
    # every vehicle's controls on the steps it drove, no more
    assert len(od) == 2 * log.steps + 9 + 4
    assert np.max(od.step[od.observer == 1]) == 8 and np.max(od.step[od.observer == 3]) == 3
    err = od.values - on.controls[od.observer, od.step]
    assert abs(err.std() - sigma) < 0.1 * sigma and np.all(od.std == sigma)  # 350 draws: ±10 %
    # a log cut at an earlier step holds the same draws (the stream is step-major)
    short_odometry = draw_odometry(config, log.seed, log.controls[:, :10], np.full(4, 10))
    short = EpisodeLog.from_episode(
        **{**fields, "config": config, "states": log.states[:, :11], "controls": log.controls[:, :10]},
        odometry=short_odometry,
    )
    first = (od.step < 10) & (od.observer == 0)
    np.testing.assert_array_equal(short.odometry.values[short.odometry.observer == 0], od.values[first])
    # the odometry stream was appended: the five older streams draw what they drew before it existed
    streams = random_streams(11)
    for name, child in zip(STREAMS[:5], np.random.SeedSequence(11).spawn(5), strict=True):
        assert streams[name].random() == np.random.default_rng(child).random()
    assert STREAMS[-1] == "odometry"
    # saved and loaded, and given to the observer's problem only
    loaded = EpisodeLog.load(on.save(tmp_path / "odo.npz"))
    np.testing.assert_array_equal(loaded.odometry.values, od.values)
    p = loaded.problem(observer=3)
    assert set(p.measurements.odometry.observer.tolist()) == {3} and len(p.measurements.odometry) == 4


def test_the_driver_model_is_recorded_and_told_to_the_problem(log, tmp_path):
    # a log that did not record how its vehicles were driven tells no driver kind, and the
    # simulator's process noise from its config
    assert log.drivers is None and log.problem().drivers is None
    np.testing.assert_array_equal(log.problem().process_noise_std, log.config["process_noise_std"])
    assert EpisodeLog.load(log.save(tmp_path / "none.npz")).drivers is None
    told = dataclasses.replace(log, drivers="feedback")
    loaded = EpisodeLog.load(told.save(tmp_path / "feedback.npz"))
    assert loaded.drivers == "feedback" and loaded.problem().drivers == "feedback"
    header = json.loads(str(np.load(tmp_path / "feedback.npz")["header"]))
    header["drivers"] = 3
    _rewrite(tmp_path / "feedback.npz", tmp_path / "bad.npz", header=np.array(json.dumps(header)))
    with pytest.raises(LogFormatError, match="drivers must be a string, got 3"):
        EpisodeLog.load(tmp_path / "bad.npz")
