"""``gtpslam evaluate POLICY``: closed-loop evaluation of an ego policy (:mod:`gtpslam_env.evaluation`)."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from gtpslam_env.cli import config_argument, register


def add_arguments(p: argparse.ArgumentParser) -> None:
    from gtpslam_env.evaluation import BUILTIN_POLICIES, EVALUATION_SEED
    from gtpslam_env.scenarios import DEFAULT_SCENARIO, names, task_names

    p.add_argument(
        "policy",
        metavar="POLICY",
        help=f"a built-in policy ({', '.join(BUILTIN_POLICIES)}), a Stable-Baselines3 model PATH.zip, "
        "or a policy factory module:callable called factory(scenario, 0) per episode",
    )
    p.add_argument(
        "--scenario", choices=names(), default=None, help=f"the scenario (default {DEFAULT_SCENARIO}, or the task's)"
    )
    p.add_argument(
        "--task", choices=task_names(), default=None, help="an RL task on its scenario's road (config key task)"
    )
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes (default %(default)s)")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help=f"the first episode's seed; episode j has seed SEED + j (default {EVALUATION_SEED}, the evaluation "
        "protocol's: never a training seed)",
    )
    p.add_argument("--ego-observation", choices=("true", "estimate"), default=None, help="the ego's observation")
    p.add_argument("--online-estimator", default=None, help="online estimator (for --ego-observation estimate)")
    p.add_argument("--config", type=config_argument, default=None, help="config overrides: JSON object or JSON file")
    p.add_argument("--out", type=Path, default=None, help="output directory (default runs/evaluate/POLICY-SCENARIO)")


def _slug(spec: str) -> str:
    name = Path(spec).stem if spec.endswith(".zip") else spec
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in name)


def run(args: argparse.Namespace) -> int:
    from gtpslam_env.config import ConfigError
    from gtpslam_env.evaluation import EvaluationError, evaluate, load_policy, summary_table, write_outputs
    from gtpslam_env.scenarios import DEFAULT_SCENARIO, TASKS

    config = dict(args.config or {})
    if args.task is not None:
        config["task"] = args.task
    task = config.get("task")
    if args.scenario is None:
        args.scenario = TASKS[task].scenario if task in TASKS else DEFAULT_SCENARIO
    if args.ego_observation is not None:
        config["ego_observation"] = args.ego_observation
    if args.online_estimator is not None:
        config["online_estimator"] = args.online_estimator
    out = args.out or Path("runs") / "evaluate" / f"{_slug(args.policy)}-{task or args.scenario}"

    def progress(j: int, result) -> None:
        if (j + 1) % 10 == 0 or j + 1 == args.episodes:
            print(f"  {j + 1}/{args.episodes} episodes", file=sys.stderr, flush=True)

    try:
        policy = load_policy(args.policy)
        evaluation = evaluate(
            policy, scenario=args.scenario, episodes=args.episodes, seed=args.seed, config=config, progress=progress
        )
    except (EvaluationError, ConfigError) as exc:
        print(f"gtpslam evaluate: error: {exc}", file=sys.stderr)
        return 2
    command = "gtpslam evaluate " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if len(sys.argv) > 2 else None
    paths = write_outputs(evaluation, out, command)
    seeds = evaluation.seeds
    print(
        f"gtpslam evaluate: {evaluation.policy!r} on scenario {evaluation.scenario!r}, {len(seeds)} episodes "
        f"(seeds {seeds[0]}..{seeds[-1]}), {evaluation.seconds:.1f} s: {evaluation.episodes_per_s:.2f} episodes/s, "
        f"{evaluation.steps_per_s:.0f} steps/s"
    )
    print(summary_table([evaluation]))
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


HELP = "closed-loop evaluation of an ego policy (finish rate, collisions, return, ...)"
register("evaluate", HELP, add_arguments, run)
