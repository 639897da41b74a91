"""The RL tasks with headroom and the planner table: train PPO, evaluate every baseline, write the tables.

Two subcommands (run from the repository root; results go into ``examples/tasks/``):

``train``: Stable-Baselines3 PPO with its default hyperparameters (``MultiInputPolicy`` on the
``Dict`` observation, which the env normalises; no wrappers) on each task's Gymnasium id
(``gtpslam_env/Overtaking-Task-v0``, ``gtpslam_env/Merge-Task-v0``), one run per training seed
(``--seeds``, default 0 1 2; the env's episodes are seeded from the training seed), saved as
``models/TASK-seedS.zip``. The training episodes' seeds are below 2³¹, the evaluation protocol's
at 2³¹ and above (:mod:`gtpslam_env.evaluation`), so no evaluation episode was trained on.

``evaluate``: ``gtpslam evaluate``'s :func:`gtpslam_env.evaluation.evaluate` of ``random``,
``lane-keeping``, every PPO model and ``nash-planner`` on the fixed evaluation seeds of each task
(``--episodes``, default 100), written as ``results.md`` / ``results.csv`` (finish, collision and
off-road rates, smallest gap and return with bootstrap 95 % intervals; the planner's planning time
per step). ``planner``: the planner table, ``nash-planner`` on the truth and on the BA-online and
GTP-SLAM-online beliefs (``--ego-observation estimate``) of one scenario or task, written as
``planner.md`` / ``planner.csv``.

Examples::

    python examples/tasks/run_tasks.py train --timesteps 200000 --seeds 0 1 2
    python examples/tasks/run_tasks.py evaluate --episodes 100
    python examples/tasks/run_tasks.py planner --task merge-in --episodes 30
"""

from __future__ import annotations

import argparse
import csv
import io
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent


def _task_env(task: str, seed: int):
    import gymnasium as gym

    import gtpslam_env  # noqa: F401  (registers the ids)
    from gtpslam_env.scenarios import TASKS

    env = gym.make(TASKS[task].gym_id)
    env.reset(seed=seed)
    return env


def _Progress(label: str, total: int):
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        """Prints the steps done and the training episodes' finish rate every 10k steps."""

        def __init__(self) -> None:
            super().__init__()
            self.finished: list[bool] = []
            self.start = time.perf_counter()

        def _on_step(self) -> bool:
            for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
                if done:
                    self.finished.append(bool(info.get("TimeLimit.truncated", False)) and not info.get("collision"))
            if self.num_timesteps % 10_000 == 0:
                recent = self.finished[-50:]
                rate = sum(recent) / len(recent) if recent else float("nan")
                print(
                    f"{label}: {self.num_timesteps}/{total} steps, {time.perf_counter() - self.start:.0f} s, "
                    f"finish rate of the last {len(recent)} training episodes {rate:.0%}",
                    flush=True,
                )
            return True

    return Progress()


def train(args: argparse.Namespace) -> None:
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    models = args.out / "models"
    models.mkdir(parents=True, exist_ok=True)
    for task in args.tasks:
        for seed in args.seeds:
            env = _task_env(task, seed)
            start = time.perf_counter()
            model = PPO("MultiInputPolicy", env, seed=seed, device="cpu", verbose=0)
            model.learn(total_timesteps=args.timesteps, callback=_Progress(f"{task} seed {seed}", args.timesteps))
            seconds = time.perf_counter() - start
            path = models / f"{task}-seed{seed}.zip"
            tmp = path.with_suffix(".tmp.zip")
            model.save(tmp)
            tmp.replace(path)  # atomic: an interrupted run leaves no half-written model
            print(f"{task} seed {seed}: {args.timesteps} steps in {seconds:.0f} s -> {path}", flush=True)
            env.close()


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


def _seconds_per_step(made: Sequence[Any]) -> float:
    steps = sum(a.timing.steps for a in made)
    return sum(a.timing.seconds for a in made) / steps if steps else float("nan")


def _write(out: Path, stem: str, evaluations: Sequence[Any], notes: Sequence[str], extra: dict[str, dict]) -> None:
    from gtpslam_env.atomic import atomic_write_text
    from gtpslam_env.evaluation import summary_table

    rows = []
    for ev in evaluations:
        row = {"policy": ev.policy, "scenario": ev.scenario, **dict(ev.config), **ev.summary_row()}
        row.update(extra.get(id(ev), {}))
        rows.append(row)
    fields: list[str] = []
    for row in rows:
        fields += [k for k in row if k not in fields]
    text = io.StringIO()
    w = csv.DictWriter(text, fieldnames=fields)
    w.writeheader()
    w.writerows({k: (str(v) if isinstance(v, (dict, list)) else v) for k, v in row.items()} for row in rows)
    atomic_write_text(out / f"{stem}.csv", text.getvalue())
    md = "\n".join(notes) + "\n\n" + summary_table(evaluations) + "\n"
    atomic_write_text(out / f"{stem}.md", md)
    print(md)


