"""The Monte Carlo benchmark (``gtpslam benchmark``): the paper's comparison across noise levels."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gtpslam_env.benchmark.experiment import DRIVERS, Experiment, experiment_seed, run_experiment
from gtpslam_env.benchmark.report import GUARD, REFERENCE, format_summary, read_table, summarise, write_outputs
from gtpslam_env.benchmark.stats import bootstrap_median_ci, paired_comparison, sign_test
from gtpslam_env.benchmark.sweep import (
    BACKENDS,
    COVARIANCE_ESTIMATORS,
    DEFAULT_ESTIMATORS,
    MATCHED,
    PRESETS,
    SPARSE_SENSING,
    BenchmarkError,
    BenchmarkSpec,
    SweepResult,
    code_fingerprint,
    run_sweep,
)


def run_benchmark(
    spec: BenchmarkSpec,
    out: str | Path,
    *,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run or resume ``spec`` into ``out`` and write every output; returns paths and timing."""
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
    }
    paths = write_outputs(Path(out), spec, result.records, timing)
    return {"paths": paths, "timing": timing, "result": result}


__all__ = [
    "BACKENDS",
    "COVARIANCE_ESTIMATORS",
    "DEFAULT_ESTIMATORS",
    "DRIVERS",
    "GUARD",
    "MATCHED",
    "PRESETS",
    "REFERENCE",
    "SPARSE_SENSING",
    "BenchmarkError",
    "BenchmarkSpec",
    "Experiment",
    "SweepResult",
    "bootstrap_median_ci",
    "code_fingerprint",
    "experiment_seed",
    "format_summary",
    "paired_comparison",
    "read_table",
    "run_benchmark",
    "run_experiment",
    "run_sweep",
    "sign_test",
    "summarise",
    "write_outputs",
]
