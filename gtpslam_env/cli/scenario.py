"""``gtpslam scenario [NAME ...]``: how much a scenario's drivers interact (:mod:`gtpslam_env.interaction`);
with ``--aggressive KIND``, whether its default opponents get out of the way of an aggressive ego
(:mod:`gtpslam_env.avoidance`)."""

from __future__ import annotations

import argparse

from gtpslam_env.cli import register
from gtpslam_env.interaction import format_table, measure
from gtpslam_env.scenarios import names as scenario_names


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``scenario`` command's options."""
    p.add_argument("names", nargs="*", metavar="NAME", help=f"scenarios (default all: {', '.join(scenario_names())})")
    from gtpslam_env.cli import config_argument

    p.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 (default 5)")
    p.add_argument("--config", type=config_argument, default=None, help="config overrides on top of each scenario")
    p.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0)")
    p.add_argument(
        "--collision-seeds",
        type=int,
        default=None,
        help="play seeds first-seed..first-seed+M-1 for the gaps and collisions (default: --seeds); "
        "those beyond --seeds are only played, not solved",
    )
    p.add_argument(
        "--drivers",
        choices=("open-loop", "feedback"),
        default=None,
        help="the played episodes' drivers (default: the scenario's)",
    )
    p.add_argument(
        "--aggressive",
        choices=("cut-in", "tailgate"),
        default=None,
        help="instead: play --seeds seeds with this aggressive ego against the default opponents and "
        "against the open-loop replay (opponent 'open-loop'), and print the collisions and the fraction avoided",
    )


def run(args: argparse.Namespace) -> int:
    """Print the interaction table of the named scenarios."""
    from gtpslam_env.config import ConfigError

    chosen = args.names or list(scenario_names())
    unknown = [n for n in chosen if n not in scenario_names()]
    if unknown:
        raise ConfigError(f"unknown scenario {unknown[0]!r}: expected one of {', '.join(scenario_names())}")
    if args.seeds < 1:
        raise ConfigError(f"--seeds {args.seeds}: expected an integer >= 1")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    if args.aggressive is not None:
        return _avoidance(chosen, args, seeds)
    played = None if args.collision_seeds is None else range(args.first_seed, args.first_seed + args.collision_seeds)
    rows = []
    for name in chosen:
        rows.append(measure(name, seeds, config=args.config, drivers=args.drivers, played=played).summary())
        print(format_table(rows[-1:]) if len(rows) == 1 else format_table(rows[-1:]).splitlines()[-1], flush=True)
    return 0


def _avoidance(chosen: list[str], args: argparse.Namespace, seeds: range) -> int:
    from gtpslam_env import avoidance

    if args.drivers is not None or args.collision_seeds is not None:
        from gtpslam_env.config import ConfigError

        raise ConfigError("--drivers and --collision-seeds do not apply with --aggressive (the config's opponents)")
    for n, name in enumerate(chosen):
        row = avoidance.measure_avoidance(name, args.aggressive, seeds, config=args.config).summary()
        table = avoidance.format_table([row])
        print(table if n == 0 else table.splitlines()[-1], flush=True)
    return 0


register(
    "scenario",
    "measure how much a scenario's drivers interact (departure from non-interacting plans, gaps, collisions), "
    "or with --aggressive whether they avoid an aggressive ego",
    add_arguments,
    run,
)
