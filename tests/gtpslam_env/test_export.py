"""``gtpslam export`` / gtpslam_env.export: the TUM files and landmarks.csv, bad input, and
evo's APE on the files against the project's own position RMSE (evo is an optional test
dependency: those tests skip without it)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest

from gtpslam_env import cli
from gtpslam_env.export import ExportError, export, export_tum
from gtpslam_env.log import EpisodeLog
from gtpslam_env.metrics import rmse
from tests.helpers import estimate, saved_episode, tiny_log


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """The episode, gtp-slam's estimate of it, and the folder `gtpslam export` wrote."""
    import estimators

    tmp = tmp_path_factory.mktemp("export")
    log, path = saved_episode(tmp)
    assert cli.main(["export", str(path), "--estimator", "gtp-slam", "--format", "tum", "--out", str(tmp / "tum")]) == 0
    est = estimators.make("gtp-slam").estimate(EpisodeLog.load(path).problem())
    return log, est, tmp / "tum"


def read_tum(path: Path) -> np.ndarray:
    rows = np.loadtxt(path, comments="#", ndmin=2)
    assert rows.shape[1] == 8
    return rows


@pytest.mark.slow
def test_the_files_hold_every_driven_step_of_truth_and_estimate(exported):
    log, est, out = exported
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["landmarks.csv"] + [f"vehicle_{i}.{w}.tum" for i in range(4) for w in ("truth", "estimate")]
    )
    for i in range(4):
        f = int(log.finish_steps[i])
        for what, states in (("truth", log.states), ("estimate", est.states)):
            rows = read_tum(out / f"vehicle_{i}.{what}.tum")
            assert rows.shape == (f + 1, 8)  # k = 0 … finish: vehicle 2 stops at 25
            np.testing.assert_allclose(rows[:, 0], np.arange(f + 1) * log.dt, rtol=0, atol=1e-9)
            np.testing.assert_array_equal(rows[:, 1:3], states[i, : f + 1, :2])  # full precision
            np.testing.assert_array_equal(rows[:, 3:6], 0.0)
            theta = np.arctan2(rows[:, 6], rows[:, 7]) * 2  # qz = sin θ/2, qw = cos θ/2
            np.testing.assert_allclose(np.cos(theta - states[i, : f + 1, 2]), 1.0, atol=1e-12)
            np.testing.assert_allclose(rows[:, 6] ** 2 + rows[:, 7] ** 2, 1.0, atol=1e-12)
    assert not list(out.glob(".*.tmp"))  # atomic writes leave no temporary file


