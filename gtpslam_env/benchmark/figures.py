"""The benchmark's figures: RMSE against σ (rmse.png/svg) and, where estimators gave covariances,
ANEES against σ (consistency.png/svg), written atomically."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env.atomic import atomic_open
from gtpslam_env.benchmark.stats import NEES_METRICS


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
