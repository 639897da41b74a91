"""The Monte Carlo benchmark: outputs that agree, seeds independent of workers, resume after a kill,
presets that compose, the drivers option and the start-error columns."""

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

import agents
import estimators
from estimators import registry
from gtpslam_env import cli
from gtpslam_env.benchmark import (
    SPARSE_SENSING,
    BenchmarkError,
    BenchmarkSpec,
    experiment_seed,
    read_table,
    run_benchmark,
)
from gtpslam_env.benchmark import sweep as sweep_module
from gtpslam_env.benchmark.stats import bootstrap_median_ci
from tests.helpers import check_measured, measured

SMALL = {"noise": (0.1, 0.5), "runs": 2, "estimators": ("potential", "bundle-adjustment")}


def small_spec(**kw):
    return BenchmarkSpec(**{**SMALL, **kw})


@pytest.fixture
def own_registry(monkeypatch):
    """Registrations made by a test stay in that test."""
    monkeypatch.setattr(registry, "_registered", dict(registry._registered))


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "small"
    result = run_benchmark(small_spec(), out, workers=1, progress=False)
    return out, result


def _strip_timing(rows):  # NaN (a column the metrics do not report) compares equal to NaN here
    return [{k: "nan" if v != v else v for k, v in r.items() if k != "wall_time"} for r in rows]


