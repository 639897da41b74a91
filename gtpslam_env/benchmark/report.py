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
from gtpslam_env.benchmark.experiment import ROW_COLUMNS, START_PREFIX
from gtpslam_env.benchmark.stats import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    bootstrap_gap_closed_ci,
    bootstrap_median_ci,
    paired_comparison,
)

SUMMARY_METRICS = ("position", "landmark", "ego_position", "heading", "rpe_position", "rpe_heading", "wall_time")
CI_METRICS = ("position", "landmark", "ego_position", "heading", "rpe_position")  # median with a bootstrap interval
# online estimators (experiment.ONLINE_COLUMNS; NaN for batch ones): median and quartiles over the runs
ONLINE_SUMMARY_METRICS = (
    "filtered_position",
    "filtered_ego_position",
    "filtered_heading",
    "latency_median",
    "latency_p95",
)
PAIRED_METRICS = ("position", "landmark")  # paired against the reference and the guard
REFERENCE = "bundle-adjustment"  # what every estimator is compared with, episode by episode
GUARD = "prediction"  # the degeneracy guard: the drivers' game with no measurements, where present
# objective recovery (experiment.RECOVERY_COLUMNS): medians, and the lane-offset RMSE pooled over every driver
RECOVERY_SUMMARY = (
    "lane_offset_rmse_pooled",
    "lane_offset_prior_rmse_pooled",
    "weight_cosine_median",
    "weight_cosine_prior_median",
)
OBJECTIVES_BASELINE = "gtp-slam"  # told the nominal objectives
OBJECTIVES_ORACLE = "oracle-objectives"  # told the true objectives
SUMMARY_COLUMNS = (
    "noise_std",
    "estimator",
    "runs",
    "failed",
    "not_converged",
    *(f"{m}_{q}" for m in SUMMARY_METRICS for q in ("median", "q25", "q75")),
    *(f"{m}_{q}" for m in ONLINE_SUMMARY_METRICS for q in ("median", "q25", "q75")),
    "failed_updates_total",
    *(f"{m}_ci_{end}" for m in CI_METRICS for end in ("low", "high")),
    "reference",
    *(f"{m}_vs_reference_{q}" for m in PAIRED_METRICS for q in ("pairs", "better", "p")),
    "guard",
    *(f"{m}_vs_guard_{q}" for m in PAIRED_METRICS for q in ("pairs", "better", "p")),
    "scored_steps_median",
    "rpe_delta",
    *RECOVERY_SUMMARY,
)
# consistency (metrics.anees over the runs with a finite NEES; NaN without covariances): the ANEES
# (1 if consistent), its two-sided 95 % χ² bounds for that run count, and the count
NEES_METRICS = ("position", "landmark")
CONSISTENCY_COLUMNS = tuple(f"anees_{m}{q}" for m in NEES_METRICS for q in ("", "_low", "_high", "_runs"))
SUMMARY_COLUMNS = (*SUMMARY_COLUMNS, *CONSISTENCY_COLUMNS)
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


def start_columns_of(rows: list[dict[str, Any]], suffix: str = "") -> tuple[str, ...]:
    """The ``start_dx_<j><suffix>`` columns found in ``rows``, in vehicle order."""
    found = {}
    for row in rows:
        for k in row:
            j = k[len(START_PREFIX) : len(k) - len(suffix)]
            if k.startswith(START_PREFIX) and k.endswith(suffix) and j.isdigit():
                found[k] = int(j)
    return tuple(sorted(found, key=found.__getitem__))


def result_columns(rows: list[dict[str, Any]]) -> tuple[str, ...]:
    """The columns of results.csv: :data:`ROW_COLUMNS` with the start errors before ``error``."""
    return (*ROW_COLUMNS[:-1], *start_columns_of(rows), ROW_COLUMNS[-1])


def summary_columns(summary: list[dict[str, Any]]) -> tuple[str, ...]:
    """The columns of summary.csv: :data:`SUMMARY_COLUMNS` and the mean start error of each vehicle."""
    return (*SUMMARY_COLUMNS, *start_columns_of(summary, "_mean"))


