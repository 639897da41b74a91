"""The benchmark's outputs: every table (:mod:`~gtpslam_env.benchmark.tables`), figure
(:mod:`~gtpslam_env.benchmark.figures`) and the manifest, written into the output folder."""

from __future__ import annotations

import json
import platform
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from gtpslam_env.atomic import atomic_write_text
from gtpslam_env.benchmark.figures import plot, plot_consistency
from gtpslam_env.benchmark.stats import ABLATION, GUARD, REFERENCE, has_consistency, summarise
from gtpslam_env.benchmark.tables import (
    csv_text,
    format_markdown,
    missing_markdown,
    objectives_markdown,
    result_columns,
    rows_of,
    summary_columns,
)

PACKAGES = ("gtpslam-env", "numpy", "gtsam", "highway-env", "gymnasium", "pettingzoo", "matplotlib")


def package_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def write_outputs(
    out: Path,
    spec: Any,
    records: list[dict[str, Any]],
    timing: dict[str, Any],
    *,
    reference: str = REFERENCE,
    guard: str = GUARD,
    ablation: str = ABLATION,
    missing: list[dict[str, Any]] | None = None,
    summary: list[dict[str, Any]] | None = None,
) -> dict[str, Path]:
    """Write results.csv, summary.csv, summary.md, rmse.png, rmse.svg and manifest.json into
    ``out``; the summary compares every estimator with ``reference``, ``guard`` and ``ablation`` (see
    :func:`summarise`).
    Where some estimator gave covariances, also consistency.png and consistency.svg
    (:func:`plot_consistency`).

    ``missing``: the runs of the spec that have not finished, per σ and estimator
    (:attr:`~gtpslam_env.benchmark.sweep.FolderContents.missing`, what ``--report-only`` passes); when
    any is, summary.md opens with the partial-results notice (:func:`missing_markdown`), the figure's
    title says so and the manifest lists them.

    ``summary``: :func:`summarise` of these records' rows with these ``reference``, ``guard`` and
    ``ablation``, if the caller already has it (its bootstrap intervals are the slow part); computed here
    when None."""
    rows = rows_of(records)
    if summary is None:
        summary = summarise(rows, reference=reference, guard=guard, ablation=ablation)
    paths = {
        "results": out / "results.csv",
        "summary": out / "summary.csv",
        "summary_md": out / "summary.md",
        "figure_png": out / "rmse.png",
        "figure_svg": out / "rmse.svg",
        "manifest": out / "manifest.json",
    }
    atomic_write_text(paths["results"], csv_text(rows, result_columns(rows)))
    atomic_write_text(paths["summary"], csv_text(summary, summary_columns(summary)))
    notice = missing_markdown(missing or [])
    atomic_write_text(
        paths["summary_md"],
        "\n".join(notice) + format_markdown(summary) + "\n".join(objectives_markdown(summary, rows)),
    )
    planned = sum(m["planned"] for m in missing or []) // max(len({m["estimator"] for m in missing or []}), 1)
    count = f"{len(records)} of {planned} experiments (partial)" if notice else f"{len(records)} experiments"
    if summary:
        plot(
            summary,
            [paths["figure_png"], paths["figure_svg"]],
            title=f"{count}; bands: bootstrap 95 % interval of the median",
        )
    if has_consistency(summary):
        paths["consistency_png"] = out / "consistency.png"
        paths["consistency_svg"] = out / "consistency.svg"
        plot_consistency(
            summary,
            [paths["consistency_png"], paths["consistency_svg"]],
            title=f"{count}; consistency of the estimators' covariances",
        )
    from dataclasses import asdict

    from gtpslam_env.benchmark.sweep import code_fingerprint

    manifest = {
        "spec": asdict(spec),
        "fingerprint": spec.fingerprint(),
        "experiments": [
            {
                "key": r["key"],
                "noise_std": r["rows"][0]["noise_std"],
                "run": r["rows"][0]["run"],
                "seed": r["rows"][0]["seed"],
            }
            for r in records
            if r["rows"]
        ],
        "timing": timing,
        "missing": [m for m in missing or [] if m["missing"]],
        "versions": package_versions(),
        "code": code_fingerprint(),  # of the code that wrote these outputs; each experiment file has its own
    }
    atomic_write_text(paths["manifest"], json.dumps(manifest, indent=2, allow_nan=True, default=list))
    return paths
