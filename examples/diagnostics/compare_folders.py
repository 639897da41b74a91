"""Compare one estimator of a benchmark folder with another's, paired on the same episodes.

Two ``gtpslam benchmark`` folders made with the same preset and base seed hold the same episode at
each (σ, run): the ``seed`` column says so, and this script refuses a pair of rows whose seeds
differ. It prints, per σ, the medians of the vehicle and landmark RMSE of both estimators, in how
many episodes the first is better (with the two-sided sign test), the median of the per-episode
differences (first − second, with its 95 % bootstrap interval: the paired effect, which a difference
of the two medians is not), and whether the first is at least as good, by its median and by the
paired median difference. Runs that did not converge count, as in the benchmark's medians; failed runs do
not. It lets an estimator be run on its own against a committed folder instead of
re-running the folder's estimators, e.g. the plan-deviation model on the paper preset (issue 22):

    gtpslam benchmark --preset paper --estimators gtp-slam:model=plan-deviation --out runs/paper-pd
    python examples/diagnostics/compare_folders.py runs/paper-pd gtp-slam:model=plan-deviation \\
        examples/paper gtp-slam

A folder still running is read from its finished experiments after ``gtpslam benchmark --out FOLDER
--report-only`` has written its ``results.csv``.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np

from gtpslam_env.benchmark.stats import paired_median_difference, sign_test

COLUMNS = ("position", "landmark")


def read_rows(folder: Path, estimator: str) -> dict[tuple[float, int], dict[str, str]]:
    """``(σ, run) → row`` of ``estimator`` in ``folder/results.csv``."""
    path = folder / "results.csv"
    if not path.is_file():
        raise SystemExit(f"{path}: no results.csv (run `gtpslam benchmark --out {folder} --report-only` first)")
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["estimator"] == estimator]
    if not rows:
        raise SystemExit(f"{path}: no rows of estimator {estimator!r}")
    return {(round(float(r["noise_std"]), 6), int(r["run"])): r for r in rows}


def value(row: dict[str, str], column: str) -> float:
    """The row's ``column`` as a float; NaN for a failed run or an empty cell (a run that did not
    converge counts, as in the benchmark's own medians)."""
    if row.get("status") == "failed" or row.get(column, "") == "":
        return math.nan
    return float(row[column])


def compare(first: dict, second: dict) -> list[dict[str, object]]:
    """Per σ, over the (σ, run) both folders hold: medians, paired wins and the sign test."""
    common = sorted(set(first) & set(second))
    for key in common:
        if first[key]["seed"] != second[key]["seed"]:
            raise SystemExit(f"σ {key[0]} run {key[1]}: seed {first[key]['seed']} against {second[key]['seed']}")
    table = []
    for sigma in sorted({k[0] for k in common}):
        keys = [k for k in common if k[0] == sigma]
        line: dict[str, object] = {"sigma": sigma, "runs": len(keys)}
        for column in COLUMNS:
            a = np.array([value(first[k], column) for k in keys])
            b = np.array([value(second[k], column) for k in keys])
            both = np.isfinite(a) & np.isfinite(b)
            wins, losses = int(np.sum(a[both] < b[both])), int(np.sum(a[both] > b[both]))
            diff = paired_median_difference(a, b)
            line[column] = (float(np.nanmedian(a)), float(np.nanmedian(b)), wins, losses, sign_test(wins, losses), diff)
        line["converged"] = sum(first[k].get("converged", "True") == "True" for k in keys)
        table.append(line)
    return table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("first", type=Path, help="the first benchmark folder")
    parser.add_argument("first_estimator", help="its estimator, as the results name it")
    parser.add_argument("second", type=Path, help="the folder to compare with")
    parser.add_argument("second_estimator", help="its estimator")
    args = parser.parse_args()
    table = compare(read_rows(args.first, args.first_estimator), read_rows(args.second, args.second_estimator))
    a, b = args.first_estimator, args.second_estimator
    print(
        f"Medians [m], {a} / {b}; paired: episodes where {a} is lower (two-sided sign test p); paired"
        " difference: the median of the episodes' differences [mm] with its 95 % bootstrap interval.\n"
    )
    print(
        "| σ | runs | vehicles | landmarks | paired, vehicles | paired, landmarks | paired difference, vehicles"
        f" | paired difference, landmarks | at least as good by medians / paired (veh; lm) | {a} converged |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for line in table:
        cells = []
        for column in COLUMNS:
            ma, mb, *_ = line[column]
            cells.append(f"{ma:.3f} / {mb:.3f}")
        for column in COLUMNS:
            _, _, wins, losses, p, _ = line[column]
            cells.append(f"{wins}/{wins + losses} (p {p:.2g})")
        for column in COLUMNS:
            med, lo, hi = line[column][5]
            cells.append(f"{1e3 * med:+.1f} [{1e3 * lo:+.1f}, {1e3 * hi:+.1f}]")
        good = "; ".join(
            ("yes" if line[c][0] <= line[c][1] else "**no**") + " / " + ("yes" if line[c][5][0] <= 0 else "**no**")
            for c in COLUMNS
        )
        print(
            f"| {line['sigma']:g} | {line['runs']} | "
            + " | ".join(cells)
            + f" | {good} | {line['converged']}/{line['runs']} |"
        )


if __name__ == "__main__":
    main()