def _value(row: dict[str, Any] | None, column: str) -> float:
    if row is None or row.get("status") == "failed":
        return float("nan")
    try:
        return float(row.get(column, float("nan")))
    except (TypeError, ValueError):
        return float("nan")


def summarise(rows: list[dict[str, Any]], *, reference: str = REFERENCE, guard: str = GUARD) -> list[dict[str, Any]]:
    """Per (σ, estimator), over the runs that did not fail: median and quartiles of every
    metric, the median's bootstrap 95 % interval (seeded: the same rows give the same
    interval), the paired comparison against ``reference`` and against ``guard`` on the
    same runs (fraction of runs with a lower RMSE, two-sided sign-test p-value; NaN for
    the estimator itself or where it did not run), the median scored steps, the step offset
    ``rpe_delta`` of the relative pose error columns ``rpe_*`` (NaN in rows without them) and
    the mean signed start error ``start_dx_<j>_mean`` of each non-ego vehicle ``j`` [m]."""
    groups: dict[tuple[float, str], list[dict[str, Any]]] = defaultdict(list)
    order: list[tuple[float, str]] = []
    for row in rows:
        key = (float(row["noise_std"]), str(row["estimator"]))
        if key not in groups:
            order.append(key)
        groups[key].append(row)
    starts = start_columns_of(rows)
    by_run = {key: {int(r["run"]): r for r in group} for key, group in groups.items()}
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
        for m in (*SUMMARY_METRICS, *ONLINE_SUMMARY_METRICS):
            values = np.array([_value(r, m) for r in ok], dtype=float)
            values = values[np.isfinite(values)]
            q = np.percentile(values, [50, 25, 75]) if values.size else [float("nan")] * 3
            entry.update({f"{m}_median": float(q[0]), f"{m}_q25": float(q[1]), f"{m}_q75": float(q[2])})
            if m in CI_METRICS:
                entry[f"{m}_ci_low"], entry[f"{m}_ci_high"] = bootstrap_median_ci(values)
        for role, other in (("reference", reference), ("guard", guard)):
            theirs = by_run.get((key[0], other))
            entry[role] = other if theirs is not None else ""
            for m in PAIRED_METRICS:
                cells = dict.fromkeys(("pairs", "better", "p"), float("nan"))
                if theirs is not None and other != key[1]:
                    runs = sorted(by_run[key])
                    mine = [_value(by_run[key][r], m) for r in runs]
                    paired = paired_comparison(np.array(mine), np.array([_value(theirs.get(r), m) for r in runs]))
                    cells = {"pairs": paired.pairs, "better": paired.better_fraction, "p": paired.p_value}
                entry.update({f"{m}_vs_{role}_{q}": v for q, v in cells.items()})
        updates = np.array([_value(r, "failed_updates") for r in ok], dtype=float)
        updates = updates[np.isfinite(updates)]
        entry["failed_updates_total"] = float(updates.sum()) if updates.size else float("nan")
        steps = np.array([_value(r, "scored_steps") for r in ok], dtype=float)
        entry["scored_steps_median"] = (
            float(np.median(steps[np.isfinite(steps)])) if np.isfinite(steps).any() else float("nan")
        )
        deltas = np.array([_value(r, "rpe_delta") for r in ok], dtype=float)
        entry["rpe_delta"] = float(deltas[np.isfinite(deltas)][0]) if np.isfinite(deltas).any() else float("nan")
        entry.update(_recovery_summary(ok))
        for c in starts:
            dx = np.array([_value(r, c) for r in ok], dtype=float)
            entry[f"{c}_mean"] = float(dx[np.isfinite(dx)].mean()) if np.isfinite(dx).any() else float("nan")
        entry.update(consistency_cells(ok))
        out.append(entry)
    return out


