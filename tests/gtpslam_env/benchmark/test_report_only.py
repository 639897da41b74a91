"""``gtpslam benchmark --report-only`` (:func:`report_benchmark`, :func:`read_folder`): the outputs of a
folder's finished experiments, nothing run; the runs missing per σ and estimator; bad folders and
contradicting flags refused with the value and what was expected."""

import json
import shutil
from dataclasses import asdict

import pytest

from gtpslam_env import cli
from gtpslam_env.benchmark import (
    BenchmarkError,
    BenchmarkSpec,
    experiment_seed,
    load_spec,
    read_folder,
    read_table,
    report_benchmark,
    run_benchmark,
    summarise,
)
from gtpslam_env.benchmark import sweep as sweep_module
from gtpslam_env.benchmark.tables import csv_text, rows_of, summary_columns

TINY = {"noise": (0.1, 0.5), "runs": 2, "estimators": ("prediction", "bundle-adjustment")}
CLI_TINY = ["--noise", "0.1", "0.5", "--runs", "2", "--estimators", "prediction", "bundle-adjustment"]


def tiny_spec(**kw):
    return BenchmarkSpec(**{**TINY, **kw})


def claimed(tmp_path, spec=None):
    """A benchmark folder with its spec.json and no experiment yet, as run_sweep starts one."""
    out = tmp_path / "bench"
    sweep_module._claim(out, spec or tiny_spec())
    return out


