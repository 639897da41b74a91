"""The ``gtpslam`` command line: one module per subcommand.

Subcommands are registered in :data:`COMMANDS` (:func:`register`): each has a help line,
a function adding its arguments to its sub-parser and a function running it (returning
the exit code). Each lives in its own module, which registers it when imported:
:mod:`~gtpslam_env.cli.episode`, :mod:`~gtpslam_env.cli.estimate`,
:mod:`~gtpslam_env.cli.export`, :mod:`~gtpslam_env.cli.benchmark`,
:mod:`~gtpslam_env.cli.evaluate`, :mod:`~gtpslam_env.cli.speed`, :mod:`~gtpslam_env.cli.dataset` and
:mod:`~gtpslam_env.cli.score` (``score`` and ``leaderboard``); a new command is a new module imported
at the end of this one.

What several commands share lives here: :func:`config_argument` (``--config``), and for the
commands that run an estimator on a saved episode (``estimate``, ``export``)
:func:`add_log_arguments` (the log and ``--estimator``), :func:`load_log` and
:func:`load_and_run` (the log loaded and the estimator run, or why not, printed).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Command:
    """A subcommand: ``add_arguments(parser)`` then ``run(args) -> exit code``."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


COMMANDS: dict[str, Command] = {}


def register(name: str, help: str, add_arguments: Callable, run: Callable) -> None:
    """Add (or replace) the subcommand ``name``."""
    COMMANDS[name] = Command(help, add_arguments, run)


def config_argument(value: str) -> dict[str, Any]:
    """``--config``: a JSON object, or the path of a JSON file holding one."""
    path = Path(value)
    try:
        text = path.read_text() if path.is_file() else value
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot read {value!r}: {exc}") from exc
    try:
        config = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"{value!r} is neither a JSON file nor a JSON object: {exc}") from exc
    if not isinstance(config, dict):
        raise argparse.ArgumentTypeError(f'{value!r} is not a JSON object: expected {{"key": value, ...}}')
    return config


LOG_HELP = "an episode log (.npz) from `gtpslam episode --save` or EpisodeLog.save"
ESTIMATOR_HELP = "a registered estimator, with options as name:key=value,... (default gtp-slam)"
TRUTH_LINE = "  READS THE TRUTH: an oracle, given the drivers' true objectives (EpisodeLog.oracle_problem())"


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    """The episode log (positional) and ``--estimator`` of a command that runs an estimator on a log."""
    p.add_argument("log", type=Path, help=LOG_HELP)
    p.add_argument("--estimator", default="gtp-slam", help=ESTIMATOR_HELP)


def load_log(path: Path, command: str) -> Any:
    """The episode log at ``path``, or None after printing why it cannot be read (``gtpslam COMMAND: error: ...``)."""
    from gtpslam_env.log import EpisodeLog, LogFormatError

    try:
        return EpisodeLog.load(path)
    except FileNotFoundError:
        print(f"gtpslam {command}: error: no such file: {path}", file=sys.stderr)
    except LogFormatError as exc:
        print(f"gtpslam {command}: error: {exc}", file=sys.stderr)
    return None


def load_and_run(path: Path, estimator: str, command: str) -> tuple[Any, Any] | None:
    """The episode log at ``path`` and the run of ``estimator`` on it (:func:`estimators.run`), or
    None after printing why either failed (``gtpslam COMMAND: error: ...``; the caller exits 2)."""
    import estimators

    log = load_log(path, command)
    if log is None:
        return None
    try:
        return log, estimators.run(estimator, log)
    except estimators.EstimatorError as exc:
        print(f"gtpslam {command}: error: {exc}", file=sys.stderr)
        return None


def build_parser() -> argparse.ArgumentParser:
    """The parser with one sub-parser per registered command."""
    parser = argparse.ArgumentParser(prog="gtpslam", description="The GTP-SLAM highway benchmark.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, command in COMMANDS.items():
        p = sub.add_parser(name, help=command.help, description=command.help)
        command.add_arguments(p)
        p.set_defaults(run=command.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gtpslam`` console script."""
    from gtpslam_env.config import ConfigError

    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except ConfigError as exc:
        print(f"gtpslam {args.command}: error: {exc}", file=sys.stderr)
        return 2


# the commands, in the order `gtpslam --help` lists them (each module registers its own)
from gtpslam_env.cli import episode, estimate, export, benchmark, evaluate, speed, scenario, dataset, score  # noqa: E402, F401, I001
