"""The Monte Carlo benchmark: outputs that agree, seeds independent of workers, resume after a kill."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import estimators
from gtpslam_env.benchmark import BenchmarkError, BenchmarkSpec, experiment_seed, read_table, run_benchmark
from gtpslam_env.benchmark import sweep as sweep_module

SMALL = {"noise": (0.1, 0.5), "runs": 2, "estimators": ("potential", "prediction")}


def small_spec(**kw):
    return BenchmarkSpec(**{**SMALL, **kw})


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "small"
    result = run_benchmark(small_spec(), out, workers=1, progress=False)
    return out, result


def _strip_timing(rows):
    return [{k: v for k, v in r.items() if k != "wall_time"} for r in rows]


def test_outputs_exist_and_agree(finished):
    out, result = finished
    rows = read_table(out / "results.csv")
    assert len(rows) == 2 * 2 * 2  # σ × runs × estimators
    assert {r["status"] for r in rows} <= {"ok", "not-converged"}
    assert all(r["vehicles_ended_early"] == 0 for r in rows)  # no episode crashed
    summary = read_table(out / "summary.csv")
    assert len(summary) == 4
    for s in summary:
        group = [r for r in rows if r["noise_std"] == s["noise_std"] and r["estimator"] == s["estimator"]]
        assert s["runs"] == len(group) == 2
        assert s["position_median"] == pytest.approx(np.median([r["position"] for r in group]))
        assert s["landmark_q75"] == pytest.approx(np.percentile([r["landmark"] for r in group], 75))
    table = (out / "summary.md").read_text().splitlines()
    assert table[0].startswith("| σ | potential (veh / lm) | prediction (veh / lm)") and len(table) == 2 + 2
    assert f"{summary[0]['position_median']:.3f}" in table[2]
    assert (out / "rmse.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<svg" in (out / "rmse.svg").read_text()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["fingerprint"] == small_spec().fingerprint()
    assert manifest["versions"]["gtsam"] != "not installed"
    seeds = {(e["noise_std"], e["run"]): e["seed"] for e in manifest["experiments"]}
    assert seeds == {(s, r): experiment_seed(0, s, r) for s in (0.1, 0.5) for r in range(2)}
    assert {r["seed"] for r in rows} == set(seeds.values())
    assert result["timing"]["experiments_run"] == 4


def test_rerun_resumes_everything(finished):
    out, _ = finished
    before = (out / "results.csv").read_text()
    again = run_benchmark(small_spec(), out, workers=1, progress=False)
    assert again["timing"]["experiments_run"] == 0 and again["timing"]["experiments_resumed"] == 4
    assert (out / "results.csv").read_text() == before


def test_results_do_not_depend_on_worker_count(finished, tmp_path):
    out, _ = finished
    parallel = run_benchmark(small_spec(), tmp_path / "two", workers=2, progress=False)
    assert parallel["timing"]["experiments_run"] == 4
    assert _strip_timing(read_table(tmp_path / "two" / "results.csv")) == _strip_timing(read_table(out / "results.csv"))


def test_a_folder_of_another_benchmark_is_refused(finished):
    out, _ = finished
    with pytest.raises(BenchmarkError, match="different benchmark"):
        run_benchmark(small_spec(runs=3), out, workers=1, progress=False)


def test_seeds_depend_on_base_sigma_and_run_only():
    a = experiment_seed(0, 0.05, 3)
    assert a == experiment_seed(0, 0.05, 3)
    assert len({a, experiment_seed(1, 0.05, 3), experiment_seed(0, 0.1, 3), experiment_seed(0, 0.05, 4)}) == 4


def test_failing_estimator_is_recorded_and_the_sweep_goes_on(tmp_path):
    class Broken:
        name = "broken-test"
        options: dict = {}

        def estimate(self, problem):
            raise RuntimeError("singular system at step 12")

    estimators.register("broken-test", Broken)
    spec = BenchmarkSpec(noise=(0.2,), runs=1, estimators=("broken-test", "potential"))
    run_benchmark(spec, tmp_path / "b", workers=1, progress=False)
    rows = {r["estimator"]: r for r in read_table(tmp_path / "b" / "results.csv")}
    assert rows["broken-test"]["status"] == "failed"
    assert "RuntimeError: singular system at step 12" in rows["broken-test"]["error"]
    assert rows["potential"]["status"] == "ok" and rows["potential"]["position"] < 5
    only_failures = run_benchmark(BenchmarkSpec(noise=(0.2,), runs=1, estimators=("broken-test",)), tmp_path / "f")
    assert only_failures["paths"]["figure_png"].exists()  # nothing to plot on a log axis, and no crash


def test_crash_keeps_finished_runs(tmp_path, monkeypatch):
    calls = []
    real = sweep_module.run_experiment

    def flaky(exp):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(exp.key)
        return real(exp)

    monkeypatch.setattr(sweep_module, "run_experiment", flaky)
    with pytest.raises(KeyboardInterrupt):
        run_benchmark(small_spec(estimators=("potential",)), tmp_path / "c", workers=1, progress=False)
    assert len(list((tmp_path / "c" / "experiments").glob("*.json"))) == 2
    monkeypatch.setattr(sweep_module, "run_experiment", real)
    resumed = run_benchmark(small_spec(estimators=("potential",)), tmp_path / "c", workers=1, progress=False)
    assert resumed["timing"]["experiments_resumed"] == 2 and resumed["timing"]["experiments_run"] == 2


def test_resume_after_a_real_kill(tmp_path):
    """Kill `gtpslam benchmark` mid-sweep with SIGKILL; the rerun skips what finished."""
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "gtpslam_env.cli", "benchmark", "--noise", "0.1", "0.3", "--runs", "3",
           "--estimators", "potential", "--workers", "1", "--no-progress", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    exp_dir = out / "experiments"
    while time.time() < deadline and len(list(exp_dir.glob("*.json"))) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = len(list(exp_dir.glob("*.json")))
    assert 2 <= done_before < 6
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert f"{done_before} resumed" in rerun.stdout
    with open(out / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6 and all(r["status"] == "ok" for r in rows)
    assert not list(Path(out).rglob("*.tmp"))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"noise": ()}, "at least one noise level"),
        ({"noise": (0.1, -0.2)}, "noise level -0.2"),
        ({"runs": 0}, "runs = 0"),
        ({"config": {"nosie_std": 1}}, "nosie_std"),
        ({"config": {"noise_std": 0.1}}, "must not set 'noise_std'"),
        ({"estimators": ("gtp-slamm",)}, "unknown estimator 'gtp-slamm'"),
        ({"estimators": ("potential:max_iterations=zero",)}, "max_iterations"),
    ],
)
def test_bad_requests_are_named(kwargs, match, tmp_path):
    with pytest.raises(BenchmarkError, match=match):
        spec = small_spec(**kwargs)
        run_benchmark(spec, tmp_path / "x", workers=1, progress=False)


def test_unknown_preset_and_backend(tmp_path):
    with pytest.raises(BenchmarkError, match="unknown preset 'fast'"):
        BenchmarkSpec.preset("fast")
    with pytest.raises(BenchmarkError, match="unknown backend 'dask'"):
        run_benchmark(small_spec(), tmp_path / "y", backend="dask", progress=False)


KILLER = '''
import os, signal
from estimators import OptionsEstimator
from dataclasses import dataclass

@dataclass(frozen=True)
class Options:
    pass

class Killer(OptionsEstimator):
    """Kills its own process on the σ = 0.3 episodes (as the OOM killer would)."""
    name = "killer"
    Options = Options

    def estimate(self, problem):
        if abs(problem.observations.relative_returns.std[0, 0] - 0.3) < 1e-9:
            os.kill(os.getpid(), signal.SIGKILL)
        raise RuntimeError("not an estimator")
'''


def test_a_worker_killed_mid_run_fails_its_experiment_and_the_sweep_goes_on(tmp_path, monkeypatch):
    (tmp_path / "killer_plugin.py").write_text(KILLER)
    dist = tmp_path / "killer_plugin-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: killer-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[gtpslam_env.estimators]\nkiller = killer_plugin:Killer\n")
    monkeypatch.syspath_prepend(str(tmp_path))  # spawned workers inherit sys.path
    spec = BenchmarkSpec(noise=(0.1, 0.3), runs=2, estimators=("potential", "killer"))
    run_benchmark(spec, tmp_path / "k", workers=2, progress=False)
    rows = read_table(tmp_path / "k" / "results.csv")
    assert len(rows) == 8
    for r in rows:
        if r["noise_std"] == 0.3:
            assert r["status"] == "failed" and "worker process died" in r["error"]
        elif r["estimator"] == "potential":
            assert r["status"] == "ok"
        else:
            assert r["status"] == "failed" and "not an estimator" in r["error"]
