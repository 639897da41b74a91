"""The benchmark's outputs: the tidy table, the summary table, the figure and the manifest."""

from __future__ import annotations

import csv
import io
import json
import math
import platform
import sys
from collections import defaultdict
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env.atomic import atomic_open, atomic_write_text
from gtpslam_env.benchmark.experiment import ROW_COLUMNS

SUMMARY_METRICS = ("position", "landmark", "ego_position", "heading", "wall_time")
SUMMARY_COLUMNS = (
    "noise_std",
    "estimator",
    "runs",
    "failed",
    "not_converged",
    *(f"{m}_{q}" for m in SUMMARY_METRICS for q in ("median", "q25", "q75")),
)
PACKAGES = ("gtpslam-env", "numpy", "gtsam", "highway-env", "gymnasium", "pettingzoo", "matplotlib")


def rows_of(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [row for rec in records for row in rec["rows"]]


def _csv(rows: list[dict[str, Any]], columns: tuple[str, ...]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: _fmt(row.get(k)) for k in columns})
    return buf.getvalue()


def _fmt(value: Any) -> Any:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return value


def read_table(path: str | Path) -> list[dict[str, Any]]:
    """Read a results or summary CSV back, numbers as floats."""
    out = []
    with open(path, newline="", encoding="utf-8") as fh:
        for row in csv.DictReader(fh):
            parsed = {}
            for k, v in row.items():
                try:
                    parsed[k] = float(v)
                except (TypeError, ValueError):
                    parsed[k] = {"True": True, "False": False}.get(v, v)
            out.append(parsed)
    return out


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Median and quartiles per (σ, estimator) over the runs that did not fail."""
    groups: dict[tuple[float, str], list[dict[str, Any]]] = defaultdict(list)
    order: list[tuple[float, str]] = []
    for row in rows:
        key = (float(row["noise_std"]), str(row["estimator"]))
        if key not in groups:
            order.append(key)
        groups[key].append(row)
    out = []
    for key in sorted(order, key=lambda k: (k[0], order.index(k))):
        group = groups[key]
        ok = [r for r in group if r["status"] != "failed"]
        entry: dict[str, Any] = {
            "noise_std": key[0],
            "estimator": key[1],
            "runs": len(group),
            "failed": len(group) - len(ok),
            "not_converged": sum(r["status"] == "not-converged" for r in group),
        }
        for m in SUMMARY_METRICS:
            values = np.array([float(r[m]) for r in ok], dtype=float)
            values = values[np.isfinite(values)]
            q = np.percentile(values, [50, 25, 75]) if values.size else [float("nan")] * 3
            entry.update({f"{m}_median": float(q[0]), f"{m}_q25": float(q[1]), f"{m}_q75": float(q[2])})
        out.append(entry)
    return out


def plot(summary: list[dict[str, Any]], paths: list[Path], title: str | None = None) -> None:
    """RMSE against σ: vehicles thick, landmarks thin, median with an interquartile band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9.0, 4.4), constrained_layout=True)
    estimators = list(dict.fromkeys(r["estimator"] for r in summary))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for idx, name in enumerate(estimators):
        rows = [r for r in summary if r["estimator"] == name]
        sigma = np.array([r["noise_std"] for r in rows])
        color = colors[idx % len(colors)]
        for metric, width, label in (("position", 2.6, "vehicles"), ("landmark", 1.0, "landmarks")):
            med = np.array([r[f"{metric}_median"] for r in rows])
            lo = np.array([r[f"{metric}_q25"] for r in rows])
            hi = np.array([r[f"{metric}_q75"] for r in rows])
            style = "-" if metric == "position" else "--"
            ax.plot(sigma, med, style, color=color, lw=width, label=f"{name} ({label})")
            ax.fill_between(sigma, lo, hi, color=color, alpha=0.18 if metric == "position" else 0.08, lw=0)
    ax.set_xlabel("measurement noise level σ")
    ax.set_ylabel("RMSE [m]")
    values = np.array([r[f"{m}_median"] for r in summary for m in ("position", "landmark")], dtype=float)
    if np.any(np.isfinite(values) & (values > 0)):  # all runs failed: nothing to put on a log axis
        ax.set_yscale("log")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    if title:
        ax.set_title(title, fontsize=9)
    for path in paths:
        suffix = path.suffix.lstrip(".")
        with atomic_open(path, "wb") as fh:
            fig.savefig(fh, format=suffix, dpi=150)
    plt.close(fig)