@pytest.mark.regression
@pytest.mark.slow
def test_outputs_exist_and_agree(finished):
    out, result = finished
    rows = read_table(out / "results.csv")
    assert len(rows) == 2 * 2 * 2  # σ × runs × estimators
    assert {r["status"] for r in rows} <= {"ok", "not-converged"}
    assert all(r["vehicles_ended_early"] == 0 for r in rows)  # no episode crashed
    # every non-ego vehicle's start error, finite; the ego (observer 0) has none
    assert all(np.isfinite([r["start_dx_1"], r["start_dx_2"], r["start_dx_3"]]).all() for r in rows)
    assert "start_dx_0" not in rows[0]
    summary = read_table(out / "summary.csv")
    assert len(summary) == 4
    for s in summary:
        group = [r for r in rows if r["noise_std"] == s["noise_std"] and r["estimator"] == s["estimator"]]
        assert s["runs"] == len(group) == 2
        assert s["position_median"] == pytest.approx(np.median([r["position"] for r in group]))
        assert s["landmark_q75"] == pytest.approx(np.percentile([r["landmark"] for r in group], 75))
        ci = bootstrap_median_ci(np.array([r["position"] for r in group]))
        assert (s["position_ci_low"], s["position_ci_high"]) == pytest.approx(ci)
        assert s["start_dx_3_mean"] == pytest.approx(np.mean([r["start_dx_3"] for r in group]))
        assert s["reference"] == "bundle-adjustment"
    potential = {s["noise_std"]: s for s in summary if s["estimator"] == "potential"}
    # the potential solve beats bundle adjustment in both σ = 0.5 runs, so 2/2 pairs, sign-test p = 2 · 0.5² = 0.5
    assert potential[0.5]["position_vs_reference_better"] == 1.0 and potential[0.5]["position_vs_reference_p"] == 0.5
    ba = {r["run"]: r["position"] for r in rows if r["noise_std"] == 0.5 and r["estimator"] == "bundle-adjustment"}
    pot = {r["run"]: r["position"] for r in rows if r["noise_std"] == 0.5 and r["estimator"] == "potential"}
    worst = measured("sweep.quick_outputs.worst_position_rmse", [max(pot.values()), max(ba.values())])
    assert max(pot.values()) < 1.5 * worst[0] and max(ba.values()) < 1.5 * worst[1]  # potential, BA: margin 1.5×
    table = (out / "summary.md").read_text().splitlines()
    vehicles = table.index("Vehicle position RMSE [m]:")
    assert table[vehicles + 2] == "| σ | potential | bundle-adjustment |"
    s0 = summary[0]
    assert f"| 0.10 | {s0['position_median']:.3f} [{s0['position_ci_low']:.3f}, " in table[vehicles + 4]
    assert any(line.startswith("| 0.50 | 2/2 (p 0.5) / ") for line in table)  # the paired table
    assert any(line.startswith("Mean signed along-road start error [m] of vehicles 1 / 2 / 3") for line in table)
    assert (out / "rmse.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<svg" in (out / "rmse.svg").read_text()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["fingerprint"] == small_spec().fingerprint()
    assert manifest["versions"]["gtsam"] != "not installed"
    seeds = {(e["noise_std"], e["run"]): e["seed"] for e in manifest["experiments"]}
    assert seeds == {(s, r): experiment_seed(0, s, r) for s in (0.1, 0.5) for r in range(2)}
    assert {r["seed"] for r in rows} == set(seeds.values())
    assert result["timing"]["experiments_run"] == 4


@pytest.mark.slow
def test_rerun_resumes_everything(finished):
    out, _ = finished
    before = (out / "results.csv").read_text()
    again = run_benchmark(small_spec(), out, workers=1, progress=False)
    assert again["timing"]["experiments_run"] == 0 and again["timing"]["experiments_resumed"] == 4
    assert (out / "results.csv").read_text() == before


@pytest.mark.slow
def test_resumed_experiments_of_other_code_are_counted_and_warned_about(tmp_path, capsys):
    out = tmp_path / "bench"
    first = run_benchmark(small_spec(runs=1), out, workers=1, progress=False)
    assert first["timing"]["experiments_from_other_code"] == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["code"] == sweep_module.code_fingerprint()
    path = sorted((out / "experiments").glob("*.json"))[0]
    record = json.loads(path.read_text())
    assert record["code"] == sweep_module.code_fingerprint()
    path.write_text(json.dumps({**record, "code": "0123456789abcdef"}))  # as if written before a change
    again = run_benchmark(small_spec(runs=1), out, workers=1, progress=False)
    assert again["timing"]["experiments_run"] == 0 and again["timing"]["experiments_from_other_code"] == 1
    args = ["benchmark", "--noise", "0.1", "0.5", "--runs", "1", "--estimators", "potential", "bundle-adjustment"]
    assert cli.main([*args, "--workers", "1", "--no-progress", "--out", str(out)]) == 0
    assert "1 of the resumed experiments were computed by other code" in capsys.readouterr().err


@pytest.mark.slow
def test_results_do_not_depend_on_worker_count(finished, tmp_path):
    out, _ = finished
    parallel = run_benchmark(small_spec(), tmp_path / "two", workers=2, progress=False)
    assert parallel["timing"]["experiments_run"] == 4
    assert _strip_timing(read_table(tmp_path / "two" / "results.csv")) == _strip_timing(read_table(out / "results.csv"))


@pytest.mark.slow
def test_a_folder_of_another_benchmark_is_refused(finished):
    out, _ = finished
    with pytest.raises(BenchmarkError, match="different benchmark"):
        run_benchmark(small_spec(runs=3), out, workers=1, progress=False)


def test_seeds_depend_on_base_sigma_and_run_only():
    a = experiment_seed(0, 0.05, 3)
    assert a == experiment_seed(0, 0.05, 3)
    assert len({a, experiment_seed(1, 0.05, 3), experiment_seed(0, 0.1, 3), experiment_seed(0, 0.05, 4)}) == 4


@pytest.mark.regression
@pytest.mark.slow
def test_failing_estimator_is_recorded_and_the_sweep_goes_on(tmp_path, own_registry):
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
    assert rows["potential"]["status"] == "ok"
    position = rows["potential"]["position"]
    assert position < 1.5 * measured("sweep.failing_estimator.potential_position_rmse", position)  # σ 0.2, run 0
    only_failures = run_benchmark(BenchmarkSpec(noise=(0.2,), runs=1, estimators=("broken-test",)), tmp_path / "f")
    assert only_failures["paths"]["figure_png"].exists()  # nothing to plot on a log axis, and no crash


@pytest.mark.slow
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


@pytest.mark.slow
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
@pytest.mark.slow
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
        if abs(problem.measurements.relative_returns.std[0, 0] - 0.3) < 1e-9:
            os.kill(os.getpid(), signal.SIGKILL)
        raise RuntimeError("not an estimator")
'''


@pytest.mark.slow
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


# --- presets, the drivers option, the start errors ------------------------------------


def _parse(*argv):
    return cli.benchmark.benchmark_spec(cli.build_parser().parse_args(["benchmark", *argv]))


@pytest.mark.slow
def test_sparse_preset_composes_with_the_mismatch_flags():
    spec = _parse("--preset", "sparse", "--estimators", "potential")
    assert spec.noise == BenchmarkSpec.preset("paper").noise and spec.runs == 50  # the paper's levels and runs
    assert spec.config == SPARSE_SENSING == {"vehicle_sensing_range": 15.0, "vehicle_field_of_view": 2 * np.pi / 3}
    both = _parse(
        "--preset", "sparse", "--driver-variation", "--known-initial-states", "all", "--runs", "3",
        "--config", '{"vehicle_sensing_range": 25.0, "process_noise_std": [0, 0, 0]}', "--estimators", "potential",
    )  # fmt: skip
    assert both.runs == 3
    assert both.config == {
        "vehicle_sensing_range": 25.0,  # --config wins over the preset
        "vehicle_field_of_view": 2 * np.pi / 3,
        "process_noise_std": [0, 0, 0],
        "driver_lane_offset_std": 0.3,
        "driver_weight_std": 0.2,
        "known_initial_states": "all",
    }
    assert both.experiments()[0].config == {**both.config, "noise_std": 0.05}
    assert _parse("--preset", "paper", "--estimators", "potential").config == {}
    with pytest.raises(BenchmarkError, match="vehicle_field_of_view"):
        BenchmarkSpec.preset("sparse", config={"vehicle_field_of_view": 7.0})


@pytest.mark.regression
@pytest.mark.slow
def test_in_the_sparse_preset_other_vehicles_are_out_of_view_for_stretches():
    exp = BenchmarkSpec.preset("sparse", noise=(0.1,), runs=1, estimators=("potential",)).experiments()[0]
    unseen = {}
    for name, config in (("dense", {"noise_std": 0.1}), ("sparse", exp.config)):
        log = agents.play_episode(config=config, seed=exp.seed)
        rel = log.relative_returns
        seen = [np.unique(rel.step[(rel.observer == 0) & (rel.target == j)]).size for j in range(1, 4)]
        unseen[name] = [log.steps + 1 - n for n in seen]
    assert unseen["dense"] == [0, 0, 0]  # the paper's setting: every vehicle at every step
    assert max(unseen["sparse"]) >= 100
    # the steps each of vehicles 1-3 is out of view: 1 (ahead) never, 2 and 3 (behind) always
    check_measured("sweep.sparse_preset.unseen_steps", unseen["sparse"], kind="equal")


def test_drivers_are_part_of_the_fingerprint_and_checked():
    default = small_spec()
    assert small_spec(drivers="open-loop").fingerprint() == default.fingerprint()
    assert small_spec(drivers="feedback").fingerprint() != default.fingerprint()
    with pytest.raises(BenchmarkError, match="drivers = 'closed' is invalid: expected one of open-loop, feedback"):
        small_spec(drivers="closed")
    assert _parse("--drivers", "feedback", "--estimators", "potential").drivers == "feedback"


def test_the_fingerprint_of_a_spec_without_drivers_is_unchanged():
    # the paper preset's spec and the fingerprint examples/paper/manifest.json was written with before the
    # drivers option existed (the folder was re-run on 2026-12-18 with the preset's newer estimators)
    noise = tuple(round(0.05 * i, 2) for i in range(1, 21))
    spec = BenchmarkSpec(noise=noise, runs=50, seed=0, estimators=("gtp-slam", "bundle-adjustment", "prediction"))
    assert spec.fingerprint() == "c0b3475927a806f1"


SHIFT = np.array([0.0, 1.5, -2.0, 0.25])  # along-road offsets per vehicle [m]


@pytest.mark.slow
def test_rows_carry_start_errors_and_drivers_reach_play_episode(tmp_path, monkeypatch, own_registry):
    calls, logs = [], []
    real = agents.play_episode

    def recording(config=None, seed=0, **kwargs):  # records what the benchmark asks for
        calls.append(kwargs)
        logs.append(real(config=config, seed=seed))  # open loop, whatever was asked
        return logs[-1]

    class ShiftedTruth:
        """The true trajectories with each vehicle moved by SHIFT along the road."""

        name = "shifted-truth"
        options: dict = {}

        def estimate(self, problem):
            log = logs[-1]
            states = log.states + np.stack([SHIFT, np.zeros(4), np.zeros(4)], axis=-1)[:, None, :]
            diag = estimators.Diagnostics(converged=True, wall_time=0.0)
            ids = getattr(problem, "landmark_ids", None)  # a problem may hold only the measured landmarks
            landmarks = log.landmarks if ids is None else log.landmarks[ids]
            return estimators.Estimate(states, log.controls, landmarks, diag)

    monkeypatch.setattr(agents, "play_episode", recording)
    estimators.register("shifted-truth", ShiftedTruth)
    run_benchmark(BenchmarkSpec(noise=(0.2,), runs=1, estimators=("shifted-truth",)), tmp_path / "o", progress=False)
    (row,) = read_table(tmp_path / "o" / "results.csv")
    assert calls == [{"drivers": "open-loop"}]  # the default drivers
    assert (row["start_dx_1"], row["start_dx_2"], row["start_dx_3"]) == pytest.approx(SHIFT[1:], abs=1e-9)
    assert row["position"] == pytest.approx(np.sqrt(np.mean(SHIFT**2)), rel=1e-9)  # every step shifted alike
    summary = read_table(tmp_path / "o" / "summary.csv")[0]
    assert summary["start_dx_2_mean"] == pytest.approx(-2.0, abs=1e-9)

    def with_drivers(config=None, seed=0, *, drivers="open-loop"):
        calls.append({"drivers": drivers})
        logs.append(real(config=config, seed=seed))
        return logs[-1]

    monkeypatch.setattr(agents, "play_episode", with_drivers)
    spec = BenchmarkSpec(noise=(0.2,), runs=1, estimators=("shifted-truth",), drivers="feedback")
    run_benchmark(spec, tmp_path / "f", progress=False)
    assert calls[-1] == {"drivers": "feedback"}
    assert json.loads((tmp_path / "f" / "spec.json").read_text())["spec"]["drivers"] == "feedback"


def test_scenario_option_sets_the_config_and_the_scenarios_drivers():
    spec = _parse("--scenario", "overtaking", "--noise", "0.1", "--runs", "2")
    assert spec.config["scenario"] == "overtaking" and spec.drivers == "feedback"  # the suite's default drivers
    assert _parse("--scenario", "merge", "--drivers", "open-loop").drivers == "open-loop"  # --drivers wins
    assert _parse().drivers == "open-loop" and "scenario" not in _parse().config  # highway: as before
    assert _parse().fingerprint() == _parse("--drivers", "open-loop").fingerprint()  # old runs still resume
    with pytest.raises(SystemExit):
        _parse("--scenario", "ring-road")
