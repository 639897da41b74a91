"""``gtpslam dataset make``: manifests, the public part (no truth in its files), the truth part."""

from __future__ import annotations

import json
import shutil
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from gtpslam_env.datasets import (
    DatasetError,
    ProblemFormatError,
    load_logs,
    load_manifest,
    load_problems,
    make_dataset,
    read_problem,
)
from gtpslam_env.datasets.make import sha256_file
from gtpslam_env.datasets.problem_io import write_problem
from gtpslam_env.datasets.seeds import split_seed
from gtpslam_env.road import RingRoad, StraightRoad
from tests.gtpslam_env.datasets.conftest import SHORT
from tests.helpers import assert_same


def test_manifests_record_versions_code_hashes_and_config(split):
    root, made = split
    public, truth = load_manifest(root / "public"), load_manifest(root / "truth")
    assert public["part"] == "public" and truth["part"] == "truth" and public["split"] == "test"
    assert public["dataset_id"] == truth["dataset_id"] and len(public["dataset_id"]) == 16
    assert public["versions"]["gtpslam-env"] and public["versions"]["numpy"] == np.__version__
    assert len(public["code"]) == 16 and public["config"] == SHORT
    assert public["configs"]["0.5000"]["noise_std"] == 0.5 and public["configs"]["1.0000"]["horizon"] == 20
    assert [e["id"] for e in public["episodes"]] == ["sigma0.5000_ep0000", "sigma1.0000_ep0000"]
    for part, manifest in (("public", public), ("truth", truth)):
        for e in manifest["episodes"]:
            assert sha256_file(root / part / e["file"]) == e["sha256"] and e["steps"] == 20
    assert truth["public_manifest_sha256"] == sha256_file(root / "public" / "manifest.json")
    assert [e["seed"] for e in truth["episodes"]] == [split_seed("test", "highway", s, 0) for s in (0.5, 1.0)]
    assert all("seed" not in e for e in public["episodes"])
    assert load_manifest(root, part="public")["folder"] == str(root / "public")  # the split's root works too


def test_public_problem_is_the_logs_problem(split):
    root, _ = split
    problems, logs = load_problems(root / "public"), load_logs(root / "truth")
    assert problems.keys() == logs.keys()
    for eid, problem in problems.items():
        assert_same(problem, logs[eid].problem(), eid)
        assert logs[eid].seed == split_seed("test", "highway", logs[eid].config["noise_std"], 0)


@pytest.mark.parametrize(
    "road",
    [
        StraightRoad(np.array([0.0, 4.0, 8.0]), 4.0, ramp_end=300.0),
        RingRoad(120.0, np.array([0.0, 4.0, 8.0]), 4.0),
        None,
    ],
    ids=["ramp", "ring", "none"],
)
def test_a_problem_file_keeps_its_road(split, tmp_path, road):
    root, _ = split
    problem = replace(next(iter(load_problems(root / "public").values())), road=road)
    write_problem(problem, tmp_path / "p.npz")
    assert_same(read_problem(tmp_path / "p.npz"), problem)


def _public_bytes_and_values(folder: Path) -> tuple[bytes, np.ndarray]:
    """Every byte of the public part (raw file, decompressed arrays) and every float value it holds."""
    blob, values = b"", []
    for path in sorted(folder.iterdir()):
        blob += path.read_bytes()
        if path.suffix == ".npz":
            with zipfile.ZipFile(path) as z:
                blob += b"".join(z.read(name) for name in z.namelist())
            with np.load(path) as data:
                for name in data.files:
                    if np.issubdtype(data[name].dtype, np.floating):
                        values.append(data[name].ravel())
    return blob, np.concatenate(values)


def test_public_files_contain_no_truth(split):
    """Scan the public part for every truth array and every truth value (states after x_0, controls,
    landmark positions, the others' true starts, differing true objectives) and for the seeds."""
    root, _ = split
    blob, public_values = _public_bytes_and_values(root / "public")
    for eid, log in load_logs(root / "truth").items():
        ego = int(log.config["observer"])
        told = log.problem().game
        assert str(log.seed).encode() not in blob, f"{eid}: its seed is in the public files"
        arrays = [log.states, log.controls, log.landmarks, log.states[:, 1:], log.states[..., :2]]
        arrays += [log.states[i] for i in range(log.n_vehicles)] + [log.controls[i] for i in range(log.n_vehicles)]
        arrays += [log.landmarks[j] for j in range(len(log.landmarks))]
        arrays += [log.states[i, 0] for i in range(log.n_vehicles) if i != ego]  # the others' true starts
        for name in ("initial_states", "lane_targets", "sigma_lane", "sigma_heading", "sigma_control"):
            true, nominal = np.asarray(getattr(log.true_game, name)), np.asarray(getattr(told, name))
            if not np.array_equal(true, nominal):
                arrays.append(true)
        for arr in arrays:
            assert np.ascontiguousarray(arr).tobytes() not in blob, f"{eid}: a truth array is in the public files"
        truth_values = np.concatenate(
            [log.states[:, 1:].ravel(), log.controls.ravel(), log.landmarks.ravel()]
            + [log.states[i, 0] for i in range(log.n_vehicles) if i != ego]
        )
        leaked = np.isin(truth_values, public_values)
        assert not leaked.any(), f"{eid}: truth values {truth_values[leaked][:5]} are in the public files"