def package_versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def write_outputs(out: Path, spec: Any, records: list[dict[str, Any]], timing: dict[str, Any]) -> dict[str, Path]:
    """Write results.csv, summary.csv, rmse.png, rmse.svg and manifest.json into ``out``."""
    rows = rows_of(records)
    summary = summarise(rows)
    paths = {
        "results": out / "results.csv",
        "summary": out / "summary.csv",
        "summary_md": out / "summary.md",
        "figure_png": out / "rmse.png",
        "figure_svg": out / "rmse.svg",
        "manifest": out / "manifest.json",
    }
    atomic_write_text(paths["results"], _csv(rows, ROW_COLUMNS))
    atomic_write_text(paths["summary"], _csv(summary, SUMMARY_COLUMNS))
    atomic_write_text(paths["summary_md"], format_markdown(summary))
    if summary:
        plot(summary, [paths["figure_png"], paths["figure_svg"]], title=f"{len(records)} experiments")
    from dataclasses import asdict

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
        "versions": package_versions(),
    }
    atomic_write_text(paths["manifest"], json.dumps(manifest, indent=2, allow_nan=True, default=list))
    return paths


def format_markdown(summary: list[dict[str, Any]], reference: str = "bundle-adjustment") -> str:
    """A Markdown table: one row per σ, median vehicle / landmark RMSE [m] per estimator,
    and whether the first estimator's vehicle and landmark medians beat ``reference``'s."""
    names = list(dict.fromkeys(r["estimator"] for r in summary))
    cell = {(r["noise_std"], r["estimator"]): r for r in summary}
    sigmas = sorted({r["noise_std"] for r in summary})
    first = names[0] if names else ""
    compare = reference in names and first != reference
    head = (
        "| σ | " + " | ".join(f"{n} (veh / lm)" for n in names) + (f" | {first} < {reference}? |" if compare else " |")
    )
    lines = [head, "|" + "---|" * (len(names) + 1 + compare)]
    for sig in sigmas:
        row = [f"{sig:.2f}"]
        for n in names:
            r = cell.get((sig, n))
            row.append("—" if r is None else f"{r['position_median']:.3f} / {r['landmark_median']:.3f}")
        if compare:
            a, b = cell.get((sig, first)), cell.get((sig, reference))
            if a is None or b is None:
                row.append("—")
            else:
                veh = a["position_median"] < b["position_median"]
                lm = a["landmark_median"] < b["landmark_median"]
                row.append(
                    {(True, True): "yes", (False, False): "no"}.get((veh, lm), "vehicles" if veh else "landmarks")
                )
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def format_summary(summary: list[dict[str, Any]]) -> str:
    """The summary as a fixed-width text table (medians [IQR])."""
    lines = [f"{'sigma':>6}  {'estimator':<28} {'vehicle RMSE [m]':>24} {'landmark RMSE [m]':>24} {'time [s]':>9} fail"]

    def cell(r: dict[str, Any], m: str) -> str:
        return f"{r[m + '_median']:.3f} [{r[m + '_q25']:.3f}, {r[m + '_q75']:.3f}]"

    for r in summary:
        lines.append(
            f"{r['noise_std']:>6.2f}  {r['estimator']:<28} {cell(r, 'position'):>24} {cell(r, 'landmark'):>24} "
            f"{r['wall_time_median']:>9.3f} {int(r['failed']):>4}"
        )
    return "\n".join(lines)
