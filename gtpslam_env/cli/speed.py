"""``gtpslam speed WHAT``: print the speed figures of the env, the solver, the estimators, the
online estimators or the covariance recovery (:mod:`gtpslam_env.speed`)."""

from __future__ import annotations

import argparse

from gtpslam_env.cli import register

SPEED_MODULES = {
    "env": "gtpslam_env.speed.env",
    "solver": "gtpslam_env.speed.solver",
    "estimators": "gtpslam_env.speed.estimators",
    "start_bias": "gtpslam_env.speed.start_bias",
    "online": "gtpslam_env.speed.online",
    "covariance": "gtpslam_env.speed.covariance",
    "scale": "gtpslam_env.speed.scale",
    "plan-deviation": "gtpslam_env.speed.plan_deviation",
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=sorted(SPEED_MODULES), help="which speed benchmark to run")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="its own options (see gtpslam speed WHAT --help)")


def run(args: argparse.Namespace) -> int:
    import importlib

    module = importlib.import_module(SPEED_MODULES[args.what])
    return int(module.main(args.rest) or 0)


register(
    "speed",
    "print the speed figures of the env, the solver, the estimators or the online estimators",
    add_arguments,
    run,
)
