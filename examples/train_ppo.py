"""Train Stable-Baselines3 PPO on ``gym.make("gtpslam_env/Highway-v0")`` and compare it with scripted drivers.

The environment runs with its default settings (default config, default opponents); only
PPO's own settings are chosen here. For each training seed, PPO (``MultiInputPolicy`` on the
``Dict`` observation as the env gives it, already scaled to about [-1, 1]
(``config["normalize_observation"]``, the default), rewards scaled by SB3's ``VecNormalize``, actions in
``[-1, 1]`` mapped onto the yaw-rate bound by Gymnasium's ``RescaleAction``, as SB3's tips
advise) trains in one process on
one thread; then PPO (deterministic actions), the lane-keeping driver
(:class:`agents.LaneKeepingAgent`) and the random policy (:class:`agents.RandomAgent`) each drive
the same evaluation episodes (seeds ``--eval-seed``, ``--eval-seed`` + 1, ...). An episode is
*finished* when the ego reaches the end of the stretch: it is truncated at the horizon, not
terminated by a collision or by leaving the road.

Writes into ``--out`` (atomically):

- ``learning_curve.png``: training-episode return and finish rate (moving average over
  ``--window`` episodes) against training steps, one line per seed, with the evaluation
  means of the lane-keeping and random drivers for reference;
- ``results.md`` and ``results.csv``: return (mean ± std) and finish rate per policy and
  seed on the evaluation episodes, with the command, the opponent, the versions and the
  training speed;
- ``training.csv``: every training episode (seed, step at its end, return, length, finished,
  collision, off road).

Needs the ``rl`` extra: ``pip install torch==2.13.0 && pip install -e ".[rl]"``. Example::

    python examples/train_ppo.py --timesteps 100000 --seeds 0 1 2 --eval-episodes 20 --out examples/ppo
"""

from __future__ import annotations

import argparse
import csv
import io
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import gtpslam_env
from agents import LaneKeepingAgent, RandomAgent
from gtpslam_env.atomic import atomic_open, atomic_write_text

ENV_ID = "gtpslam_env/Highway-v0"


@dataclass(frozen=True)
class Episode:
    """One episode's outcome."""

    episode_return: float
    length: int
    finished: bool
    collision: bool = False  # the episode ended in a collision
    off_road: bool = False  # the episode ended off the road


@dataclass(frozen=True)
class TrainingRun:
    """A trained PPO model and what its training saw."""

    seed: int
    model: Any  # stable_baselines3.PPO
    normalizer: Any  # stable_baselines3.common.vec_env.VecNormalize (frozen; rewards only)
    steps: np.ndarray  # training step at the end of each training episode
    episodes: list[Episode]
    seconds: float  # wall-clock time of model.learn
    cpu_seconds: float  # process CPU time of model.learn


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--timesteps", type=int, default=100_000, help="PPO training steps per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds")
    p.add_argument("--eval-episodes", type=int, default=20, help="evaluation episodes per policy")
    p.add_argument("--eval-seed", type=int, default=10_000, help="seed of the first evaluation episode")
    p.add_argument("--out", type=Path, default=Path("examples/ppo"), help="output directory")
    p.add_argument("--n-steps", type=int, default=1024, help="PPO rollout length per update")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--n-epochs", type=int, default=10)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--log-std-init", type=float, default=-1.0, help="initial log std of PPO's Gaussian policy")
    p.add_argument("--window", type=int, default=20, help="moving-average window of the learning curve [episodes]")
    args = p.parse_args(argv)
    for name in ("timesteps", "eval_episodes", "n_steps", "batch_size", "n_epochs", "window"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} = {getattr(args, name)}: expected a positive integer")
    return args