def _no_experiments(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("report-only ran an experiment")

    monkeypatch.setattr(sweep_module, "run_experiment", refuse)
    monkeypatch.setattr(sweep_module, "BACKENDS", {})


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "full"
    run_benchmark(tiny_spec(), out, workers=1, progress=False)
    return out


@pytest.fixture
def partial(full, tmp_path, monkeypatch):
    """A copy of the full folder without σ = 0.5 run 1 and σ = 0.1 run 0, and its report."""
    _no_experiments(monkeypatch)
    out = tmp_path / "partial"
    shutil.copytree(full, out)
    for key in ("sigma0.5000_run0001", "sigma0.1000_run0000"):
        (out / "experiments" / f"{key}.json").unlink()
    for name in ("results.csv", "summary.csv", "summary.md", "rmse.png", "manifest.json"):
        (out / name).unlink()
    return out, report_benchmark(out)


# --- a finished and a partial folder -------------------------------------------------


@pytest.mark.slow
def test_the_report_of_a_finished_folder_is_the_full_runs_tables(full, tmp_path, monkeypatch):
    _no_experiments(monkeypatch)
    out = tmp_path / "again"
    shutil.copytree(full, out)
    result = report_benchmark(out)
    for name in ("results.csv", "summary.csv", "summary.md"):
        assert (out / name).read_text() == (full / name).read_text(), name
    assert not result["contents"].partial
    assert "Partial" not in (out / "summary.md").read_text()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["missing"] == [] and manifest["timing"]["experiments_run"] == 0
    assert manifest["timing"]["report_only"] is True


@pytest.mark.slow
def test_a_partial_folder_gives_the_full_runs_tables_over_the_finished_subset(full, partial):
    out, result = partial
    keep = {(0.1, 1), (0.5, 0)}
    subset = [r for r in read_table(full / "results.csv") if (r["noise_std"], r["run"]) in keep]
    assert len(subset) == 4 and _same(read_table(out / "results.csv"), subset)
    # the summary is summarise over the finished rows of the full run: the same function, the same numbers
    full_records = [json.loads(p.read_text()) for p in sorted((full / "experiments").glob("*.json"))]
    rows = [r for r in rows_of(full_records) if (r["noise_std"], r["run"]) in keep]
    rows.sort(key=lambda r: (r["noise_std"], r["run"]))
    expected = summarise(rows)
    assert (out / "summary.csv").read_text() == csv_text(expected, summary_columns(expected))
    summary = read_table(out / "summary.csv")
    assert all(s["runs"] == 1 for s in summary)
    # the paired comparison counts only the episodes both estimators finished: one per level
    prediction = [s for s in summary if s["estimator"] == "prediction"]
    assert [s["position_vs_reference_pairs"] for s in prediction] == [1.0, 1.0]
    assert (out / "rmse.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    contents = result["contents"]
    assert contents.partial and contents.planned == 4 and len(contents.records) == 2
    assert {(m["noise_std"], m["estimator"]): m["missing"] for m in contents.missing} == {
        (0.1, "prediction"): 1,
        (0.1, "bundle-adjustment"): 1,
        (0.5, "prediction"): 1,
        (0.5, "bundle-adjustment"): 1,
    }


def _same(a, b):  # rows equal cell by cell (NaN equal to NaN)
    return [{k: str(v) for k, v in r.items()} for r in a] == [{k: str(v) for k, v in r.items()} for r in b]


@pytest.mark.slow
def test_a_partial_summary_says_so_and_names_what_is_missing(partial):
    out, _ = partial
    text = (out / "summary.md").read_text()
    lines = text.splitlines()
    assert lines[0].startswith("**Partial results**: 4 of the spec's 8 estimator runs have not finished")
    table = lines.index("| σ | prediction | bundle-adjustment |")
    assert lines[table + 2 : table + 4] == ["| 0.10 | 1 of 2 | 1 of 2 |", "| 0.50 | 1 of 2 | 1 of 2 |"]
    assert "Vehicle position RMSE [m]:" in lines
    manifest = json.loads((out / "manifest.json").read_text())
    assert len(manifest["missing"]) == 4
    assert [(e["noise_std"], e["run"]) for e in manifest["experiments"]] == [(0.1, 1), (0.5, 0)]
    assert manifest["timing"]["experiments_planned"] == 4 and manifest["timing"]["experiments_total"] == 2


@pytest.mark.slow
def test_the_cli_reports_a_partial_folder_and_runs_nothing(partial, monkeypatch, capsys):
    out, _ = partial
    (out / "summary.csv").unlink()
    before = sorted(p.name for p in (out / "experiments").iterdir())
    assert cli.main(["benchmark", "--report-only", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"report of {out}: 2 of 4 experiments finished" in printed
    assert "partial: the tables cover the finished experiments only" in printed
    assert "  0.50             1 of 2            1 of 2" in printed
    assert (out / "summary.csv").exists()
    assert sorted(p.name for p in (out / "experiments").iterdir()) == before
    # the same spec flags as the run: accepted
    assert cli.main(["benchmark", "--report-only", "--out", str(out), *CLI_TINY]) == 0


def test_a_folder_with_nothing_finished_reports_every_run_missing(tmp_path, monkeypatch):
    _no_experiments(monkeypatch)
    out = claimed(tmp_path)
    result = report_benchmark(out)
    assert len(result["contents"].records) == 0 and result["contents"].planned == 4
    assert all(m["missing"] == 2 for m in result["contents"].missing)
    assert (out / "summary.md").read_text().startswith("**Partial results**: 8 of the spec's 8")
    assert (out / "results.csv").read_text().startswith("noise_std,run,seed,estimator,status,")


# --- bad input -----------------------------------------------------------------------


def test_a_folder_without_a_spec_is_refused(tmp_path):
    with pytest.raises(BenchmarkError, match=r"does not exist: expected a benchmark folder"):
        read_folder(tmp_path / "nowhere")
    (tmp_path / "some").mkdir()
    with pytest.raises(BenchmarkError, match=r"some has no spec.json: expected a benchmark folder"):
        read_folder(tmp_path / "some")


@pytest.mark.parametrize(
    "body, match",
    [
        ("{not json", "is not valid JSON"),
        ("[1, 2]", "holds no benchmark spec: expected an object with 'fingerprint' and 'spec'"),
        (json.dumps({"fingerprint": "x", "spec": {**TINY, "colour": 1}}), r"unknown spec fields \['colour'\]"),
        (json.dumps({"fingerprint": "0123", "spec": {**asdict(tiny_spec())}}), "the file says '0123'"),
        (json.dumps({"fingerprint": "x", "spec": {**TINY, "runs": 0}}), r"runs = 0 is invalid"),
    ],
)
def test_a_malformed_spec_is_named(tmp_path, body, match):
    (tmp_path / "spec.json").write_text(body)
    with pytest.raises(BenchmarkError, match=match):
        load_spec(tmp_path)


def test_the_stored_spec_reads_back_equal(tmp_path):
    spec = tiny_spec(seed=3, config={"known_initial_states": "all"}, rpe_delta=2)
    assert load_spec(claimed(tmp_path, spec)) == spec


def test_a_truncated_experiment_file_is_named(tmp_path):
    out = claimed(tmp_path)
    (out / "experiments").mkdir()
    (out / "experiments" / "sigma0.1000_run0001.json").write_text('{"key": "sigma0.1000_run0001", "rows": [{"noi')
    with pytest.raises(BenchmarkError, match=r"sigma0.1000_run0001.json is not valid JSON .*delete it to rerun"):
        read_folder(out)


def _record(key="sigma0.1000_run0000", sigma=0.1, run=0, seed=None, estimators=TINY["estimators"]):
    seed = experiment_seed(0, sigma, run) if seed is None else seed
    rows = [{"noise_std": sigma, "run": run, "seed": seed, "estimator": e, "status": "ok"} for e in estimators]
    return json.dumps({"key": key, "rows": rows})


@pytest.mark.parametrize(
    "name, body, match",
    [
        ("unrelated.json", "{}", r"1 file\(s\) that are no experiment of its spec \(e.g. 'unrelated.json'\)"),
        ("sigma0.3000_run0000.json", _record("sigma0.3000_run0000", 0.3), "no experiment of its spec"),
        ("sigma0.1000_run0000.json", _record(seed=12345), r"expected \(0.1, 0, \d+\) \(a foreign file\?\)"),
        ("sigma0.1000_run0000.json", _record("sigma0.5000_run0001"), "holds experiment 'sigma0.5000_run0001'"),
        ("sigma0.1000_run0000.json", _record(estimators=("prediction",)), "expected one of each of"),
        ("sigma0.1000_run0000.json", '{"rows": 3}', "expected an object with a list of rows"),
    ],
)
def test_a_foreign_experiment_file_is_named(tmp_path, name, body, match):
    out = claimed(tmp_path)
    (out / "experiments").mkdir()
    (out / "experiments" / name).write_text(body)
    with pytest.raises(BenchmarkError, match=match):
        read_folder(out)


def test_a_leftover_temporary_file_is_ignored(tmp_path):
    out = claimed(tmp_path)
    (out / "experiments").mkdir()
    (out / "experiments" / ".sigma0.1000_run0000.json.tmp").write_text('{"ke')
    assert read_folder(out).records == []


def test_flags_that_contradict_the_folder_are_named(tmp_path, capsys):
    out = claimed(tmp_path)
    base = ["benchmark", "--report-only", "--out", str(out)]
    assert cli.main([*base, *CLI_TINY[:2], "0.3", *CLI_TINY[3:]]) == 2
    assert "noise: the folder has (0.1, 0.5), asked for (0.1, 0.3)" in capsys.readouterr().err
    assert cli.main([*base, *CLI_TINY[:-1]]) == 2
    err = capsys.readouterr().err
    assert "estimators: the folder has ('prediction', 'bundle-adjustment'), asked for ('prediction',)" in err
    assert cli.main([*base, *CLI_TINY, "--seed", "0", "--runs", "3"]) == 2
    assert "runs: the folder has 2, asked for 3" in capsys.readouterr().err
    for flag in (["--workers", "2"], ["--backend", "local"], ["--address", "auto"]):
        assert cli.main([*base, *flag]) == 2
        assert f"{flag[0]}: options of how to run experiments; expected none with --report-only" in (
            capsys.readouterr().err
        )
    assert cli.main(["benchmark", "--report-only"]) == 2
    assert "--report-only needs --out FOLDER" in capsys.readouterr().err
