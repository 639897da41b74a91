"""Episode logs: round trip, atomic writes, and clear errors on bad files."""

import json
import zipfile

import numpy as np
import pytest

from gtpslam_env import sensors
from gtpslam_env.config import validate_config
from gtpslam_env.dynamics import rollout
from gtpslam_env.log import EpisodeLog, LogFormatError
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns
from gtpslam_env.scenario import make_scenario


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
    keep = z[..., 0] < config["sensing_range"]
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
    assert set(np.unique(problem.observations.landmark_returns.observer)) == {0}
    assert problem.n_landmarks == len(log.landmarks)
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


def test_other_version_and_bad_shapes_are_named(log, tmp_path):
    path = log.save(tmp_path / "episode.npz")
    header = json.loads(str(np.load(path)["header"]))
    header["version"] = 99
    _rewrite(path, tmp_path / "v99.npz", header=np.array(json.dumps(header)))
    with pytest.raises(LogFormatError, match="version 99"):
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
