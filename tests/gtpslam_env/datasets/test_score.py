"""``gtpslam score`` / ``gtpslam leaderboard``: the truth scores 0, an export scores what ``gtpslam
estimate`` prints, malformed submissions are refused with the file and line, covariances give the ANEES."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from gtpslam_env import cli
from gtpslam_env.datasets import (
    SubmissionError,
    leaderboard,
    load_logs,
    load_problems,
    score_submission,
    write_submission,
)
from gtpslam_env.export import export


def _truth_submission(root: Path, out: Path) -> Path:
    """The truth itself as a submission (``gtpslam export``'s files of an estimate equal to the truth)."""
    for eid, log in load_logs(root / "truth").items():
        exact = SimpleNamespace(states=log.states, landmarks=log.landmarks[log.measured_landmarks()])
        export(exact, log, out / eid)
    return out


@pytest.fixture(scope="module")
def gtp_submission(split, tmp_path_factory):
    """gtp-slam's submission on the public part, written by ``gtpslam dataset estimate``."""
    root, _ = split
    out = tmp_path_factory.mktemp("sub") / "gtp-slam"
    assert cli.main(["dataset", "estimate", str(root / "public"), "--estimator", "gtp-slam", "--out", str(out)]) == 0
    return out


def test_the_truth_scores_zero(split, tmp_path):
    root, _ = split
    row = score_submission(_truth_submission(root, tmp_path / "truth-sub"), root / "truth")
    for metric in ("vehicle_rmse", "ego_rmse", "landmark_rmse", "rpe"):
        assert row["overall"][metric]["mean"] == pytest.approx(0.0, abs=1e-9), metric
        for level in row["per_sigma"].values():
            assert level[metric]["high"] == pytest.approx(0.0, abs=1e-9)
    assert row["episodes_scored"] == 2 and row["covariances"] is False and row["overall"]["anees_position"] is None


def test_an_export_scores_what_gtpslam_estimate_prints(split, tmp_path, capsys):
    """``gtpslam export`` of each truth log (gtp-slam) as the submission: its row's per-episode RMSE equal
    ``gtpslam estimate --json``'s to 1e-6 (the TUM files round-trip the states)."""
    root, _ = split
    for path in sorted((root / "truth").glob("*.npz")):
        assert (
            cli.main(["export", str(path), "--estimator", "gtp-slam", "--out", str(tmp_path / "sub" / path.stem)]) == 0
        )
    capsys.readouterr()
    row = score_submission(tmp_path / "sub", root / "truth")
    for path in sorted((root / "truth").glob("*.npz")):
        assert cli.main(["estimate", str(path), "--estimator", "gtp-slam", "--json"]) == 0
        metrics = json.loads(capsys.readouterr().out)["metrics"]
        scored = row["episodes"][path.stem]
        assert scored["vehicle_rmse"] == pytest.approx(metrics["position"], abs=1e-6)
        assert scored["ego_rmse"] == pytest.approx(metrics["ego_position"], abs=1e-6)
        assert scored["landmark_rmse"] == pytest.approx(metrics["landmark"], abs=1e-6)


def test_a_public_part_submission_scores_like_the_logs_estimate(split, gtp_submission):
    import estimators
    from gtpslam_env.metrics import rmse, rpe

    root, _ = split
    row = score_submission(gtp_submission, root / "truth", name="gtp-slam")
    logs = load_logs(root / "truth")
    per_episode = []
    for eid, log in logs.items():
        est = estimators.run("gtp-slam", log).estimate
        assert row["episodes"][eid]["vehicle_rmse"] == pytest.approx(rmse(est, log)["position"], abs=1e-9)
        assert row["episodes"][eid]["rpe"] == pytest.approx(rpe(est, log)["position"], abs=1e-9)
        per_episode.append(rmse(est, log)["position"])
    # one episode per σ: each σ's mean is its episode's, the overall mean their mean
    assert row["overall"]["vehicle_rmse"]["mean"] == pytest.approx(np.mean(per_episode), abs=1e-12)
    assert row["per_sigma"]["0.5000"]["vehicle_rmse"]["mean"] == pytest.approx(per_episode[0], abs=1e-12)


@pytest.mark.slow
def test_covariances_give_the_anees(split, tmp_path):
    import estimators
    from gtpslam_env.metrics import nees

    root, _ = split
    logs = load_logs(root / "truth")
    values = []
    for eid, problem in load_problems(root / "public").items():
        est = estimators.run("gtp-slam:covariances=true", problem).estimate
        write_submission(est, problem, tmp_path / "sub" / eid)
        values.append(nees(est, logs[eid])["position"])
    row = score_submission(tmp_path / "sub", root / "truth")
    assert row["covariances"] is True
    a = row["overall"]["anees_position"]
    assert a["runs"] == 2 and a["value"] == pytest.approx(np.mean(values) / 2, rel=1e-6)
    assert a["low"] < 1.0 < a["high"]
    assert "ANEES" in leaderboard([row]) and f"{a['value']:.2f}" in leaderboard([row])


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    (dst / "leaderboard_row.json").unlink(missing_ok=True)
    return dst


def _edit_line(path: Path, line: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[line - 1] = text
    path.write_text("\n".join(lines) + "\n")


EP = "sigma1.0000_ep0000"


def _missing_episode(sub: Path) -> str:
    shutil.rmtree(sub / EP)
    return rf"{EP}: the episode's folder is missing"


def _wrong_step_count(sub: Path) -> str:
    path = sub / EP / "vehicle_2.estimate.tum"
    path.write_text("\n".join(path.read_text().splitlines()[:-3]) + "\n")
    return r"vehicle_2\.estimate\.tum: 18 poses, expected 21"


def _nan_pose(sub: Path) -> str:
    _edit_line(sub / EP / "vehicle_1.estimate.tum", 6, "0.8 nan 4.0 0 0 0 0 1")
    return r"vehicle_1\.estimate\.tum:6: a non-finite value"


def _not_a_number(sub: Path) -> str:
    _edit_line(sub / EP / "vehicle_0.estimate.tum", 3, "0.2 1O.0 4.0 0 0 0 0 1")
    return r"vehicle_0\.estimate\.tum:3: '1O\.0' is not a number"


def _wrong_time(sub: Path) -> str:
    _edit_line(sub / EP / "vehicle_3.estimate.tum", 4, "0.5 10.0 4.0 0 0 0 0 1")
    return r"vehicle_3\.estimate\.tum:4: t = 0\.5, expected 0\.4 \(step 2"


def _short_line(sub: Path) -> str:
    _edit_line(sub / EP / "vehicle_0.estimate.tum", 2, "0.0 1.0 2.0")
    return r"vehicle_0\.estimate\.tum:2: 3 values, expected 8"


def _missing_file(sub: Path) -> str:
    (sub / EP / "vehicle_3.estimate.tum").unlink()
    return r"vehicle_3\.estimate\.tum is missing"


def _nan_landmark(sub: Path) -> str:
    path = sub / EP / "landmarks.csv"
    lines = path.read_text().splitlines()
    cells = lines[2].split(",")
    cells[4] = "nan"
    _edit_line(path, 3, ",".join(cells))
    return r"landmarks\.csv:3: estimate_x is nan, expected a finite number"


def _missing_landmark(sub: Path) -> str:
    path = sub / EP / "landmarks.csv"
    first = path.read_text().splitlines()[1].split(",")[0]
    path.write_text("\n".join(line for i, line in enumerate(path.read_text().splitlines()) if i != 1) + "\n")
    return rf"landmarks\.csv: no row for landmark id {first}"


def _repeated_landmark(sub: Path) -> str:
    path = sub / EP / "landmarks.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join([*lines, lines[1]]) + "\n")
    return rf"landmarks\.csv:{len(lines) + 1}: landmark id \d+ repeats line 2"


def _unknown_landmark(sub: Path) -> str:
    path = sub / EP / "landmarks.csv"
    _edit_line(path, 2, "9999,sign,,,1.0,2.0")
    return r"landmarks\.csv:2: landmark id 9999 is not one the observer measured"


def _foreign_episode(sub: Path) -> str:
    shutil.copytree(sub / EP, sub / "sigma2.0000_ep0000")
    return r"sigma2\.0000_ep0000: not an episode of dataset"


@pytest.mark.parametrize(
    "damage",
    [
        _missing_episode,
        _wrong_step_count,
        _nan_pose,
        _not_a_number,
        _wrong_time,
        _short_line,
        _missing_file,
        _nan_landmark,
        _missing_landmark,
        _repeated_landmark,
        _unknown_landmark,
        _foreign_episode,
    ],
)
def test_a_malformed_submission_is_refused_with_file_and_line(split, gtp_submission, tmp_path, capsys, damage):
    """Each defect: a SubmissionError naming the file (and line), and from the CLI exit 2, the same
    message and no row written: nothing is scored half."""
    root, _ = split
    sub = _copy(gtp_submission, tmp_path / "sub")
    match = damage(sub)
    with pytest.raises(SubmissionError, match=match):
        score_submission(sub, root / "truth")
    assert cli.main(["score", str(sub), "--truth", str(root / "truth")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("gtpslam score: error: ") and str(sub) in err
    assert not (sub / "leaderboard_row.json").exists()


def test_score_and_leaderboard_commands(split, gtp_submission, tmp_path, capsys):
    root, _ = split
    truth_sub = _truth_submission(root, tmp_path / "truth-sub")
    assert cli.main(["score", str(gtp_submission), "--truth", str(root), "--name", "gtp-slam"]) == 0
    assert cli.main(["score", str(truth_sub), "--truth", str(root / "truth"), "--out", str(tmp_path / "t.json")]) == 0
    out = capsys.readouterr().out
    assert "| 1 | gtp-slam |" in out and "row: " in out
    rows = [gtp_submission / "leaderboard_row.json", tmp_path / "t.json"]
    assert cli.main(["leaderboard", *map(str, rows), "--out", str(tmp_path / "board.md")]) == 0
    table = capsys.readouterr().out
    assert table == (tmp_path / "board.md").read_text()
    lines = [line for line in table.splitlines() if line.startswith("| ")]
    assert lines[1].startswith("| 1 | truth-sub | 0.000 [0.000, 0.000]") and lines[2].startswith("| 2 | gtp-slam |")
    assert "highway/test (dataset " in table and "vehicle σ=0.5" in table and "vehicle σ=1" in table
    (tmp_path / "bad.json").write_text('{"schema": "x"}')
    assert cli.main(["leaderboard", str(tmp_path / "bad.json")]) == 2
    assert "bad.json is not a leaderboard row" in capsys.readouterr().err


def test_dataset_make_command(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["dataset", "make", "--noise", "0.4", "--episodes", "1", "--split", "test", "--out", str(out)]
    assert cli.main([*args, "--config", '{"horizon": 8}']) == 0
    text = capsys.readouterr().out
    assert "highway/test: 1 episodes" in text and "public: " in text and "truth: " in text
    assert len(load_problems(out / "public")) == 1
    assert cli.main([*args, "--config", '{"horizon": 8}']) == 2
    assert "manifest.json exists" in capsys.readouterr().err


def test_dataset_estimate_refuses_oracles_and_bad_folders(split, tmp_path, capsys):
    root, _ = split
    out = str(tmp_path / "sub")
    public = str(root / "public")
    assert cli.main(["dataset", "estimate", public, "--estimator", "oracle-objectives", "--out", out]) == 2
    assert "is an oracle" in capsys.readouterr().err
    assert cli.main(["dataset", "estimate", str(tmp_path), "--out", out]) == 2
    assert "manifest.json does not exist" in capsys.readouterr().err
    assert cli.main(["dataset", "estimate", str(root / "public"), "--estimator", "nope", "--out", out]) == 2
    assert "nope" in capsys.readouterr().err
