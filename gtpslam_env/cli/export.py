"""``gtpslam export``: run an estimator on an episode log (:func:`estimators.run`) and write truth
and estimate as files for evo (TUM)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gtpslam_env.cli import TRUTH_LINE, add_log_arguments, load_and_run, register


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_log_arguments(p)
    p.add_argument("--format", default="tum", help="the file format (default tum; the only one so far)")
    p.add_argument("--out", type=Path, required=True, help="the folder to write (created if missing)")


def run(args: argparse.Namespace) -> int:
    from gtpslam_env.export import FORMATS, ExportError, export
    from gtpslam_env.metrics import rmse, rpe

    def fail(message: str) -> int:
        print(f"gtpslam export: error: {message}", file=sys.stderr)
        return 2

    if args.format not in FORMATS:  # before the estimator runs
        return fail(f"unknown format {args.format!r}: expected one of {', '.join(FORMATS)}")
    loaded = load_and_run(args.log, args.estimator, "export")
    if loaded is None:
        return 2
    log, result = loaded
    estimate = result.estimate
    try:
        written = export(estimate, log, args.out, format=args.format)
    except ExportError as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"cannot write {args.out}: {exc}")
    absolute, relative = rmse(estimate, log), rpe(estimate, log)
    print(f"{args.estimator} on {args.log} (seed {log.seed}, {log.steps} steps): {args.format} files in {args.out}")
    if result.reads_truth:
        print(TRUTH_LINE)
    for i, (truth, est) in enumerate(zip(written.truth, written.estimate, strict=True)):
        print(f"  vehicle_{i}: {truth.name}, {est.name} (steps 0..{int(log.finish_steps[i])})")
    print(f"  {written.landmarks.name}: {absolute['landmarks_measured']} landmarks")
    print(
        f"  position RMSE {absolute['position']:.4f} m (steps k >= 1), "
        f"RPE (delta 1) {relative['position']:.4f} m, {relative['heading']:.5f} rad"
    )
    print(f"  e.g. evo_ape tum {written.truth[0]} {written.estimate[0]}")
    return 0


register(
    "export",
    "run an estimator on an episode log and write truth and estimate as files for evo (TUM)",
    add_arguments,
    run,
)
