"""The ``gtpslam`` command line: one module per subcommand.

Subcommands are registered in :data:`COMMANDS` (:func:`register`): each has a help line,
a function adding its arguments to its sub-parser and a function running it (returning
the exit code). Each lives in its own module, which registers it when imported:
:mod:`~gtpslam_env.cli.episode`, :mod:`~gtpslam_env.cli.estimate`,
:mod:`~gtpslam_env.cli.export`, :mod:`~gtpslam_env.cli.benchmark`,
:mod:`~gtpslam_env.cli.evaluate` and :mod:`~gtpslam_env.cli.speed`; a new command is a new module
imported at the end of this one.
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
from gtpslam_env.cli import episode, estimate, export, benchmark, evaluate, speed, scenario  # noqa: E402, F401, I001
