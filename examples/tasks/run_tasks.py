"""The RL tasks with headroom and the planner table: train PPO, evaluate every baseline, write the tables.

Subcommands (run from the repository root with the package installed; results go into
``examples/tasks/``):

``train-vec``: the PPO of ``examples/train_ppo_vec.py`` (its defaults: CleanRL-style, 32 batched
worlds, the flat observation with running normalisation) on each task's batched env, one run per
training seed (``--seeds``, default 0 1 2; ``--timesteps``, default 100000), saved as
``models/TASK-seedS.pt`` (the torch state and the observation statistics). Its training worlds
are seeded ``seed·10⁶ + i``, below the evaluation protocol's 2³¹ (:mod:`gtpslam_env.evaluation`),
so no evaluation episode was trained on. Stable-Baselines3 models ``models/TASK-seedS.zip``
(trained elsewhere on the task's Gymnasium id) are evaluated too.

``evaluate``: ``gtpslam evaluate``'s :func:`gtpslam_env.evaluation.evaluate` of ``random``,
``lane-keeping``, every PPO model and ``nash-planner`` (``--policies``) on the fixed evaluation
seeds of each task (``--episodes``, default 100), each written by
:func:`gtpslam_env.evaluation.write_outputs` under ``evaluations/TASK/POLICY/``; then ``table``
collects them into ``results.md`` / ``results.csv`` (finish, collision and off-road rates,
progress, smallest gap and return with bootstrap 95 % intervals; the planner's planning time per
step). ``planner``: the planner table, ``nash-planner`` on the truth and on the BA-online and
GTP-SLAM-online beliefs (``ego_observation="estimate"``) of one scenario or task, under
``planner/NAME/`` with ``table.md``.

Examples::

    python examples/tasks/run_tasks.py train-vec --timesteps 50000 --seeds 0 1 2
    python examples/tasks/run_tasks.py evaluate --episodes 100
    python examples/tasks/run_tasks.py table
    python examples/tasks/run_tasks.py planner --scenario highway --episodes 30
"""

from __future__ import annotations

import argparse
import csv
import io
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent


def _vec_module():
    """``examples/train_ppo_vec.py`` as a module (its PPO on the batched env)."""
    import importlib.util

    path = HERE.parent / "train_ppo_vec.py"
    spec = importlib.util.spec_from_file_location("train_ppo_vec", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["train_ppo_vec"] = module
    spec.loader.exec_module(module)
    return module


def train_vec(args: argparse.Namespace) -> None:
    """``examples/train_ppo_vec.py``'s PPO (its defaults) on each task's batched env, one model per seed."""
    import torch

    from gtpslam_env.atomic import atomic_open

    vec = _vec_module()
    models = args.out / "models"
    models.mkdir(parents=True, exist_ok=True)
    for task in args.tasks:
        vec.CONFIG = {"observation": "flat", "task": task}  # the module's env config: the task's batched env
        for seed in args.seeds:
            opts = vec.parse_args(["--timesteps", str(args.timesteps), "--seed", str(seed)])
            agent, run = vec.train(opts)
            finished = [e.finished for e in run.episodes[-50:]]
            path = models / f"{task}-seed{seed}.pt"
            with atomic_open(path, "wb") as f:
                torch.save({"agent": agent.state_dict(), "task": task}, f)
            print(
                f"{task} seed {seed}: {run.timesteps} steps in {run.seconds:.0f} s ({run.cpu_seconds:.0f} CPU s); "
                f"finish rate of the last {len(finished)} training episodes {np.mean(finished):.0%} -> {path}",
                flush=True,
            )


def ppo_policy(path: Path) -> Any:
    """A model of :func:`train_vec` as a :class:`gtpslam_env.evaluation.Policy` (its mean action; flat observation)."""
    import torch

    from gtpslam_env.evaluation import Policy

    vec = sys.modules.get("train_ppo_vec") or _vec_module()
    saved = torch.load(path, weights_only=False)
    # models trained before the env normalised its observations carry their running statistics
    mean, var = (np.asarray(saved["mean"]), np.asarray(saved["var"])) if "mean" in saved else (None, None)
    width = saved["agent"]["actor.0.weight"].shape[1] if mean is None else mean.shape[0]
    agent = vec.build_agent(width, -1.0)
    agent.load_state_dict(saved["agent"])
    agent.eval()

    def make(scenario: Any) -> Any:
        bound = float(scenario.config["max_yaw_rate"])

        def act(observation: Any, step: int | None = None) -> np.ndarray:
            obs = observation if mean is None else np.clip((observation - mean) / np.sqrt(var + 1e-8), -10.0, 10.0)
            obs = np.asarray(obs, dtype=np.float32)
            with torch.no_grad():
                a = agent.actor(torch.from_numpy(obs[None]))[0].numpy()
            return np.clip(a, -1.0, 1.0) * bound

        return act

    return Policy(path.stem, make, {"observation": "flat"})


def _planner_stats() -> tuple[list[Any], Any]:
    """A ``nash-planner`` policy that keeps its agents, for the planning time per step."""
    import agents
    from gtpslam_env.evaluation import Policy

    made: list[Any] = []

    def make(scenario: Any) -> Any:
        agent = agents.NashPlannerAgent(scenario, 0)
        made.append(agent)
        return agent

    return made, Policy("nash-planner", make)


def _seconds_per_step(made: Sequence[Any], cpu: bool = False) -> float:
    steps = sum(a.timing.steps for a in made)
    seconds = sum(a.timing.cpu_seconds if cpu else a.timing.seconds for a in made)
    return seconds / steps if steps else float("nan")


_ARGV: list[str] = []  # the arguments of main(), for the commands the outputs record


def _command() -> str:
    return "python examples/tasks/run_tasks.py " + " ".join(shlex.quote(a) for a in _ARGV)


def _save(evaluation: Any, where: Path, name: str, extra: dict[str, Any]) -> None:
    """Write one evaluation (gtpslam evaluate's files) under ``where/name`` with its extra columns."""
    from gtpslam_env.atomic import atomic_write_text
    from gtpslam_env.evaluation import write_outputs

    write_outputs(evaluation, where / name, _command())
    row = {"policy": name, "scenario": evaluation.scenario, **evaluation.summary_row(), **extra}
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=list(row))
    w.writeheader()
    w.writerow(row)
    atomic_write_text(where / name / "row.csv", text.getvalue())


