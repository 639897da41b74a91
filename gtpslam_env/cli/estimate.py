"""``gtpslam estimate``: run an estimator on an episode log (:func:`estimators.run`) and print its RMSE.

Any registered estimator runs: a batch one on the log's problem, an online one replayed step
by step (adding the filtered RMSE and the update latency), an oracle (``reads_truth``, e.g.
``oracle-objectives``) on the log's oracle problem, said in the output.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from gtpslam_env.cli import (  # noqa: F401  (LOG_HELP, ESTIMATOR_HELP, load_log: where they were first defined)
    ESTIMATOR_HELP,
    LOG_HELP,
    TRUTH_LINE,
    add_log_arguments,
    load_and_run,
    load_log,
    register,
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_log_arguments(p)
    p.add_argument("--plot", type=Path, help="save truth against estimate to this image (png, svg, pdf)")
    p.add_argument("--json", action="store_true", help="print the metrics and diagnostics as JSON")


def run(args: argparse.Namespace) -> int:
    from gtpslam_env.benchmark.experiment import online_cells
    from gtpslam_env.metrics import rmse

    loaded = load_and_run(args.log, args.estimator, "estimate")
    if loaded is None:
        return 2
    log, result = loaded
    estimate = result.estimate
    online = online_cells(result.online, log) if result.online is not None else None
    metrics = rmse(estimate, log)
    d = estimate.diagnostics
    report = {
        "estimator": args.estimator,
        "reads_truth": result.reads_truth,
        "metrics": metrics,
        "diagnostics": {
            "converged": d.converged,
            "wall_time": d.wall_time,
            "lm_iterations": d.lm_iterations,
            "ibr_rounds": d.ibr_rounds,
            "potential": d.potential,
            **{k: v for k, v in d.extra.items() if k != "potentials"},
        },
    }
    if online is not None:
        report["online"] = online
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(
            f"{args.estimator} on {args.log} (seed {log.seed}, noise σ = {log.config['noise_std']}, {log.steps} steps)"
        )
        if result.reads_truth:
            print(TRUTH_LINE)
        print(f"  vehicle position RMSE  {metrics['position']:.4f} m  (ego {metrics['ego_position']:.4f} m)")
        print("  per vehicle            " + "  ".join(f"{v:.4f}" for v in metrics["vehicle_position"]))
        print(f"  heading RMSE           {metrics['heading']:.5f} rad")
        print(f"  landmark RMSE          {metrics['landmark']:.4f} m  ({metrics['landmarks_measured']} measured)")
        print(
            f"  converged {d.converged}, {d.lm_iterations} LM iterations, {d.ibr_rounds} IBR rounds, "
            f"{d.wall_time:.3f} s"
        )
        for key in ("potential_gap", "nash_gap"):
            if key in d.extra:
                print(f"  {key} {d.extra[key]:.3g}")
        if online is not None:
            print(
                f"  online: filtered vehicle RMSE {online['filtered_position']:.4f} m "
                f"(ego {online['filtered_ego_position']:.4f} m), update latency median "
                f"{1e3 * online['latency_median']:.2f} ms, p95 {1e3 * online['latency_p95']:.2f} ms, "
                f"{int(online['failed_updates'])} updates did not converge"
            )
    if args.plot:
        from gtpslam_env.plotting import plot_estimate

        title = f"{args.estimator}: vehicle RMSE {metrics['position']:.3f} m, landmark RMSE {metrics['landmark']:.3f} m"
        if result.reads_truth:
            title += " (oracle: reads the truth)"
        print(f"  plot: {plot_estimate(estimate, log, args.plot, title=title)}")
    return 0


register("estimate", "run an estimator on an episode log and print its RMSE", add_arguments, run)
