"""The summary from hand-made rows: medians with intervals, paired comparisons against the
reference and the guard, start errors and scored steps; and the tables that show them."""

import math

import numpy as np
import pytest

from gtpslam_env.benchmark import summarise
from gtpslam_env.benchmark.stats import bootstrap_median_ci, sign_test
from gtpslam_env.benchmark.tables import format_markdown, format_summary, result_columns, summary_columns


def _row(sigma, run, estimator, position, landmark=None, status="ok", **extra):
    return {
        "noise_std": sigma,
        "run": run,
        "seed": 100 + run,
        "estimator": estimator,
        "status": status,
        "position": position,
        "landmark": position / 2 if landmark is None else landmark,
        "ego_position": position / 3,
        "heading": 0.01,
        "wall_time": 0.1,
        **extra,
    }


# 6 runs at σ = 0.1: "good" beats "ba" in runs 0-4 and loses run 5; "guard" is always worst;
# "good" failed nothing, "ba" failed run 2 (so that pair is dropped)
GOOD = [0.10, 0.20, 0.30, 0.40, 0.50, 0.90]
BA = [0.20, 0.30, 0.35, 0.60, 0.70, 0.80]
GUARD = [5.0, 6.0, 7.0, 8.0, 9.0, 10.0]
DX = {"start_dx_1": [1.0, -1.0, 2.0, 0.0, 1.0, 3.0], "start_dx_3": [-0.5] * 6}


def rows():
    out = []
    for run in range(6):
        dx = {k: v[run] for k, v in DX.items()}
        out.append(_row(0.1, run, "good", GOOD[run], scored_steps=600 + run, **dx))
        status = "failed" if run == 2 else "ok"
        out.append(_row(0.1, run, "ba", BA[run] if run != 2 else math.nan, status=status, **dx))
        out.append(_row(0.1, run, "guard", GUARD[run], **dx))
    return out


@pytest.fixture
def summary():
    return {r["estimator"]: r for r in summarise(rows(), reference="ba", guard="guard")}


def test_median_interval_and_counts(summary):
    good = summary["good"]
    assert good["runs"] == 6 and good["failed"] == 0
    assert good["position_median"] == pytest.approx(np.median(GOOD))
    assert (good["position_ci_low"], good["position_ci_high"]) == bootstrap_median_ci(np.array(GOOD))
    assert good["position_ci_low"] <= good["position_median"] <= good["position_ci_high"]
    assert summary["ba"]["failed"] == 1 and summary["ba"]["position_median"] == pytest.approx(0.6)


def test_paired_against_reference_and_guard(summary):
    good = summary["good"]
    # run 2 is unpaired (ba failed): wins in runs 0, 1, 3, 4, a loss in run 5
    assert good["reference"] == "ba" and good["position_vs_reference_pairs"] == 5
    assert good["position_vs_reference_better"] == pytest.approx(4 / 5)
    assert good["position_vs_reference_p"] == pytest.approx(sign_test(4, 1)) and sign_test(4, 1) == 0.375
    # landmarks are position / 2 for both: the same verdicts
    assert good["landmark_vs_reference_better"] == pytest.approx(4 / 5)
    # against the guard: all 6 won, p = 2 · 0.5^6
    assert good["guard"] == "guard" and good["position_vs_guard_better"] == 1.0
    assert good["position_vs_guard_p"] == pytest.approx(2 * 0.5**6)
    assert summary["guard"]["position_vs_reference_better"] == 0.0  # 0 of 5
    for role in ("reference", "guard"):  # nobody is compared with itself
        own = summary["ba" if role == "reference" else "guard"]
        assert math.isnan(own[f"position_vs_{role}_better"]) and math.isnan(own[f"position_vs_{role}_p"])


def test_start_errors_and_scored_steps(summary):
    good = summary["good"]
    assert good["start_dx_1_mean"] == pytest.approx(1.0)  # (1 - 1 + 2 + 0 + 1 + 3) / 6
    assert good["start_dx_3_mean"] == pytest.approx(-0.5)
    assert summary["ba"]["start_dx_1_mean"] == pytest.approx(4.0 / 5)  # the failed run is left out
    assert good["scored_steps_median"] == pytest.approx(602.5)
    assert math.isnan(summary["ba"]["scored_steps_median"])  # rows without the column (metrics before H-log)
    assert summary_columns(list(summary.values()))[-2:] == ("start_dx_1_mean", "start_dx_3_mean")
    cols = result_columns(rows())
    assert cols[-3:] == ("start_dx_1", "start_dx_3", "error")


def test_missing_reference_and_guard_leave_the_comparison_empty():
    only = summarise([r for r in rows() if r["estimator"] == "good"], reference="ba", guard="guard")
    assert only[0]["reference"] == "" and math.isnan(only[0]["position_vs_reference_better"])
    text = format_markdown(only)
    assert "Paired" not in text and "0.350 [" in text


def test_old_rows_without_the_new_columns_summarise():
    old = [{k: v for k, v in r.items() if not k.startswith("start_dx") and k != "scored_steps"} for r in rows()]
    summary = summarise(old, reference="ba", guard="guard")
    assert all(not any(k.startswith("start_dx") for k in s) for s in summary)
    assert "start error" not in format_markdown(summary)