def test_poisoned_truth_leaves_the_estimate_unchanged(split, tmp_path):
    """Change every truth file: an estimator's answer on the public part does not move (it never
    reads the truth), while the scorer does see the change (the truth part is what it scores against)."""
    import estimators

    root, _ = split
    shutil.copytree(root, tmp_path / "split")
    clean = {eid: estimators.run("gtp-slam", p).estimate for eid, p in load_problems(root / "public").items()}
    truth = load_manifest(tmp_path / "split" / "truth")
    for e in truth["episodes"]:
        path = tmp_path / "split" / "truth" / e["file"]
        log = load_logs(root / "truth")[e["id"]]
        poisoned = replace(log, states=log.states + 3.0, landmarks=log.landmarks[::-1] * 2.0, seed=0)
        poisoned.save(path)
        e["sha256"] = sha256_file(path)
    (tmp_path / "split" / "truth" / "manifest.json").write_text(json.dumps(truth))
    for eid, problem in load_problems(tmp_path / "split" / "public").items():
        again = estimators.run("gtp-slam", problem).estimate
        assert np.array_equal(again.states, clean[eid].states) and np.array_equal(again.landmarks, clean[eid].landmarks)
    assert load_logs(tmp_path / "split" / "truth")["sigma0.5000_ep0000"].seed == 0  # the poison is in place


@pytest.mark.slow
def test_every_builtin_estimator_accepts_a_public_problem(split):
    """Every registered estimator that does not read the truth runs on a public part's problem alone."""
    import estimators

    root, _ = split
    problem = load_problems(root / "public")["sigma0.5000_ep0000"]
    for name in estimators.names():
        if getattr(estimators.make(name), "reads_truth", False):
            continue  # an oracle needs the true objectives: not in a public part, by design
        run = estimators.run(name, problem)
        assert run.estimate.states.shape == (problem.n_players, problem.horizon + 1, 3), name


def test_load_problems_detects_a_changed_file(split, tmp_path):
    root, _ = split
    shutil.copytree(root / "public", tmp_path / "public")
    path = tmp_path / "public" / "sigma1.0000_ep0000.npz"
    shutil.copy(tmp_path / "public" / "sigma0.5000_ep0000.npz", path)
    with pytest.raises(DatasetError, match=r"sigma1\.0000_ep0000\.npz does not match its SHA-256"):
        load_problems(tmp_path / "public")
    assert len(load_problems(tmp_path / "public", verify=False)) == 2
    path.unlink()
    with pytest.raises(DatasetError, match=r"sigma1\.0000_ep0000\.npz is missing"):
        load_problems(tmp_path / "public")


def test_malformed_problem_files(split, tmp_path):
    root, _ = split
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ProblemFormatError, match="bad.npz is not a readable problem file"):
        read_problem(bad)
    with pytest.raises(ProblemFormatError, match="not a gtpslam-env problem file"):
        read_problem(root / "truth" / "sigma0.5000_ep0000.npz")  # an episode log is not a problem file
    with np.load(root / "public" / "sigma0.5000_ep0000.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays["relative_returns/values"] = arrays["relative_returns/values"][:-1]
    np.savez(tmp_path / "cut.npz", **arrays)
    with pytest.raises(ProblemFormatError, match=r"cut.npz: array 'relative_returns/values' has shape"):
        read_problem(tmp_path / "cut.npz")


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"split": "valid"}, "split 'valid' is unknown"),
        ({"scenario": "moon"}, "scenario 'moon' is unknown"),
        ({"noise_levels": [0.5, -1.0]}, "expected one or more σ > 0"),
        ({"noise_levels": [0.5, 0.5]}, "repeat a σ"),
        ({"episodes": 0}, "episodes = 0 is invalid"),
        ({"config": {"noise_std": 0.3}}, "config\\['noise_std'\\] is set by the dataset"),
        ({"drivers": "robot"}, "drivers 'robot' are unknown"),
    ],
)
def test_bad_requests(tmp_path, kwargs, match):
    args = {"scenario": "highway", "noise_levels": [0.5], "episodes": 1, "split": "test", "out": tmp_path}
    with pytest.raises(DatasetError, match=match):
        make_dataset(**{**args, **kwargs})


def test_an_existing_dataset_is_not_overwritten(split):
    root, _ = split
    with pytest.raises(DatasetError, match="manifest.json exists"):
        make_dataset("highway", [0.5], 1, "test", root, config=SHORT)


def test_a_train_split_holds_full_logs(tmp_path):
    made = make_dataset("highway", [0.3], 1, "train", tmp_path, config={"horizon": 10})
    manifest = made.manifests["full"]
    assert made.parts == {"full": tmp_path} and manifest["part"] == "full"
    (eid,) = load_logs(tmp_path)
    log = load_logs(tmp_path)[eid]
    assert log.seed == manifest["episodes"][0]["seed"] == split_seed("train", "highway", 0.3, 0)
    assert_same(load_problems(tmp_path)[eid], log.problem())
