"""``gtpslam score SUBMISSION --truth DIR`` (a leaderboard row) and ``gtpslam leaderboard ROWS...`` (markdown)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gtpslam_env.cli import register


def add_score_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("submission", type=Path, help="a submission folder: one folder per episode id")
    p.add_argument("--truth", type=Path, required=True, help="the dataset's truth part (or its test split root)")
    p.add_argument("--name", help="the submission's name in the row (default: the folder's name)")
    p.add_argument("--out", type=Path, help="where to write the row (default SUBMISSION/leaderboard_row.json)")


def run_score(args: argparse.Namespace) -> int:
    from gtpslam_env.datasets import DatasetError, SubmissionError, leaderboard, score_submission, write_row

    try:
        row = score_submission(args.submission, args.truth, name=args.name)
    except (SubmissionError, DatasetError) as exc:
        print(f"gtpslam score: error: {exc}", file=sys.stderr)
        return 2
    out = args.out or args.submission / "leaderboard_row.json"
    write_row(row, out)
    print(leaderboard([row]), end="")
    print(f"row: {out}")
    return 0


def add_leaderboard_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("rows", type=Path, nargs="+", help="leaderboard rows (JSON) written by gtpslam score")
    p.add_argument("--out", type=Path, help="also write the markdown to this file")


def run_leaderboard(args: argparse.Namespace) -> int:
    from gtpslam_env.atomic import atomic_write_text
    from gtpslam_env.datasets import DatasetError, leaderboard, read_row

    try:
        rows = [read_row(path) for path in args.rows]
    except DatasetError as exc:
        print(f"gtpslam leaderboard: error: {exc}", file=sys.stderr)
        return 2
    text = leaderboard(rows)
    print(text, end="")
    if args.out:
        atomic_write_text(args.out, text)
    return 0


register("score", "score a submission against a dataset's truth: a leaderboard row", add_score_arguments, run_score)
register("leaderboard", "render leaderboard rows as a markdown table", add_leaderboard_arguments, run_leaderboard)
