"""``gtpslam scenario [NAME ...]``: how much a scenario's drivers interact (:mod:`gtpslam_env.interaction`);
with ``--aggressive KIND``, whether its default opponents get out of the way of an aggressive ego
(:mod:`gtpslam_env.avoidance`)."""

from __future__ import annotations

import argparse

from gtpslam_env.cli import register
from gtpslam_env.interaction import format_collisions, format_table, measure
from gtpslam_env.scenarios import names as scenario_names


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``scenario`` command's options."""
    p.add_argument("names", nargs="*", metavar="NAME", help=f"scenarios (default all: {', '.join(scenario_names())})")
    from gtpslam_env.cli import config_argument

    p.add_argument(
        "--seeds",
        type=int,
        default=5,
        help="solve and play seeds first-seed..first-seed+N-1 (default 5; 0 with --collision-seeds: only play)",
    )
    p.add_argument("--config", type=config_argument, default=None, help="config overrides on top of each scenario")
    p.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0)")
    p.add_argument(
        "--collision-seeds",
        type=seed_list,
        default=None,
        metavar="M|SEEDS",
        help="also play these seeds for the gaps and collisions: a count M (seeds first-seed..first-seed+M-1) "
        "or a comma-separated list of seeds and ranges (e.g. 12,57 or 40-59); those not in --seeds are only "
        "played, not solved. The colliding seeds are printed below the table",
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
    p.add_argument(
        "--longitudinal",
        choices=("constant", "acceleration"),
        default=None,
        help="with --aggressive: the drivers' longitudinal model (config 'longitudinal'; 'acceleration': the "
        "speed channel, so the opponents can brake; default the config's). The table's 'brake' column is the "
        "hardest braking of a default opponent [m/s²]",
    )
    p.add_argument(
        "--known-ego",
        action="store_true",
        help="with --aggressive: instead, hold the replay's aggressive ego trajectory fixed and known to the other "
        "drivers, let them play the equilibrium around it with constant speeds and with the speed channel "
        "(longitudinal 'acceleration'), and print per seed whether each collides (gtpslam_env.avoidance."
        "measure_known_ego)",
    )


def seed_list(text: str) -> int | list[int]:
    """``--collision-seeds``: a count ``M`` (an int) or a list of seeds and inclusive ranges ``a-b``."""
    text = text.strip()
    if text.isdigit():
        return int(text)
    seeds: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()) or (sep and int(hi) < int(lo)):
            raise argparse.ArgumentTypeError(
                f"{text!r}: expected a count M or comma-separated seeds and ranges a-b (a <= b), e.g. 12,57,40-59"
            )
        seeds.extend(range(int(lo), int(hi) + 1) if sep else [int(lo)])
    return sorted(set(seeds))


def run(args: argparse.Namespace) -> int:
    """Print the interaction table of the named scenarios."""
    from gtpslam_env.config import ConfigError

    chosen = args.names or list(scenario_names())
    unknown = [n for n in chosen if n not in scenario_names()]
    if unknown:
        raise ConfigError(f"unknown scenario {unknown[0]!r}: expected one of {', '.join(scenario_names())}")
    if args.seeds < 0 or (args.seeds == 0 and (args.collision_seeds is None or args.aggressive is not None)):
        raise ConfigError(f"--seeds {args.seeds}: expected an integer >= 1 (0 only with --collision-seeds: only play)")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    if args.known_ego and args.aggressive is None:
        raise ConfigError("--known-ego needs --aggressive KIND: the aggressive ego whose trajectory the drivers know")
    if args.longitudinal is not None and args.aggressive is None:
        raise ConfigError("--longitudinal needs --aggressive KIND (give config 'longitudinal' with --config otherwise)")
    if args.aggressive is not None:
        return _avoidance(chosen, args, seeds)
    played = args.collision_seeds
    if isinstance(played, int):
        played = range(args.first_seed, args.first_seed + played)
    results = []
    for name in chosen:
        results.append(measure(name, seeds, config=args.config, drivers=args.drivers, played=played))
        table = format_table([results[-1].summary()])
        print(table if len(results) == 1 else table.splitlines()[-1], flush=True)
    for result in results:
        print(format_collisions(result))
    return 0


def _avoidance(chosen: list[str], args: argparse.Namespace, seeds: range) -> int:
    from gtpslam_env import avoidance

    if args.drivers is not None or args.collision_seeds is not None:
        from gtpslam_env.config import ConfigError

        raise ConfigError("--drivers and --collision-seeds do not apply with --aggressive (the config's opponents)")
    if args.longitudinal is not None:
        if args.known_ego:
            from gtpslam_env.config import ConfigError

            raise ConfigError("--longitudinal does not apply with --known-ego (it plays both models)")
        args.config = {**(args.config or {}), "longitudinal": args.longitudinal}
    if args.known_ego:
        for name in chosen:
            result = avoidance.measure_known_ego(name, args.aggressive, seeds, config=args.config)
            print(avoidance.format_known_ego(name, args.aggressive, result), flush=True)
        return 0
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