def evaluate_tasks(args: argparse.Namespace) -> None:
    from gtpslam_env.evaluation import evaluate
    from gtpslam_env.scenarios import TASKS

    evaluations, extra, notes = [], {}, []
    command = "python examples/tasks/run_tasks.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    notes.append("# The RL tasks: baselines on the evaluation protocol's seeds\n")
    notes.append(f"Command: `{command}` (machine: 2 cores shared with other jobs, so times are loaded).\n")
    for task in args.tasks:
        scenario = TASKS[task].scenario
        config = {"task": task}
        specs: list[Any] = ["random", "lane-keeping"]
        specs += sorted(str(p) for p in (args.out / "models").glob(f"{task}-seed*.zip"))
        for spec in specs:
            ev = evaluate(spec, scenario=scenario, episodes=args.episodes, config=config)
            evaluations.append(ev)
            print(f"{task} {spec}: {ev.seconds:.0f} s", file=sys.stderr, flush=True)
        if not args.no_planner:
            made, policy = _planner_stats()
            ev = evaluate(policy, scenario=scenario, episodes=args.episodes, config=config)
            evaluations.append(ev)
            extra[id(ev)] = {"planning_s_per_step": _seconds_per_step(made)}
            notes.append(
                f"- `nash-planner` on `{task}`: {_seconds_per_step(made) * 1000:.0f} ms of planning per step, "
                f"{ev.seconds / len(ev.episodes):.1f} s per episode."
            )
    # a model's policy name is its path: keep the file name
    evaluations = [_renamed(ev) for ev in evaluations]
    _write(args.out, "results", evaluations, notes, {id(e): extra.get(k, {}) for e, k in zip(evaluations, extra)})


def _renamed(ev: Any) -> Any:
    from dataclasses import replace

    return replace(ev, policy=Path(ev.policy).stem) if ev.policy.endswith(".zip") else ev


def planner_table(args: argparse.Namespace) -> None:
    from gtpslam_env.evaluation import evaluate
    from gtpslam_env.scenarios import TASKS

    scenario = TASKS[args.task].scenario if args.task else args.scenario
    base = {"task": args.task} if args.task else {}
    command = "python examples/tasks/run_tasks.py " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    notes = [
        f"# The planner on truth and on beliefs: `{args.task or scenario}`\n",
        f"Command: `{command}` (machine: 2 cores shared with other jobs, so times are loaded).\n",
    ]
    evaluations, extra = [], {}
    for estimator in (None, "bundle-adjustment-online", "gtp-slam-online"):
        config = dict(base)
        if estimator is not None:
            config.update(ego_observation="estimate", online_estimator=estimator)
        made, policy = _planner_stats()
        start = time.perf_counter()
        ev = evaluate(policy, scenario=scenario, episodes=args.episodes, config=config)
        evaluations.append(ev)
        per_step = _seconds_per_step(made)
        extra[id(ev)] = {"observation": estimator or "truth", "planning_s_per_step": per_step}
        notes.append(
            f"- observation `{estimator or 'truth'}`: {per_step * 1000:.0f} ms of planning per step, "
            f"{(time.perf_counter() - start) / args.episodes:.1f} s per episode (env, estimator and planner)."
        )
        print(notes[-1], file=sys.stderr, flush=True)
    _write(args.out, args.stem or f"planner-{args.task or scenario}", evaluations, notes, extra)


def main(argv: Sequence[str] | None = None) -> None:
    from gtpslam_env.scenarios import TASKS, names

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train PPO (SB3 defaults) on each task, one model per seed")
    t.add_argument("--timesteps", type=int, default=200_000)
    t.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    e = sub.add_parser("evaluate", help="random, lane keeping, PPO and the planner on each task")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--no-planner", action="store_true", help="leave out nash-planner")
    q = sub.add_parser("planner", help="nash-planner on the truth, the BA-online and the GTP-SLAM-online belief")
    q.add_argument("--task", choices=tuple(TASKS), default=None)
    q.add_argument("--scenario", choices=names(), default="highway", help="without --task")
    q.add_argument("--episodes", type=int, default=30)
    q.add_argument("--stem", default=None, help="output file stem (default planner-TASK)")
    for s in (t, e):
        s.add_argument("--tasks", nargs="+", choices=tuple(TASKS), default=list(TASKS))
    for s in (t, e, q):
        s.add_argument("--out", type=Path, default=HERE, help="output directory (default examples/tasks)")
    args = p.parse_args(argv)
    {"train": train, "evaluate": evaluate_tasks, "planner": planner_table}[args.command](args)


if __name__ == "__main__":
    main()