def test_tables_show_intervals_paired_counts_and_start_errors(summary):
    listed = list(summary.values())
    md = format_markdown(listed).splitlines()
    good = summary["good"]
    ci = f"{good['position_median']:.3f} [{good['position_ci_low']:.3f}, {good['position_ci_high']:.3f}]"
    vehicle_table = md[md.index("Vehicle position RMSE [m]:") + 2 :]
    assert vehicle_table[0] == "| σ | good | ba | guard |" and ci in vehicle_table[2]
    reference = next(i for i, line in enumerate(md) if line.startswith("Paired against the reference `ba`"))
    assert md[reference + 2] == "| σ | good | guard |"
    assert md[reference + 4].startswith("| 0.10 | 4/5 (p 0.38) / 4/5 (p 0.38) | 0/5 (p 0.062)")
    guard = next(i for i, line in enumerate(md) if line.startswith("Paired against the degeneracy guard `guard`"))
    assert md[guard + 4].startswith("| 0.10 | 6/6 (p 0.031)")
    start = next(
        i for i, line in enumerate(md) if line.startswith("Mean signed along-road start error [m] of vehicles 1 / 3")
    )
    assert md[start + 4] == "| 0.10 | +1.00 / -0.50 | +0.80 / -0.50 | +1.00 / -0.50 |"
    printed = format_summary(listed)
    assert ci in printed and "4/5 (p 0.38)" in printed and "better than ba" in printed.splitlines()[0]


def test_paired_against_the_game_prior_ablation():
    """Every estimator is also paired with the ablation (by default `motion-priors`), and the
    tables say how often the game priors beat it."""
    summary = {r["estimator"]: r for r in summarise(rows(), reference="ba", guard="none", ablation="guard")}
    good = summary["good"]
    assert good["ablation"] == "guard" and good["position_vs_ablation_pairs"] == 6
    assert good["position_vs_ablation_better"] == 1.0
    assert math.isnan(summary["guard"]["position_vs_ablation_better"])  # not compared with itself
    md = format_markdown(list(summary.values())).splitlines()
    ablation = next(i for i, line in enumerate(md) if line.startswith("Paired against the ablation `guard`"))
    assert md[ablation + 4].startswith("| 0.10 | 6/6 (p 0.031)")
    header = format_summary(list(summary.values())).splitlines()[0]
    assert "better than ba" in header and "better than guard" in header
    absent = summarise(rows(), reference="ba", guard="guard", ablation="motion-priors")
    assert all(r["ablation"] == "" for r in absent)
    assert "better than motion-priors" not in format_summary(absent)


def test_objective_inference_table_reports_the_gap_closed_and_no_gap():
    from gtpslam_env.benchmark.tables import objectives_markdown

    recovery = {
        "lane_offset_rmse": 0.1,
        "lane_offset_prior_rmse": 0.3,
        "weight_cosine": 0.01,
        "weight_cosine_prior": 0.03,
    }
    told = {
        "gtp-slam": [0.30, 0.40, 0.50],
        "oracle-objectives": [0.20, 0.30, 0.40],
        "gtp-slam-inverse": [0.25, 0.35, 0.45],
    }
    out = []
    for sigma, shift in ((0.1, 0.0), (0.5, None)):
        for name, values in told.items():
            for run, v in enumerate(values):
                if shift is None and name == "oracle-objectives":
                    v = v + 0.2  # at σ 0.5 the oracle is worse than the baseline: no gap to close
                extra = recovery if name != "gtp-slam" else {}
                out.append(_row(sigma, run, name, v, **extra))
    summary = summarise(out, reference="gtp-slam", guard="none")
    lines = "\n".join(objectives_markdown(summary, out))
    # every episode's values differ by the same amounts: every paired resample closes half the gap
    assert (
        "| 0.10 | gtp-slam-inverse | 0.400 / 0.300 / 0.350 | +50% [+50%, +50%] | 3/3 (p 0.25) | 0/3 (p 0.25) |" in lines
    )
    row = "| 0.50 | gtp-slam-inverse | 0.400 / 0.500 / 0.350 | — (the oracle is not better) [gap in 0% of resamples] |"
    assert row in lines
    assert "0.100 [0.300]" in lines


def test_objective_inference_pairs_each_model_with_its_own_baseline_and_oracle():
    """A plan-deviation inverse closes the gap between the plan-deviation baseline and oracle, not the default's."""
    from gtpslam_env.benchmark.tables import objectives_markdown

    recovery = {
        "lane_offset_rmse": 0.1,
        "lane_offset_prior_rmse": 0.3,
        "weight_cosine": 0.01,
        "weight_cosine_prior": 0.03,
    }
    told = {
        "gtp-slam": [0.50, 0.60, 0.70],
        "oracle-objectives": [0.40, 0.50, 0.60],
        "gtp-slam-inverse": [0.45, 0.55, 0.65],
        "gtp-slam:model=plan-deviation": [0.30, 0.40, 0.50],
        "oracle-objectives:model=plan-deviation": [0.20, 0.30, 0.40],
        "gtp-slam-inverse:model=plan-deviation": [0.25, 0.35, 0.45],
    }
    out = []
    for name, values in told.items():
        extra = recovery if not name.startswith("gtp-slam:") and name != "gtp-slam" else {}
        out.extend(_row(0.1, run, name, v, **extra) for run, v in enumerate(values))
    summary = summarise(out, reference="gtp-slam", guard="none")
    lines = objectives_markdown(summary, out)
    rows = [line for line in lines if line.startswith("| 0.10 |")]
    # the oracles are references, not inferring estimators; each inverse closes half of its own model's gap
    assert [r.split(" | ")[1] for r in rows] == ["gtp-slam-inverse", "gtp-slam-inverse:model=plan-deviation"]
    assert "| 0.600 / 0.500 / 0.550 | +50% [+50%, +50%] |" in rows[0]
    assert "| 0.400 / 0.300 / 0.350 | +50% [+50%, +50%] | 3/3 (p 0.25) | 0/3 (p 0.25) |" in rows[1]
