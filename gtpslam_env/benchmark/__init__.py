"""The Monte Carlo benchmark (``gtpslam benchmark``): the paper's comparison across noise levels.

- :mod:`~gtpslam_env.benchmark.presets`: the presets and the settings they are built from;
- :mod:`~gtpslam_env.benchmark.experiment`: one experiment (an episode, every estimator on it);
- :mod:`~gtpslam_env.benchmark.sweep`: the sweep (plan, backends, resume);
- :mod:`~gtpslam_env.benchmark.stats`: the statistics and the summary of the rows;
- :mod:`~gtpslam_env.benchmark.tables`, :mod:`~gtpslam_env.benchmark.figures`: the outputs,
  written by :mod:`~gtpslam_env.benchmark.report`.

The names below load their module on first use, so reading the presets loads nothing else.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

_LAZY = {
    "DRIVERS": "presets",
    "DRIVER_VARIATION": "presets",
    "COVARIANCE_ESTIMATORS": "presets",
    "DEFAULT_ESTIMATORS": "presets",
    "MATCHED": "presets",
    "PAPER_NOISE": "presets",
    "PRESETS": "presets",
    "SPARSE_SENSING": "presets",
    "Experiment": "experiment",
    "experiment_seed": "experiment",
    "run_experiment": "experiment",
    "GUARD": "stats",
    "ABLATION": "stats",
    "REFERENCE": "stats",
    "bootstrap_ci": "stats",
    "bootstrap_mean_ci": "stats",
    "bootstrap_median_ci": "stats",
    "paired_comparison": "stats",
    "sign_test": "stats",
    "summarise": "stats",
    "format_summary": "tables",
    "read_table": "tables",
    "write_outputs": "report",
    "sweep_timing": "timing",
    "format_timing": "timing",
    "BACKENDS": "sweep",
    "BenchmarkError": "sweep",
    "BenchmarkSpec": "sweep",
    "SweepResult": "sweep",
    "FolderContents": "sweep",
    "load_spec": "sweep",
    "read_folder": "sweep",
    "code_fingerprint": "sweep",
    "run_sweep": "sweep",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"gtpslam_env.benchmark.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'gtpslam_env.benchmark' has no attribute {name!r}")


def run_benchmark(
    spec: Any,
    out: str | Path,
    *,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run or resume ``spec`` (a :class:`~gtpslam_env.benchmark.sweep.BenchmarkSpec`) into ``out``
    and write every output; returns paths, timing (``timing["sweep"]``: where the experiments'
    time went, :func:`~gtpslam_env.benchmark.timing.sweep_timing`; ``timing["outputs_s"]``: the
    time the summary, tables and figures took, measured after the manifest is written so not in
    it), the :class:`~gtpslam_env.benchmark.sweep.SweepResult` and the ``summary``
    (:func:`~gtpslam_env.benchmark.stats.summarise` of every finished experiment's rows)."""
    import time

    from gtpslam_env.benchmark.report import write_outputs
    from gtpslam_env.benchmark.stats import summarise
    from gtpslam_env.benchmark.sweep import run_sweep
    from gtpslam_env.benchmark.tables import rows_of

    result = run_sweep(spec, out, workers=workers, backend=backend, address=address, progress=progress)
    timing = {
        "experiments_total": len(result.records),
        "experiments_run": result.done,
        "experiments_resumed": result.skipped,
        "experiments_from_other_code": result.other_code,
        "elapsed_s": result.elapsed,
        "experiments_per_s": result.experiments_per_second,
        "workers": workers,
        "backend": backend,
        "sweep": result.timing,
    }
    start = time.perf_counter()
    summary = summarise(rows_of(result.records))
    paths = write_outputs(Path(out), spec, result.records, timing, summary=summary)
    timing = {**timing, "outputs_s": time.perf_counter() - start}
    return {"paths": paths, "timing": timing, "result": result, "summary": summary}


def report_benchmark(out: str | Path, spec: Any = None) -> dict[str, Any]:
    """Write every output of the benchmark folder ``out`` from the experiments that have finished,
    running none: the tables and figures a full run writes, over the finished experiments only
    (:func:`~gtpslam_env.benchmark.sweep.read_folder`; ``spec``, when given, must be the folder's).
    Where the spec's experiments are not all done, summary.md opens with the runs missing per σ and
    estimator. Returns paths, timing and the :class:`~gtpslam_env.benchmark.sweep.FolderContents`."""
    from gtpslam_env.benchmark.report import write_outputs
    from gtpslam_env.benchmark.sweep import read_folder

    contents = read_folder(out, spec)
    timing = {
        "experiments_total": len(contents.records),
        "experiments_planned": contents.planned,
        "experiments_run": 0,
        "experiments_resumed": len(contents.records),
        "experiments_from_other_code": contents.other_code,
        "report_only": True,
    }
    paths = write_outputs(Path(out), contents.spec, contents.records, timing, missing=contents.missing)
    return {"paths": paths, "timing": timing, "contents": contents}


__all__ = [*_LAZY, "run_benchmark", "report_benchmark"]