@pytest.mark.slow
def test_landmarks_csv_holds_the_problems_landmarks(exported):
    log, est, out = exported
    problem = log.problem()
    with open(out / "landmarks.csv", newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["id", "kind", "truth_x", "truth_y", "estimate_x", "estimate_y"]
    assert [int(r["id"]) for r in rows] == problem.landmark_ids.tolist() and len(rows) == problem.n_landmarks > 0
    assert [r["kind"] for r in rows] == problem.landmark_kinds.tolist()
    truth = np.array([[float(r["truth_x"]), float(r["truth_y"])] for r in rows])
    np.testing.assert_array_equal(truth, log.landmarks[problem.landmark_ids])
    np.testing.assert_array_equal(np.array([[float(r["estimate_x"]), float(r["estimate_y"])] for r in rows]),
                                  est.landmarks)  # fmt: skip


def test_export_function_and_finish_steps(tmp_path):
    log = tiny_log(finish_steps=(3, 1), measured=(2,))
    s = log.states + 0.5
    written = export(estimate(s, log.landmarks[[2]] + 1.0), log, tmp_path)
    assert written == export_tum(estimate(s, log.landmarks[[2]] + 1.0), log, tmp_path)
    assert [p.name for p in written.estimate] == ["vehicle_0.estimate.tum", "vehicle_1.estimate.tum"]
    assert [len(read_tum(p)) for p in written.truth] == [4, 2]
    lines = written.landmarks.read_text().splitlines()
    assert len(lines) == 2 and lines[1].startswith(f"2,{log.landmark_kinds[2]},")
    none = export(estimate(s, None), log, tmp_path / "none")  # no landmark estimate: nan columns
    assert none.landmarks.read_text().splitlines()[1].endswith(",nan,nan")


def test_bad_estimates_and_formats_raise_and_write_nothing(tmp_path):
    log = tiny_log(measured=(0, 2))
    with pytest.raises(ExportError, match="unknown export format 'kml': expected one of tum"):
        export(estimate(log.states, None), log, tmp_path / "a", format="kml")
    with pytest.raises(ExportError, match=r"estimate.landmarks has shape \(3, 2\), expected \(2, 2\)"):
        export(estimate(log.states, log.landmarks), log, tmp_path / "b")
    with pytest.raises(ExportError, match=r"estimate.states has shape \(2, 2, 3\), expected \(2, 4, 3\)"):
        export(estimate(log.states[:, :2], None), log, tmp_path / "c")
    assert not any((tmp_path / d).exists() for d in "abc")


@pytest.mark.slow
def test_cli_bad_input_is_a_clear_error(tmp_path, capsys):
    log = tiny_log()
    path = log.save(tmp_path / "tiny.npz")
    (tmp_path / "foreign.npz").write_bytes(b"not a zip file")
    np.savez(tmp_path / "noheader.npz", states=np.zeros(3))
    cases = [
        (["export", str(path), "--estimator", "no-such", "--out", "o"], "unknown estimator 'no-such'"),
        (["export", str(path), "--estimator", "gtp-slam:bogus=1", "--out", "o"], "has no option 'bogus'"),
        (["export", str(tmp_path / "missing.npz"), "--out", "o"], "no such file"),
        (["export", str(tmp_path / "foreign.npz"), "--out", "o"], "is not a readable episode log"),
        (["export", str(tmp_path / "noheader.npz"), "--out", "o"], "it has no header"),
        (["export", str(path), "--format", "kitti", "--out", "o"], "unknown format 'kitti': expected one of tum"),
    ]
    for argv, message in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("gtpslam export: error: ") and message in err and "Traceback" not in err, (argv, err)
    (tmp_path / "file").write_text("")  # --out names a file: cannot make the folder
    assert cli.main(["export", str(path), "--estimator", "prediction", "--out", str(tmp_path / "file")]) == 2
    assert "gtpslam export: error: cannot write" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


# --- evo ------------------------------------------------------------------------------


def evo_ape_errors(truth: Path, est: Path) -> np.ndarray:
    """evo's per-pose APE (translation part, no alignment) of an estimate file against a truth file."""
    from evo.core import metrics, sync
    from evo.tools import file_interface

    ref, traj = sync.associate_trajectories(
        file_interface.read_tum_trajectory_file(str(truth)), file_interface.read_tum_trajectory_file(str(est))
    )
    assert ref.num_poses == traj.num_poses
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, traj))
    return np.asarray(ape.error)


@pytest.mark.slow
def test_evo_ape_matches_the_project_rmse(exported):
    """evo's APE on each vehicle's files, over the steps rmse scores (k ≥ 1: evo's error at k = 0 is
    left out), is rmse's per-vehicle and pooled position RMSE to 1e-6 m."""
    pytest.importorskip("evo")
    log, est, out = exported
    m = rmse(est, log)
    errors = [evo_ape_errors(out / f"vehicle_{i}.truth.tum", out / f"vehicle_{i}.estimate.tum") for i in range(4)]
    assert [e.size for e in errors] == [int(f) + 1 for f in log.finish_steps]
    scored = [e[1:] for e in errors]
    assert [e.size for e in scored] == m["vehicle_scored_steps"]
    for i, e in enumerate(scored):
        assert math.sqrt(np.mean(e**2)) == pytest.approx(m["vehicle_position"][i], abs=1e-6)
    pooled = math.sqrt(sum(float(np.sum(e**2)) for e in scored) / m["scored_steps"])
    assert pooled == pytest.approx(m["position"], abs=1e-6)
    assert m["position"] > 0.01  # a real estimate: the comparison is not of zeros
    # at k = 0 evo measures the start error rmse leaves out: the ego's is known (0), the others' are a prior
    assert errors[0][0] == pytest.approx(0.0, abs=1e-9)