def train(seed: int, args: argparse.Namespace) -> TrainingRun:
    """Train PPO for ``args.timesteps`` steps on the default env, seeded ``seed``."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(1)
    venv = DummyVecEnv([lambda: Monitor(gym.wrappers.RescaleAction(gym.make(ENV_ID), -1.0, 1.0))])
    # The env already scales every observation feature to about [-1, 1] by fixed constants
    # (config["normalize_observation"], on by default), so no running observation statistics are kept here;
    # only the rewards are scaled by SB3's running estimate of the return's spread (the env does not scale them).
    venv = VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=args.gamma)
    steps: list[int] = []
    episodes: list[Episode] = []
    running = {"return": 0.0, "length": 0}

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            running["return"] += float(venv.get_original_reward()[0])
            running["length"] += 1
            if self.locals["dones"][0]:
                info = self.locals["infos"][0]
                finished = bool(info["TimeLimit.truncated"])
                ending = Episode(running["return"], running["length"], finished, info["collision"], info["off_road"])
                episodes.append(ending)
                steps.append(self.num_timesteps)
                running.update({"return": 0.0, "length": 0})
            return True

    model = PPO(
        "MultiInputPolicy",
        venv,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        learning_rate=args.learning_rate,
        gamma=args.gamma,
        policy_kwargs={"log_std_init": args.log_std_init},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    wall, cpu = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=args.timesteps, callback=Record())
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    venv.training = False
    return TrainingRun(seed, model, venv, np.asarray(steps), episodes, wall, cpu)


def evaluate(make_policy: Callable[[gym.Env], Callable[[Any], np.ndarray]], args: argparse.Namespace) -> list[Episode]:
    """Drive ``args.eval_episodes`` episodes of the default env; ``make_policy(env)`` after each reset."""
    env = gym.make(ENV_ID)
    out = []
    for j in range(args.eval_episodes):
        observation, _ = env.reset(seed=args.eval_seed + j)
        policy = make_policy(env)
        total, length, done = 0.0, 0, False
        while not done:
            observation, reward, terminated, truncated, info = env.step(policy(observation))
            total += float(reward)
            length += 1
            done = terminated or truncated
        finished = bool(truncated and not terminated)
        out.append(Episode(total, length, finished, bool(info["collision"]), bool(info["off_road"])))
    env.close()
    return out


def ppo_policy(run: TrainingRun) -> Callable[[gym.Env], Callable[[Any], np.ndarray]]:
    def make(env: gym.Env) -> Callable[[Any], np.ndarray]:
        bound = env.action_space.high

        def act(observation: dict[str, np.ndarray]) -> np.ndarray:
            action, _ = run.model.predict(observation, deterministic=True)
            return action * bound  # undo RescaleAction: PPO acts in [-1, 1]

        return act

    return make


def lane_keeping(env: gym.Env) -> Callable[[Any], np.ndarray]:
    return LaneKeepingAgent(env.unwrapped.scenario, 0)


def random_policy(env: gym.Env) -> Callable[[Any], np.ndarray]:
    return RandomAgent(env.unwrapped.scenario, 0)


def summary_rows(results: dict[tuple[str, str], list[Episode]]) -> list[dict[str, Any]]:
    rows = []
    for (policy, seed), episodes in results.items():
        episode_returns = np.array([e.episode_return for e in episodes])
        rows.append(
            {
                "policy": policy,
                "training_seed": seed,
                "episodes": len(episodes),
                "return_mean": float(episode_returns.mean()),
                "return_std": float(episode_returns.std()),
                "finish_rate": float(np.mean([e.finished for e in episodes])),
                "collisions": sum(e.collision for e in episodes),
                "off_road": sum(e.off_road for e in episodes),
                "mean_length": float(np.mean([e.length for e in episodes])),
            }
        )
    return rows


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    values = np.asarray(values, dtype=float)
    csum = np.cumsum(np.insert(values, 0, 0.0))
    lo = np.maximum(np.arange(1, values.size + 1) - window, 0)
    return (csum[1:] - csum[lo]) / (np.arange(1, values.size + 1) - lo)


def plot_learning_curve(runs: list[TrainingRun], rows: list[dict[str, Any]], args: argparse.Namespace, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    reference = {r["policy"]: r for r in rows if r["policy"] != "PPO"}
    styles = {"lane-keeping": "--", "random": ":"}
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True, constrained_layout=True)
    for run in runs:
        episode_returns = np.array([e.episode_return for e in run.episodes])
        finished = np.array([e.finished for e in run.episodes], dtype=float)
        top.plot(run.steps, moving_average(episode_returns, args.window), label=f"PPO, seed {run.seed}")
        bottom.plot(run.steps, moving_average(finished, args.window), label=f"PPO, seed {run.seed}")
    for name, row in reference.items():
        top.axhline(row["return_mean"], color="k", ls=styles.get(name, "-."), lw=1, label=f"{name} (evaluation mean)")
        bottom.axhline(row["finish_rate"], color="k", ls=styles.get(name, "-."), lw=1, label=f"{name} (evaluation)")
    top.set_ylabel(f"episode return\n(moving mean of {args.window})")
    bottom.set_ylabel(f"finish rate\n(moving mean of {args.window})")
    bottom.set_xlabel("training steps")
    bottom.set_ylim(-0.05, 1.05)
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    top.legend(fontsize=8, loc="lower right")
    top.set_title(f"SB3 PPO on {ENV_ID} (default config and opponents)", fontsize=10)
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=120)
    plt.close(fig)


def write_tables(rows, runs, args, out: Path, argv: Sequence[str], opponent: str) -> None:
    import stable_baselines3
    import torch

    fields = list(rows[0])
    with atomic_open(out / "results.csv", "w") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    with atomic_open(out / "training.csv", "w") as fh:
        w = csv.writer(fh)
        w.writerow(["training_seed", "step", "return", "length", "finished", "collision", "off_road"])
        for run in runs:
            for step, e in zip(run.steps.tolist(), run.episodes, strict=True):
                row = [run.seed, step, f"{e.episode_return:.6g}", e.length, int(e.finished)]
                w.writerow([*row, int(e.collision), int(e.off_road)])
    total_steps = sum(args.timesteps for _ in runs)
    wall = sum(r.seconds for r in runs)
    cpu = sum(r.cpu_seconds for r in runs)
    text = io.StringIO()
    text.write(f"# SB3 PPO on `{ENV_ID}`: default config, opponent `{opponent!r}`\n\n")
    text.write("Command (from the repository root):\n\n```\n")
    text.write("python examples/train_ppo.py " + " ".join(shlex.quote(a) for a in argv) + "\n```\n\n")
    text.write(
        f"Training: {args.timesteps} steps per seed, seeds {args.seeds}, one process, one torch thread; "
        f"{wall:.0f} s wall-clock in total ({cpu:.0f} s CPU), {total_steps / wall:.0f} training steps/s "
        f"(environment and PPO updates). Evaluation: {args.eval_episodes} episodes per policy, "
        f"seeds {args.eval_seed}..{args.eval_seed + args.eval_episodes - 1}, PPO acting deterministically. "
        "*Finished*: truncated at the horizon (the end of the stretch), not terminated by a collision or by "
        "leaving the road.\n\n"
    )
    text.write("| policy | training seed | episodes | return (mean ± std) | finish rate | collisions | off road |")
    text.write(" mean length |\n|---|---|---|---|---|---|---|---|\n")
    for r in rows:
        text.write(
            f"| {r['policy']} | {r['training_seed']} | {r['episodes']} | {r['return_mean']:.1f} ± {r['return_std']:.1f}"
            f" | {r['finish_rate']:.0%} | {r['collisions']} | {r['off_road']} | {r['mean_length']:.1f} |\n"
        )
    text.write(
        f"\nVersions: gtpslam-env {gtpslam_env.__version__}, stable-baselines3 {stable_baselines3.__version__}, "
        f"torch {torch.__version__}, gymnasium {gym.__version__}, numpy {np.__version__}.\n\n"
        "![learning curve](learning_curve.png)\n"
    )
    atomic_write_text(out / "results.md", text.getvalue())


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Train, evaluate and write the outputs; returns the table's rows."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    opponent = gym.make(ENV_ID).unwrapped.env_config["opponent"]
    runs, results = [], {}
    for seed in args.seeds:
        run = train(seed, args)
        runs.append(run)
        speed = args.timesteps / run.seconds
        print(f"seed {seed}: {args.timesteps} steps in {run.seconds:.0f} s ({speed:.0f} steps/s)", flush=True)
        results[("PPO", str(seed))] = evaluate(ppo_policy(run), args)
    pooled = [e for seed in args.seeds for e in results[("PPO", str(seed))]]
    if len(args.seeds) > 1:
        results[("PPO", "all")] = pooled
    results[("lane-keeping", "-")] = evaluate(lane_keeping, args)
    results[("random", "-")] = evaluate(random_policy, args)
    rows = summary_rows(results)
    args.out.mkdir(parents=True, exist_ok=True)
    plot_learning_curve(runs, rows, args, args.out / "learning_curve.png")
    write_tables(rows, runs, args, args.out, argv, opponent)
    for r in rows:
        print(
            f"{r['policy']:>12} seed {r['training_seed']:>3}: return {r['return_mean']:8.1f} ± {r['return_std']:6.1f}, "
            f"finished {r['finish_rate']:.0%}"
        )
    return rows


if __name__ == "__main__":
    main()