def _specs(task: str, policies: Sequence[str], out: Path) -> list[tuple[str, Any]]:
    specs: list[tuple[str, Any]] = []
    for name in policies:
        if name == "ppo":
            specs += [(p.stem, p) for p in sorted((out / "models").glob(f"{task}-seed*.zip"))]
            specs += [(f"ppo-vec-{p.stem}", p) for p in sorted((out / "models").glob(f"{task}-seed*.pt"))]
        else:
            specs.append((name, name))
    return specs


def evaluate_tasks(args: argparse.Namespace) -> None:
    from gtpslam_env.evaluation import evaluate
    from gtpslam_env.scenarios import TASKS

    for task in args.tasks:
        scenario = TASKS[task].scenario
        for name, spec in _specs(task, args.policies, args.out):
            extra: dict[str, Any] = {}
            if spec == "nash-planner":
                made, spec = _planner_stats()
            elif isinstance(spec, Path):
                spec = ppo_policy(spec) if spec.suffix == ".pt" else str(spec)
            ev = evaluate(spec, scenario=scenario, episodes=args.episodes, config={"task": task})
            if name == "nash-planner":
                extra["planning_s_per_step"] = _seconds_per_step(made)
                extra["planning_cpu_s_per_step"] = _seconds_per_step(made, cpu=True)
            _save(ev, args.out / "evaluations" / task, name, extra)
            print(f"{task} {name}: {len(ev.episodes)} episodes in {ev.seconds:.0f} s", file=sys.stderr, flush=True)
    table(args)


def table(args: argparse.Namespace) -> None:
    """``results.md`` / ``results.csv`` from every evaluation written under ``evaluations/``."""
    from gtpslam_env.atomic import atomic_write_text
    from gtpslam_env.evaluation import METRICS, _cell

    rows = []
    for path in sorted((args.out / "evaluations").glob("*/*/row.csv")):
        with path.open() as f:
            row = next(csv.DictReader(f))
        row["task"] = path.parent.parent.name
        rows.append(row)
    order = {"random": 0, "lane-keeping": 1, "nash-planner": 3}
    rows.sort(key=lambda r: (r["task"], order.get(r["policy"], 2), r["policy"]))
    fields: list[str] = ["task"]
    for row in rows:
        fields += [k for k in row if k not in fields]
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=fields)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(args.out / "results.csv", text.getvalue())
    names = [m for m, _, _ in METRICS]
    head = "| task | policy | episodes | " + " | ".join(n.replace("_", " ") for n in names) + " | planning [ms/step] |"
    lines = [head, "|" + "---|" * (len(names) + 4)]
    for row in rows:
        values = {k: float(v) for k, v in row.items() if k not in ("task", "policy", "scenario") and v != ""}
        cells = " | ".join(_cell(n, values) for n in names)
        plan = values.get("planning_s_per_step")
        lines.append(
            f"| {row['task']} | {row['policy']} | {int(values['episodes'])} | {cells} | "
            f"{'' if plan is None else f'{plan * 1000:.0f}'} |"
        )
    md = (
        "# The RL tasks: baselines on the evaluation protocol's seeds\n\n"
        "Written by `python examples/tasks/run_tasks.py table` from the evaluations under `evaluations/` "
        "(each directory holds `gtpslam evaluate`'s files and the command that made them). Means with "
        "percentile-bootstrap 95 % intervals; smallest gap in metres. Machine: 2 cores shared with other jobs.\n\n"
        + "\n".join(lines)
        + "\n"
    )
    atomic_write_text(args.out / "results.md", md)
    print(md)