def consistency_cells(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The :data:`CONSISTENCY_COLUMNS` of one (σ, estimator) group: ``metrics.anees`` of its
    rows' ``nees_position``/``nees_landmark`` (2-dof) over the runs where they are finite."""
    from gtpslam_env.metrics import POSITION_DOF, anees

    out: dict[str, Any] = {}
    for m in NEES_METRICS:
        a = anees([_value(r, f"nees_{m}") for r in rows], POSITION_DOF)
        out.update({f"anees_{m}": a.value, f"anees_{m}_low": a.low, f"anees_{m}_high": a.high})
        out[f"anees_{m}_runs"] = a.runs
    return out


def _recovery_summary(ok: list[dict[str, Any]]) -> dict[str, float]:
    """:data:`RECOVERY_SUMMARY` over the rows ``ok`` (every episode has the same number of non-ego
    drivers, so the RMS of the per-episode RMSEs is the RMSE pooled over every driver)."""
    out = {}
    for column in ("lane_offset_rmse", "lane_offset_prior_rmse"):
        v = np.array([_value(r, column) for r in ok], dtype=float)
        v = v[np.isfinite(v)]
        out[f"{column}_pooled"] = float(np.sqrt(np.mean(v**2))) if v.size else float("nan")
    for column in ("weight_cosine", "weight_cosine_prior"):
        v = np.array([_value(r, column) for r in ok], dtype=float)
        v = v[np.isfinite(v)]
        # a distance ≥ 0: rows written before experiment.weight_cosine_distance clipped may hold -1e-17
        out[f"{column}_median"] = max(0.0, float(np.median(v))) if v.size else float("nan")
    return out


def objectives_markdown(summary: list[dict[str, Any]], rows: list[dict[str, Any]]) -> list[str]:
    """The objective-inference section (where both :data:`OBJECTIVES_BASELINE` and
    :data:`OBJECTIVES_ORACLE` ran): per σ and inferring estimator (one reporting objectives),
    the fraction of the baseline-to-oracle gap in median vehicle RMSE it closes, its paired
    comparison with each on the same episodes (sign test), its pooled lane-offset RMSE against
    the prior's and its median weight cosine distance against the prior's."""
    cell = {(r["noise_std"], r["estimator"]): r for r in summary}
    names = list(dict.fromkeys(r["estimator"] for r in summary))
    inferring = [
        n for n in names if n not in (OBJECTIVES_BASELINE, OBJECTIVES_ORACLE)
        and any(math.isfinite(r.get("lane_offset_rmse_pooled", float("nan"))) for r in summary if r["estimator"] == n)
    ]  # fmt: skip
    if OBJECTIVES_BASELINE not in names or OBJECTIVES_ORACLE not in names or not inferring:
        return []
    by = defaultdict(dict)
    for row in rows:
        by[(float(row["noise_std"]), str(row["estimator"]))][int(row["run"])] = row

    def positions(sig: float, name: str, runs: list[int]) -> np.ndarray:
        """``name``'s vehicle RMSE on each of ``runs`` at ``sig`` (NaN where it has no row)."""
        return np.array([_value(by[(sig, name)].get(r), "position") for r in runs])

    def gap_interval(sig: float, mine: str, point: float) -> str:
        runs = sorted(by[(sig, mine)])
        values = [positions(sig, name, runs) for name in (OBJECTIVES_BASELINE, OBJECTIVES_ORACLE, mine)]
        lo, hi, share = bootstrap_gap_closed_ci(*values)
        if not (math.isfinite(lo) and math.isfinite(point)):
            return f" [gap in {share:.0%} of resamples]" if math.isfinite(share) else ""
        return f" [{lo:+.0%}, {hi:+.0%}]"

    def paired(sig: float, mine: str, other: str) -> str:
        runs = sorted(by[(sig, mine)])
        p = paired_comparison(positions(sig, mine, runs), positions(sig, other, runs))
        return f"{p.wins}/{p.pairs} (p {_p(p.p_value)})"

    out = [
        "",
        f"Objective inference: the gap in median vehicle RMSE between `{OBJECTIVES_BASELINE}` (told the nominal "
        f"objectives) and `{OBJECTIVES_ORACLE}` (told the true ones) closed, "
        "(baseline − estimator)/(baseline − oracle), with its paired bootstrap 95% interval over the resamples "
        "where the oracle is better (or the share of resamples where it is, when under half are "
        "or the medians show no gap); "
        "runs with a lower vehicle RMSE than each (sign-test p); "
        "lane-offset RMSE [m] over the non-ego drivers pooled over the runs (the prior's, the nominal offsets, in "
        "brackets); median weight cosine distance (the prior's in brackets):",
        "",
        "| σ | estimator | baseline / oracle / estimator [m] | gap closed | vs baseline | vs oracle "
        "| lane offset RMSE [m] | weight cosine |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for sig in sorted({r["noise_std"] for r in summary}):
        base, oracle = cell.get((sig, OBJECTIVES_BASELINE)), cell.get((sig, OBJECTIVES_ORACLE))
        if base is None or oracle is None:
            continue
        for name in inferring:
            r = cell.get((sig, name))
            if r is None:
                continue
            gap = base["position_median"] - oracle["position_median"]
            closed = (base["position_median"] - r["position_median"]) / gap if gap > 0 else float("nan")
            closed_cell = f"{closed:+.0%}" if math.isfinite(closed) else "— (the oracle is not better)"
            closed_cell += gap_interval(sig, name, closed)
            out.append(
                f"| {sig:.2f} | {name} | {base['position_median']:.3f} / {oracle['position_median']:.3f} / "
                f"{r['position_median']:.3f} | {closed_cell} | {paired(sig, name, OBJECTIVES_BASELINE)} | "
                f"{paired(sig, name, OBJECTIVES_ORACLE)} | {r['lane_offset_rmse_pooled']:.3f} "
                f"[{r['lane_offset_prior_rmse_pooled']:.3f}] | {r['weight_cosine_median']:.4f} "
                f"[{r['weight_cosine_prior_median']:.4f}] |"
            )
    return out


def plot(summary: list[dict[str, Any]], paths: list[Path], title: str | None = None) -> None:
    """RMSE against σ: vehicles thick, landmarks thin; the median with its bootstrap 95 % interval as a band;
    an online estimator's filtered vehicle RMSE (median) dotted."""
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
            med = np.array([r[f"{metric}_median"] for r in rows], dtype=float)
            lo = np.array([r[f"{metric}_ci_low"] for r in rows], dtype=float)
            hi = np.array([r[f"{metric}_ci_high"] for r in rows], dtype=float)
            style = "-" if metric == "position" else "--"
            ax.plot(sigma, med, style, color=color, lw=width, marker="o" if sigma.size == 1 else None,
                    label=f"{name} ({label})")  # fmt: skip
            if sigma.size == 1:  # a band needs two levels: draw the interval as an error bar
                ax.errorbar(sigma, med, yerr=[med - lo, hi - med], color=color, lw=width / 2, capsize=3)
            else:
                ax.fill_between(sigma, lo, hi, color=color, alpha=0.22 if metric == "position" else 0.1, lw=0)
        filtered = np.array([r.get("filtered_position_median", float("nan")) for r in rows], dtype=float)
        if np.isfinite(filtered).any():  # an online estimator: its filtered trajectory too, dotted
            ax.plot(sigma, filtered, ":", color=color, lw=1.8, marker="o" if sigma.size == 1 else None,
                    label=f"{name} (vehicles, filtered)")  # fmt: skip
    ax.set_xlabel("measurement noise level σ")
    ax.set_ylabel("median RMSE [m]")
    values = np.array([r[f"{m}_median"] for r in summary for m in ("position", "landmark")], dtype=float)
    if np.any(np.isfinite(values) & (values > 0)):  # all runs failed: nothing to put on a log axis
        ax.set_yscale("log")
    _finish(fig, ax, paths, title)


def _finish(fig, ax, paths: list[Path], title: str | None) -> None:
    """Grid, legend right of the axes and title of a benchmark figure; write it to ``paths`` atomically."""
    import matplotlib.pyplot as plt

    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    if title:
        ax.set_title(title, fontsize=9)
    for path in paths:
        suffix = path.suffix.lstrip(".")
        with atomic_open(path, "wb") as fh:
            fig.savefig(fh, format=suffix, dpi=150)
    plt.close(fig)


def has_consistency(summary: list[dict[str, Any]]) -> bool:
    """Whether any (σ, estimator) of ``summary`` has an ANEES (some estimator gave covariances)."""
    return any(math.isfinite(float(r.get(f"anees_{m}", float("nan")))) for r in summary for m in NEES_METRICS)


def plot_consistency(summary: list[dict[str, Any]], paths: list[Path], title: str | None = None) -> None:
    """ANEES against σ per estimator (vehicle positions thick, landmarks thin), with the two-sided
    95 % χ² bounds for each level's run count as a grey band (dotted in the estimator's colour
    where its run count differs from the band's); 1 is consistent, above the band over-confident."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9.0, 4.4), constrained_layout=True)
    rows_with = [r for r in summary if math.isfinite(float(r.get("anees_position", float("nan"))))]
    estimators = [n for n in dict.fromkeys(r["estimator"] for r in summary) if any(
        math.isfinite(float(r.get(f"anees_{m}", float("nan")))) for r in summary if r["estimator"] == n
        for m in NEES_METRICS)]  # fmt: skip
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    # the band: per σ, the bounds of the largest run count among the estimators
    band: dict[float, dict[str, Any]] = {}
    for r in rows_with:
        if r["noise_std"] not in band or r["anees_position_runs"] > band[r["noise_std"]]["anees_position_runs"]:
            band[r["noise_std"]] = r
    if band:
        sig = np.array(sorted(band))
        lo = np.array([band[s]["anees_position_low"] for s in sig], dtype=float)
        hi = np.array([band[s]["anees_position_high"] for s in sig], dtype=float)
        runs = sorted({int(band[s]["anees_position_runs"]) for s in sig})
        label = f"95 % χ² bounds ({'/'.join(str(n) for n in runs)} runs)"
        if sig.size == 1:
            ax.errorbar(sig, [1.0], yerr=[[1.0 - lo[0]], [hi[0] - 1.0]], color="0.5", capsize=6, label=label)
        else:
            ax.fill_between(sig, lo, hi, color="0.6", alpha=0.3, lw=0, label=label)
    ax.axhline(1.0, color="0.4", lw=0.8)
    for idx, name in enumerate(estimators):
        rows = [r for r in summary if r["estimator"] == name]
        sigma = np.array([r["noise_std"] for r in rows])
        color = colors[idx % len(colors)]
        for metric, width, what in (("position", 2.6, "vehicles"), ("landmark", 1.0, "landmarks")):
            value = np.array([r[f"anees_{metric}"] for r in rows], dtype=float)
            style = "-" if metric == "position" else "--"
            ax.plot(sigma, value, style, color=color, lw=width, marker="o", ms=3, label=f"{name} ({what})")
        own = [r for r in rows if r["noise_std"] in band and r["anees_position_runs"] != band[r["noise_std"]][
            "anees_position_runs"]]  # fmt: skip
        if own:
            s_own = np.array([r["noise_std"] for r in own])
            for end in ("low", "high"):
                ax.plot(s_own, [r[f"anees_position_{end}"] for r in own], ":", color=color, lw=1.0)
    ax.set_xlabel("measurement noise level σ")
    ax.set_ylabel("ANEES (NEES / dof, mean over runs)")
    values = np.array([r[f"anees_{m}"] for r in summary for m in NEES_METRICS], dtype=float)
    if np.any(np.isfinite(values) & (values > 0)):
        from matplotlib.ticker import ScalarFormatter

        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(ScalarFormatter())
        positive = values[np.isfinite(values) & (values > 0)]
        if positive.max() / min(positive.min(), 0.5) < 30:  # within about a decade and a half: label minor ticks
            ax.yaxis.set_minor_formatter(ScalarFormatter())
    _finish(fig, ax, paths, title)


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
) -> dict[str, Path]:
    """Write results.csv, summary.csv, summary.md, rmse.png, rmse.svg and manifest.json into
    ``out``; the summary compares every estimator with ``reference`` and ``guard`` (see :func:`summarise`).
    Where some estimator gave covariances, also consistency.png and consistency.svg
    (:func:`plot_consistency`)."""
    rows = rows_of(records)
    summary = summarise(rows, reference=reference, guard=guard)
    paths = {
        "results": out / "results.csv",
        "summary": out / "summary.csv",
        "summary_md": out / "summary.md",
        "figure_png": out / "rmse.png",
        "figure_svg": out / "rmse.svg",
        "manifest": out / "manifest.json",
    }
    atomic_write_text(paths["results"], _csv(rows, result_columns(rows)))
    atomic_write_text(paths["summary"], _csv(summary, summary_columns(summary)))
    atomic_write_text(paths["summary_md"], format_markdown(summary) + "\n".join(objectives_markdown(summary, rows)))
    if summary:
        plot(
            summary,
            [paths["figure_png"], paths["figure_svg"]],
            title=f"{len(records)} experiments; bands: bootstrap 95 % interval of the median",
        )
    if has_consistency(summary):
        paths["consistency_png"] = out / "consistency.png"
        paths["consistency_svg"] = out / "consistency.svg"
        plot_consistency(
            summary,
            [paths["consistency_png"], paths["consistency_svg"]],
            title=f"{len(records)} experiments; consistency of the estimators' covariances",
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
        "versions": package_versions(),
        "code": code_fingerprint(),  # of the code that wrote these outputs; each experiment file has its own
    }
    atomic_write_text(paths["manifest"], json.dumps(manifest, indent=2, allow_nan=True, default=list))
    return paths


def _ci_cell(r: dict[str, Any] | None, m: str) -> str:
    if r is None or not math.isfinite(r.get(f"{m}_median", float("nan"))):
        return "—"
    return f"{r[m + '_median']:.3f} [{r[m + '_ci_low']:.3f}, {r[m + '_ci_high']:.3f}]"


def _p(p: float) -> str:
    return "—" if not math.isfinite(p) else f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def _paired_cell(r: dict[str, Any] | None, m: str, role: str) -> str:
    if r is None or not math.isfinite(r.get(f"{m}_vs_{role}_better", float("nan"))):
        return "—"
    pairs = int(r[f"{m}_vs_{role}_pairs"])
    wins = round(r[f"{m}_vs_{role}_better"] * pairs)
    return f"{wins}/{pairs} (p {_p(r[f'{m}_vs_{role}_p'])})"


def _anees_cell(r: dict[str, Any] | None) -> str:
    if r is None:
        return "—"
    parts = []
    for m in NEES_METRICS:
        v = float(r.get(f"anees_{m}", math.nan))
        if not math.isfinite(v):
            parts.append("—")
            continue
        parts.append(f"{v:.3g} [{r[f'anees_{m}_low']:.2f}, {r[f'anees_{m}_high']:.2f}] (n {int(r[f'anees_{m}_runs'])})")
    return " / ".join(parts)


def format_markdown(summary: list[dict[str, Any]]) -> str:
    """Markdown tables per σ (rows) and estimator (columns): vehicle and landmark RMSE
    [m] and, where the rows have it, the vehicle relative pose error [m] as median
    [bootstrap 95 % interval]; the runs in which each estimator beat the
    reference (bundle adjustment) and the degeneracy guard on the same episode, with
    the two-sided sign-test p-value; where estimators gave covariances, their ANEES with
    its χ² bounds; the online estimators' final and filtered RMSE and update latency
    (:func:`online_markdown`, where there are any); and the mean signed along-road start
    error of each non-ego vehicle."""
    names = list(dict.fromkeys(r["estimator"] for r in summary))
    cell = {(r["noise_std"], r["estimator"]): r for r in summary}
    sigmas = sorted({r["noise_std"] for r in summary})
    roles = {role: next((r[role] for r in summary if r.get(role)), "") for role in ("reference", "guard")}

    def table(columns: list[str], value) -> list[str]:
        lines = ["| σ | " + " | ".join(columns) + " |", "|" + "---|" * (len(columns) + 1)]
        for sig in sigmas:
            lines.append(f"| {sig:.2f} | " + " | ".join(value(cell.get((sig, n))) for n in columns) + " |")
        return lines

    out = [
        f"Medians over the runs that did not fail, with the bootstrap 95 % interval of the median "
        f"({BOOTSTRAP_RESAMPLES} resamples, seed {BOOTSTRAP_SEED}) in brackets.",
        "",
        "Vehicle position RMSE [m]:",
        "",
        *table(names, lambda r: _ci_cell(r, "position")),
        "",
        "Landmark RMSE [m]:",
        "",
        *table(names, lambda r: _ci_cell(r, "landmark")),
    ]
    if any(math.isfinite(r.get("rpe_position_median", float("nan"))) for r in summary):
        out += [
            "",
            f"Vehicle relative pose error [m] over δ = {_rpe_delta(summary)} step(s) (metrics.rpe: the error of each "
            "vehicle's motion between two steps, seen from its pose at the first; blind to a constant offset):",
            "",
            *table(names, lambda r: _ci_cell(r, "rpe_position")),
        ]
    for role, what in (("reference", "the reference"), ("guard", "the degeneracy guard")):
        other = roles[role]
        if not other or (role == "guard" and other == roles["reference"]):
            continue
        others = [n for n in names if n != other]
        if not others:
            continue
        out += [
            "",
            f"Paired against {what} `{other}` on the same episodes: runs with a lower vehicle RMSE / "
            "lower landmark RMSE, each with its two-sided sign-test p-value (ties left out):",
            "",
            *table(
                others,
                lambda r, role=role: f"{_paired_cell(r, 'position', role)} / {_paired_cell(r, 'landmark', role)}",
            ),
        ]
    if has_consistency(summary):
        with_nees = [n for n in names if any(math.isfinite(float(r.get("anees_position", math.nan)))
                                             or math.isfinite(float(r.get("anees_landmark", math.nan)))
                                             for r in summary if r["estimator"] == n)]  # fmt: skip
        out += [
            "",
            "Consistency: ANEES of vehicle positions / landmarks (mean NEES over the runs divided by the "
            "2 dof; 1 if the covariances are right) with the two-sided 95 % χ² bounds for the runs counted "
            "(n); above the bounds the estimator is over-confident:",
            "",
            *table(with_nees, _anees_cell),
        ]
    out += online_markdown(summary)
    starts = start_columns_of(summary, "_mean")
    if starts:
        vehicles = " / ".join(c[len(START_PREFIX) : -len("_mean")] for c in starts)
        out += [
            "",
            f"Mean signed along-road start error [m] of vehicles {vehicles} (estimate − truth of x at step 0):",
            "",
            *table(names, lambda r: "—" if r is None else " / ".join(f"{r[c]:+.2f}" for c in starts)),
        ]
    return "\n".join(out) + "\n"


def _rpe_delta(summary: list[dict[str, Any]]) -> str:
    """The summary's ``rpe_delta`` (one value per benchmark) as text, ``"?"`` if no row has it."""
    delta = next((r["rpe_delta"] for r in summary if math.isfinite(r.get("rpe_delta", float("nan")))), None)
    return "?" if delta is None else str(int(delta))


def _online(summary: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The summary entries of online estimators (those with a filtered RMSE)."""
    return [r for r in summary if math.isfinite(r.get("filtered_position_median", float("nan")))]


def online_markdown(summary: list[dict[str, Any]]) -> list[str]:
    """The online estimators' table (no lines if there are none): per σ and estimator, the
    median final and filtered vehicle RMSE, ego RMSE and heading RMSE, the filtered/final
    ratio of the medians, the update latency (median over runs of each run's median and
    95th percentile) and the updates that did not converge."""
    rows = _online(summary)
    if not rows:
        return []
    out = [
        "",
        "Online estimators, medians over the runs: final (after the last step) and filtered (each step's "
        "estimate right after its update) RMSE; update latency per step [ms], the median over runs of each "
        "run's median and 95th percentile; updates that did not converge (all runs):",
        "",
        "| σ | estimator | vehicle final [m] | vehicle filtered [m] | filtered / final | ego final [m] "
        "| ego filtered [m] | heading final [rad] | heading filtered [rad] | latency median [ms] "
        "| latency p95 [ms] | failed updates |",
        "|" + "---|" * 12,
    ]
    for r in rows:
        final, filtered = r["position_median"], r["filtered_position_median"]
        ratio = filtered / final if final > 0 else float("nan")
        out.append(
            f"| {r['noise_std']:.2f} | {r['estimator']} | {final:.3f} | {filtered:.3f} | {ratio:.2f} "
            f"| {r['ego_position_median']:.3f} | {r['filtered_ego_position_median']:.3f} "
            f"| {r['heading_median']:.4f} | {r['filtered_heading_median']:.4f} "
            f"| {1e3 * r['latency_median_median']:.2f} | {1e3 * r['latency_p95_median']:.2f} "
            f"| {int(r['failed_updates_total'])} |"
        )
    return out


def format_summary(summary: list[dict[str, Any]]) -> str:
    """The summary as a fixed-width text table: median [bootstrap 95 % interval] of the vehicle
    RMSE, the vehicle relative pose error over the benchmark's δ (``metrics.rpe``) and the
    landmark RMSE, and the runs in which the estimator's vehicle RMSE beat the reference's,
    with the sign-test p."""
    reference = next((r["reference"] for r in summary if r.get("reference")), "")
    vs = f"veh. better than {reference}" if reference else ""
    rpe = f"RPE δ={_rpe_delta(summary)} [m], 95% CI"
    lines = [
        f"{'sigma':>6}  {'estimator':<28} {'vehicle RMSE [m], 95% CI':>26} {rpe:>26} {'landmark RMSE [m], 95% CI':>26} "
        f"{vs:>30} {'time [s]':>9} fail"
    ]
    for r in summary:
        lines.append(
            f"{r['noise_std']:>6.2f}  {r['estimator']:<28} {_ci_cell(r, 'position'):>26} "
            f"{_ci_cell(r, 'rpe_position'):>26} {_ci_cell(r, 'landmark'):>26} "
            f"{_paired_cell(r, 'position', 'reference'):>30} {r['wall_time_median']:>9.3f} {int(r['failed']):>4}"
        )
    if has_consistency(summary):
        lines += ["", f"{'sigma':>6}  {'estimator':<28} ANEES vehicles / landmarks [95% chi2 bounds] (runs)"]
        for r in summary:
            if any(math.isfinite(float(r.get(f"anees_{m}", math.nan))) for m in NEES_METRICS):
                lines.append(f"{r['noise_std']:>6.2f}  {r['estimator']:<28} {_anees_cell(r)}")
    online = _online(summary)
    if online:
        lines.append(
            f"{'sigma':>6}  {'online estimator':<28} {'veh. final [m]':>15} {'veh. filtered [m]':>18} "
            f"{'latency median [ms]':>20} {'p95 [ms]':>9}"
        )
        for r in online:
            lines.append(
                f"{r['noise_std']:>6.2f}  {r['estimator']:<28} {r['position_median']:>15.3f} "
                f"{r['filtered_position_median']:>18.3f} {1e3 * r['latency_median_median']:>20.2f} "
                f"{1e3 * r['latency_p95_median']:>9.2f}"
            )
    return "\n".join(lines)
