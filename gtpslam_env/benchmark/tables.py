"""The benchmark's tables: results.csv and summary.csv (and reading them back), summary.md and
the text summary ``gtpslam benchmark`` prints."""

from __future__ import annotations

import csv
import io
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env.benchmark.experiment import ROW_COLUMNS, START_PREFIX
from gtpslam_env.benchmark.stats import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    NEES_METRICS,
    OBJECTIVES_BASELINE,
    OBJECTIVES_ORACLE,
    PAIRED_ROLES,
    SUMMARY_COLUMNS,
    bootstrap_gap_closed_ci,
    has_consistency,
    paired_comparison,
    row_value,
    start_columns_of,
)


def rows_of(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [row for rec in records for row in rec["rows"]]


def csv_text(rows: list[dict[str, Any]], columns: tuple[str, ...]) -> str:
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


def result_columns(rows: list[dict[str, Any]]) -> tuple[str, ...]:
    """The columns of results.csv: :data:`ROW_COLUMNS` with the start errors before ``error``."""
    return (*ROW_COLUMNS[:-1], *start_columns_of(rows), ROW_COLUMNS[-1])


def summary_columns(summary: list[dict[str, Any]]) -> tuple[str, ...]:
    """The columns of summary.csv: :data:`SUMMARY_COLUMNS` and the mean start error of each vehicle."""
    return (*SUMMARY_COLUMNS, *start_columns_of(summary, "_mean"))


def objectives_markdown(summary: list[dict[str, Any]], rows: list[dict[str, Any]]) -> list[str]:
    """The objective-inference section (where both :data:`OBJECTIVES_BASELINE` and
    :data:`OBJECTIVES_ORACLE` ran): per σ and inferring estimator (one reporting objectives),
    the fraction of the baseline-to-oracle gap in median vehicle RMSE it closes, its paired
    comparison with each on the same episodes (sign test), its pooled lane-offset RMSE against
    the prior's and its median weight cosine distance against the prior's.

    Each inferring estimator is measured against the baseline and the oracle run with its own
    ``model=`` option (``gtp-slam-inverse:model=plan-deviation`` against
    ``gtp-slam:model=plan-deviation`` and ``oracle-objectives:model=plan-deviation``) where both
    ran, else against the plain ones: the gap is then the objectives' alone, not the model's."""
    cell = {(r["noise_std"], r["estimator"]): r for r in summary}
    names = list(dict.fromkeys(r["estimator"] for r in summary))
    plain = {OBJECTIVES_BASELINE, OBJECTIVES_ORACLE}
    inferring = [
        n for n in names if n.split(":", 1)[0] not in plain
        and any(math.isfinite(r.get("lane_offset_rmse_pooled", float("nan"))) for r in summary if r["estimator"] == n)
    ]  # fmt: skip
    if OBJECTIVES_BASELINE not in names or OBJECTIVES_ORACLE not in names or not inferring:
        return []

    def references(name: str) -> tuple[str, str]:
        """The baseline and oracle labels ``name`` is measured against (see above)."""
        model = [o for o in name.split(":", 1)[1:] for o in o.split(",") if o.startswith("model=")]
        if model:
            pair = (f"{OBJECTIVES_BASELINE}:{model[0]}", f"{OBJECTIVES_ORACLE}:{model[0]}")
            if all(p in names for p in pair):
                return pair
        return OBJECTIVES_BASELINE, OBJECTIVES_ORACLE

    by = defaultdict(dict)
    for row in rows:
        by[(float(row["noise_std"]), str(row["estimator"]))][int(row["run"])] = row

    def positions(sig: float, name: str, runs: list[int]) -> np.ndarray:
        """``name``'s vehicle RMSE on each of ``runs`` at ``sig`` (NaN where it has no row)."""
        return np.array([row_value(by[(sig, name)].get(r), "position") for r in runs])

    def gap_interval(sig: float, mine: str, point: float) -> str:
        runs = sorted(by[(sig, mine)])
        values = [positions(sig, name, runs) for name in (*references(mine), mine)]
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
        f"objectives) and `{OBJECTIVES_ORACLE}` (told the true ones), each run with the estimator's `model=` "
        "option where it ran, closed, "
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
        for name in inferring:
            base_name, oracle_name = references(name)
            base, oracle, r = (cell.get((sig, n)) for n in (base_name, oracle_name, name))
            if base is None or oracle is None or r is None:
                continue
            gap = base["position_median"] - oracle["position_median"]
            closed = (base["position_median"] - r["position_median"]) / gap if gap > 0 else float("nan")
            closed_cell = f"{closed:+.0%}" if math.isfinite(closed) else "— (the oracle is not better)"
            closed_cell += gap_interval(sig, name, closed)
            out.append(
                f"| {sig:.2f} | {name} | {base['position_median']:.3f} / {oracle['position_median']:.3f} / "
                f"{r['position_median']:.3f} | {closed_cell} | {paired(sig, name, base_name)} | "
                f"{paired(sig, name, oracle_name)} | {r['lane_offset_rmse_pooled']:.3f} "
                f"[{r['lane_offset_prior_rmse_pooled']:.3f}] | {r['weight_cosine_median']:.4f} "
                f"[{r['weight_cosine_prior_median']:.4f}] |"
            )
    return out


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
    roles = {role: next((r[role] for r in summary if r.get(role)), "") for role in PAIRED_ROLES}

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
    shown: set[str] = set()
    for role, what in (("reference", "the reference"), ("guard", "the degeneracy guard"), ("ablation", "the ablation")):
        other = roles[role]
        if not other or other in shown:
            continue
        shown.add(other)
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
    with the sign-test p, and where the game-prior ablation ran, the same against it."""
    reference = next((r["reference"] for r in summary if r.get("reference")), "")
    ablation = next((r["ablation"] for r in summary if r.get("ablation")), "")
    vs = f"veh. better than {reference}" if reference else ""
    vs_ablation = f"  {'veh. better than ' + ablation:>34}" if ablation else ""
    rpe = f"RPE δ={_rpe_delta(summary)} [m], 95% CI"
    lines = [
        f"{'sigma':>6}  {'estimator':<28} {'vehicle RMSE [m], 95% CI':>26} {rpe:>26} {'landmark RMSE [m], 95% CI':>26} "
        f"{vs:>30}{vs_ablation} {'time [s]':>9} fail"
    ]
    for r in summary:
        lines.append(
            f"{r['noise_std']:>6.2f}  {r['estimator']:<28} {_ci_cell(r, 'position'):>26} "
            f"{_ci_cell(r, 'rpe_position'):>26} {_ci_cell(r, 'landmark'):>26} "
            f"{_paired_cell(r, 'position', 'reference'):>30}"
            + (f"  {_paired_cell(r, 'position', 'ablation'):>34}" if ablation else "")
            + f" {r['wall_time_median']:>9.3f} {int(r['failed']):>4}"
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


def _missing_table(missing: list[dict[str, Any]]) -> tuple[list[str], list[float], dict[tuple[float, str], str]]:
    names = list(dict.fromkeys(m["estimator"] for m in missing))
    sigmas = list(dict.fromkeys(m["noise_std"] for m in missing))
    cells = {(m["noise_std"], m["estimator"]): f"{m['missing']} of {m['planned']}" for m in missing}
    return names, sigmas, cells


def missing_markdown(missing: list[dict[str, Any]]) -> list[str]:
    """The partial-results notice of summary.md (no lines when nothing is missing): how many
    experiments of the spec have no row, per σ (rows) and estimator (columns). ``missing`` is
    :attr:`~gtpslam_env.benchmark.sweep.FolderContents.missing`."""
    if not any(m["missing"] for m in missing):
        return []
    names, sigmas, cells = _missing_table(missing)
    total = sum(m["missing"] for m in missing)
    planned = sum(m["planned"] for m in missing)
    out = [
        f"**Partial results**: {total} of the spec's {planned} estimator runs have not finished; every table "
        "below is over the finished runs only, and each paired comparison over the episodes both estimators "
        "finished. Runs missing per σ and estimator:",
        "",
        "| σ | " + " | ".join(names) + " |",
        "|" + "---|" * (len(names) + 1),
    ]
    out += [f"| {sig:.2f} | " + " | ".join(cells[(sig, n)] for n in names) + " |" for sig in sigmas]
    return [*out, "", ""]


def format_missing(missing: list[dict[str, Any]]) -> str:
    """The runs missing per σ and estimator as a fixed-width text table ("" when none is)."""
    if not any(m["missing"] for m in missing):
        return ""
    names, sigmas, cells = _missing_table(missing)
    width = max(12, *(len(n) for n in names))
    lines = [f"{'sigma':>6}  " + " ".join(f"{n:>{width}}" for n in names) + "   (runs missing of planned)"]
    lines += [f"{sig:>6.2f}  " + " ".join(f"{cells[(sig, n)]:>{width}}" for n in names) for sig in sigmas]
    return "\n".join(lines)