def planner_table(args: argparse.Namespace) -> None:
    from gtpslam_env.evaluation import evaluate
    from gtpslam_env.scenarios import TASKS

    scenario = TASKS[args.task].scenario if args.task else args.scenario
    base = {"task": args.task} if args.task else {}
    where = args.out / "planner" / (args.task or scenario)
    for estimator in args.observations:
        config = dict(base)
        if estimator != "truth":
            config.update(ego_observation="estimate", online_estimator=estimator)
        made, policy = _planner_stats()
        ev = evaluate(policy, scenario=scenario, episodes=args.episodes, config=config)
        extra = {
            "observation": estimator,
            "planning_s_per_step": _seconds_per_step(made),
            "planning_cpu_s_per_step": _seconds_per_step(made, cpu=True),
        }
        _save(ev, where, estimator, extra)
        print(f"{estimator}: {ev.seconds / len(ev.episodes):.1f} s per episode", file=sys.stderr, flush=True)
    planner_markdown(where)


def planner_markdown(where: Path) -> None:
    from gtpslam_env.atomic import atomic_write_text
    from gtpslam_env.evaluation import _cell

    names = ("finish_rate", "collision_rate", "off_road_rate", "smallest_gap", "return")
    head = "| observation | episodes | " + " | ".join(n.replace("_", " ") for n in names) + " | planning [ms/step] |"
    lines = [head, "|" + "---|" * (len(names) + 3)]
    for estimator in ("truth", "bundle-adjustment-online", "gtp-slam-online"):
        path = where / estimator / "row.csv"
        if not path.is_file():
            continue
        with path.open() as f:
            row = next(csv.DictReader(f))
        values = {k: float(v) for k, v in row.items() if k not in ("policy", "scenario", "observation") and v != ""}
        cells = " | ".join(_cell(n, values) for n in names)
        lines.append(
            f"| {estimator} | {int(values['episodes'])} | {cells} | {values['planning_s_per_step'] * 1000:.0f} |"
        )
    atomic_write_text(where / "table.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


def main(argv: Sequence[str] | None = None) -> None:
    from gtpslam_env.scenarios import TASKS, names

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    v = sub.add_parser("train-vec", help="train examples/train_ppo_vec.py's PPO on each task's batched env")
    v.add_argument("--timesteps", type=int, default=100_000)
    v.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    e = sub.add_parser("evaluate", help="random, lane keeping, PPO and the planner on each task")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument(
        "--policies",
        nargs="+",
        choices=("random", "lane-keeping", "ppo", "nash-planner"),
        default=["random", "lane-keeping", "ppo", "nash-planner"],
        help="ppo: every models/TASK-seed*.zip",
    )
    sub.add_parser("table", help="results.md / results.csv from the evaluations written so far")
    q = sub.add_parser("planner", help="nash-planner on the truth, the BA-online and the GTP-SLAM-online belief")
    q.add_argument("--task", choices=tuple(TASKS), default=None)
    q.add_argument("--scenario", choices=names(), default="highway", help="without --task")
    q.add_argument("--episodes", type=int, default=30)
    q.add_argument(
        "--observations",
        nargs="+",
        choices=("truth", "bundle-adjustment-online", "gtp-slam-online"),
        default=["truth", "bundle-adjustment-online", "gtp-slam-online"],
    )
    for s in (v, e):
        s.add_argument("--tasks", nargs="+", choices=tuple(TASKS), default=list(TASKS))
    for s in (v, e, q, sub.choices["table"]):
        s.add_argument("--out", type=Path, default=HERE, help="output directory (default examples/tasks)")
    _ARGV[:] = list(sys.argv[1:] if argv is None else argv)
    args = p.parse_args(_ARGV)
    commands = {"train-vec": train_vec, "evaluate": evaluate_tasks, "planner": planner_table}
    {**commands, "table": table}[args.command](args)


if __name__ == "__main__":
    main()
