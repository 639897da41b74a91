"""Stable-Baselines3 PPO with its default hyperparameters and no wrappers on ``gtpslam_env/Highway-v0``.

The check of the env's default observation (normalised, float masks; see
:mod:`gtpslam_env.observation`): does PPO learn on it out of the box? For each observation mode
(``MultiInputPolicy`` on the default ``Dict``, ``MlpPolicy`` on ``config["observation"] =
"flat"``) and training seed, ``PPO(policy, env)`` with every hyperparameter at SB3's default
trains ``--timesteps`` steps on the env as ``gym.make`` returns it (no ``VecNormalize``, no
``RescaleAction``: SB3 clips the Gaussian's samples to the action bound itself), one process,
one torch thread. Then each model (deterministic actions), the lane-keeping driver and the random
policy are evaluated with :func:`gtpslam_env.evaluation.evaluate` on the evaluation protocol's
seeds (:data:`gtpslam_env.evaluation.EVALUATION_SEED` onwards, separate from the training seeds):
finish rate, collision and off-road rates, mean return, each with its bootstrap 95 % interval.

Writes into ``--out`` (atomically): ``ppo_<mode>_seed<S>.zip`` (the models, loadable by
``gtpslam evaluate``) with ``ppo_<mode>_seed<S>.json`` (the training's speed), ``results.csv``
and ``results.md`` (the table, the command, the training speed). Prints the table.
``--skip-training`` evaluates the models already there. Needs the ``rl`` extra. Example::

    python examples/ppo_defaults.py --timesteps 100000 --seeds 0 --episodes 20 --out examples/ppo_defaults
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import shlex
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import gtpslam_env
from gtpslam_env.atomic import atomic_open, atomic_write_text

ENV_ID = "gtpslam_env/Highway-v0"
POLICIES = {"dict": "MultiInputPolicy", "flat": "MlpPolicy"}


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--timesteps", type=int, default=100_000, help="PPO training steps per model")
    p.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds")
    p.add_argument("--modes", nargs="+", default=["dict", "flat"], choices=sorted(POLICIES), help="observation modes")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes per policy")
    p.add_argument("--out", type=Path, default=Path("examples/ppo_defaults"), help="output directory")
    p.add_argument("--skip-training", action="store_true", help="evaluate the models already in --out")
    args = p.parse_args(argv)
    for name in ("timesteps", "episodes"):
        if getattr(args, name) < 1:
            p.error(f"--{name} = {getattr(args, name)}: expected a positive integer")
    return args


def model_path(out: Path, mode: str, seed: int) -> Path:
    return out / f"ppo_{mode}_seed{seed}.zip"


def train(mode: str, seed: int, timesteps: int, path: Path) -> dict[str, float]:
    """Train default PPO on the ``mode`` observation and save it to ``path`` (atomically)."""
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    env = gym.make(ENV_ID, config={"observation": mode})
    model = PPO(POLICIES[mode], env, seed=seed, device="cpu", verbose=0)
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=timesteps)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    buffer = io.BytesIO()
    model.save(buffer)
    with atomic_open(path, "wb") as fh:
        fh.write(buffer.getvalue())
    env.close()
    speed = {"timesteps": timesteps, "seconds": wall, "cpu_seconds": cpu, "steps_per_s": timesteps / wall}
    atomic_write_text(path.with_suffix(".json"), json.dumps(speed, indent=2) + "\n")
    return speed


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Train (unless ``--skip-training``), evaluate, print and write the table; returns its rows."""
    from gtpslam_env.evaluation import evaluate, load_policy

    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    speeds: dict[str, dict[str, float]] = {}
    rows = []
    for mode in args.modes:
        config = {"observation": mode}
        for seed in args.seeds:
            path = model_path(args.out, mode, seed)
            if not args.skip_training:
                speeds[path.name] = train(mode, seed, args.timesteps, path)
                print(f"{path.name}: {args.timesteps} steps in {speeds[path.name]['seconds']:.0f} s", flush=True)
            elif path.with_suffix(".json").is_file():  # the speed its training recorded
                speeds[path.name] = json.loads(path.with_suffix(".json").read_text())
            result = evaluate(load_policy(str(path)), config=config, episodes=args.episodes)
            rows.append({"policy": f"PPO {POLICIES[mode]} ({mode})", "training_seed": seed, **result.summary_row()})
    for name in ("lane-keeping", "random"):
        result = evaluate(load_policy(name), episodes=args.episodes)
        rows.append({"policy": name, "training_seed": "-", **result.summary_row()})
    write(rows, speeds, args, argv)
    print(table(rows))
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| policy | training seed | episodes | finish rate [95 % CI] | collision rate | off-road rate "
        "| mean return [95 % CI] |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['policy']} | {r['training_seed']} | {r['episodes']} "
            f"| {r['finish_rate']:.0%} [{r['finish_rate_low']:.0%}, {r['finish_rate_high']:.0%}] "
            f"| {r['collision_rate']:.0%} | {r['off_road_rate']:.0%} "
            f"| {r['return']:.1f} [{r['return_low']:.1f}, {r['return_high']:.1f}] |"
        )
    return "\n".join(lines)


def write(rows: list[dict[str, Any]], speeds: dict[str, dict[str, float]], args, argv: Sequence[str]) -> None:
    import stable_baselines3
    import torch

    with atomic_open(args.out / "results.csv", "w") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    text = io.StringIO()
    text.write(f"# SB3 PPO with default hyperparameters on `{ENV_ID}` (no wrappers)\n\n")
    text.write("Command (from the repository root):\n\n```\n")
    text.write("python examples/ppo_defaults.py " + " ".join(shlex.quote(a) for a in argv) + "\n```\n\n")
    for name, s in speeds.items():
        text.write(
            f"- `{name}`: {s['timesteps']} steps in {s['seconds']:.0f} s wall-clock ({s['cpu_seconds']:.0f} s CPU, "
            f"{s['steps_per_s']:.0f} steps/s, one torch thread)\n"
        )
    text.write(
        f"\nEvaluation: {args.episodes} episodes per policy on the evaluation protocol's seeds "
        "(`gtpslam_env.evaluation`), PPO acting deterministically; *finished*: truncated at the horizon, "
        "not ended by a collision or by leaving the road; bootstrap 95 % intervals.\n\n"
    )
    text.write(table(rows) + "\n\n")
    text.write(
        f"Versions: gtpslam-env {gtpslam_env.__version__}, stable-baselines3 {stable_baselines3.__version__}, "
        f"torch {torch.__version__}, gymnasium {gym.__version__}, numpy {np.__version__}.\n"
    )
    atomic_write_text(args.out / "results.md", text.getvalue())


if __name__ == "__main__":
    main()
