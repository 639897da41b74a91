"""Multi-agent PPO in RLlib: one policy shared by the four vehicles of the PettingZoo env.

Every vehicle of :func:`gtpslam_env.parallel_env` (``config["observation"] = "flat"``: one
float32 ``Box`` per agent) is driven by the same RLlib policy (parameter sharing: one
``RLModule``, ``"shared"``, that every agent id maps to), wrapped by RLlib's
``ParallelPettingZooEnv`` and trained with PPO on RLlib's new API stack (``RLModule``,
``Learner``, ``EnvRunner``; the default and only stack of RLlib 2.61). The vehicles thus learn
in self-play: there are no scripted opponents in the PettingZoo env, the other three cars are
copies of the learner.

Each iteration prints the mean episode return (RLlib's moving mean over the last 100 training
episodes, summed over the agents, and the same per agent) and the speed: env steps (one step of
the four-vehicle world) per second of the iteration's wall-clock time, sampling and learning
together. After training, the policy acts deterministically (the mean of its Gaussian, mapped
onto the yaw-rate bound as RLlib's ``normalize_actions`` does in training) on the evaluation
episodes of :mod:`gtpslam_env.evaluation` (seeds ``--eval-seed`` + j, by default 2³¹ + j, never
training episodes):

- *self-play*: the PettingZoo env with every vehicle driven by the policy, the setting it was
  trained in; per episode the fraction of the vehicles that finish (reach the end of the
  stretch: truncated at the horizon, not terminated by a collision or by leaving the road), that
  collide, that leave the road, and the mean return per vehicle;
- *ego*: :func:`gtpslam_env.evaluation.evaluate`, the ``gtpslam evaluate`` protocol: the policy
  drives ``vehicle_0`` of the Gymnasium env among its default opponents (the feedback Nash
  drivers), beside the lane-keeping driver on the same episodes for reference.

With ``--out DIR`` it writes (each file atomically, after the evaluation): ``results.md``
(command, settings, versions, per-iteration table, both evaluations), ``training.csv`` (one row
per iteration) and ``evaluation.csv`` (one row per vehicle and self-play episode).

Needs the ``rllib`` extra (RLlib pins gymnasium 1.2.x): ``pip install torch==2.13.0 && pip install
-e ".[rllib]"``. Ray is given ``--workers`` CPUs (at least 1): the workers are RLlib's env runners,
one CPU and one process each, and the driver learns (one torch thread), so the run keeps
``--workers`` + 1 processes busy. Example::

    nice -n 10 python examples/rllib_ppo.py --iterations 36 --workers 2 --seed 0 --out examples/rllib
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import shlex
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

import gtpslam_env
from gtpslam_env.atomic import atomic_write_text
from gtpslam_env.benchmark.stats import bootstrap_mean_ci
from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.evaluation import EVALUATION_SEED, Evaluation, Policy, evaluate, evaluation_seeds, summary_table

ENV_NAME = "gtpslam_env_parallel_flat"  # the name the env is registered under with Ray Tune's registry
POLICY_ID = "shared"  # the one RLModule every agent maps to
# RLlib drops an env runner's sample() that takes longer than this (its default, 60 s, is too short on a loaded
# machine: an iteration then trains on nothing)
SAMPLE_TIMEOUT_S = 1800.0
# the self-play summary's metrics: name -> AgentEpisode field
SELF_PLAY_METRICS = {
    "finish_rate": "finished",
    "collision_rate": "collision",
    "off_road_rate": "off_road",
    "return": "episode_return",
}


@dataclass(frozen=True)
class Iteration:
    """One training iteration's figures (RLlib's result dict, reduced)."""

    iteration: int
    env_steps: int  # env steps sampled so far (one step of the whole world)
    agent_steps: int  # agent steps sampled so far (one per live vehicle and env step)
    episodes: int  # training episodes completed so far
    episode_return_mean: float  # over RLlib's window of recent episodes, summed over the agents (nan: none yet)
    agent_return_mean: float  # the same per agent
    seconds: float  # wall-clock time of the iteration (sampling and learning)
    env_steps_per_s: float  # the iteration's env steps over its wall-clock time


@dataclass(frozen=True)
class AgentEpisode:
    """One vehicle's outcome in one self-play evaluation episode."""

    seed: int
    agent: str
    steps: int
    finished: bool
    collision: bool
    off_road: bool
    episode_return: float


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--iterations", type=int, default=20, help="PPO training iterations")
    p.add_argument("--workers", type=int, default=2, help="RLlib env runners (one CPU each); 0: sample in the driver")
    p.add_argument("--seed", type=int, default=0, help="training seed (RLlib's, the env's first resets, torch)")
    p.add_argument("--scenario", default="highway", help="the env's scenario (config['scenario'])")
    p.add_argument("--train-batch-size", type=int, default=4000, help="env steps per iteration")
    p.add_argument("--minibatch-size", type=int, default=256, help="agent steps per SGD minibatch")
    p.add_argument("--epochs", type=int, default=10, help="SGD passes over each iteration's batch")
    p.add_argument("--lr", type=float, default=3e-4, help="learning rate")
    p.add_argument("--gamma", type=float, default=0.99, help="discount")
    p.add_argument("--eval-episodes", type=int, default=10, help="evaluation episodes per setting")
    p.add_argument(
        "--eval-seed", type=int, default=EVALUATION_SEED, help="seed of the first evaluation episode (default 2**31)"
    )
    p.add_argument("--out", type=Path, default=None, help="write results.md, training.csv, evaluation.csv here")
    args = p.parse_args(argv)
    for name in ("iterations", "train_batch_size", "minibatch_size", "epochs", "eval_episodes"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} = {getattr(args, name)}: expected a positive integer")
    if args.workers < 0:
        p.error(f"--workers = {args.workers}: expected a non-negative integer")
    if args.seed < 0 or args.eval_seed < 0:
        p.error(f"--seed = {args.seed}, --eval-seed = {args.eval_seed}: expected non-negative integers")
    if not (args.lr > 0 and math.isfinite(args.lr)) or not 0 < args.gamma <= 1:
        p.error(f"--lr = {args.lr}, --gamma = {args.gamma}: expected lr > 0 and 0 < gamma <= 1")
    try:
        validate_config(env_config(args))  # a bad scenario is named before Ray starts
    except ConfigError as exc:
        p.error(str(exc))
    return args


def env_config(args: argparse.Namespace) -> dict[str, Any]:
    """The PettingZoo env's config: the flat observation, the chosen scenario, everything else default."""
    return {"observation": "flat", "scenario": args.scenario}


def make_env(config: Mapping[str, Any]) -> Any:
    """RLlib's env creator: the PettingZoo env with ``config`` wrapped in ``ParallelPettingZooEnv``."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    return ParallelPettingZooEnv(gtpslam_env.parallel_env(config=dict(config)))  # an EnvContext is a dict


def shared_policy(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    """RLlib's policy mapping: every vehicle to the one shared module."""
    return POLICY_ID


def ppo_config(args: argparse.Namespace) -> Any:
    """The RLlib ``PPOConfig``: one shared ``RLModule``, ``ParallelPettingZooEnv``, the flat observation."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    return (
        PPOConfig()
        .environment(ENV_NAME, env_config=env_config(args), normalize_actions=True, clip_actions=False)
        .framework("torch")
        .env_runners(
            num_env_runners=args.workers,
            num_envs_per_env_runner=1,
            num_cpus_per_env_runner=1,
            sample_timeout_s=SAMPLE_TIMEOUT_S,
        )
        .multi_agent(policies={POLICY_ID}, policy_mapping_fn=shared_policy)
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={POLICY_ID: RLModuleSpec()}))
        .training(
            train_batch_size_per_learner=args.train_batch_size,
            minibatch_size=args.minibatch_size,
            num_epochs=args.epochs,
            lr=args.lr,
            gamma=args.gamma,
        )
        .debugging(seed=args.seed)
    )


def iteration_row(result: Mapping[str, Any], n_agents: int, seconds: float, previous_env_steps: int) -> Iteration:
    """The figures of one ``algo.train()`` result."""
    from ray.rllib.utils.metrics import (
        ENV_RUNNER_RESULTS,
        EPISODE_RETURN_MEAN,
        NUM_AGENT_STEPS_SAMPLED_LIFETIME,
        NUM_ENV_STEPS_SAMPLED_LIFETIME,
        NUM_EPISODES_LIFETIME,
    )

    runners = result[ENV_RUNNER_RESULTS]
    env_steps = int(runners[NUM_ENV_STEPS_SAMPLED_LIFETIME])
    agent_steps = runners.get(NUM_AGENT_STEPS_SAMPLED_LIFETIME, math.nan)
    if isinstance(agent_steps, Mapping):  # per agent id in multi-agent runs
        agent_steps = sum(agent_steps.values())
    episode_return = float(runners.get(EPISODE_RETURN_MEAN, math.nan))
    return Iteration(
        iteration=int(result["training_iteration"]),
        env_steps=env_steps,
        agent_steps=int(agent_steps),
        episodes=int(runners.get(NUM_EPISODES_LIFETIME, 0)),
        episode_return_mean=episode_return,
        agent_return_mean=episode_return / n_agents,
        seconds=seconds,
        env_steps_per_s=(env_steps - previous_env_steps) / seconds if seconds > 0 else math.inf,
    )


def greedy_policy(module: Any, action_space: Any) -> Callable[[np.ndarray], np.ndarray]:
    """The module's deterministic action for one flat observation: the mean of its action
    distribution, mapped from [-1, 1] onto ``action_space`` as RLlib does with
    ``normalize_actions=True`` (then clipped to the bound, as the env would)."""
    import torch
    from ray.rllib.core.columns import Columns
    from ray.rllib.utils.spaces.space_utils import unsquash_action

    dist_cls = module.get_inference_action_dist_cls()
    low, high = action_space.low, action_space.high

    def act(observation: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = module.forward_inference({Columns.OBS: torch.as_tensor(np.asarray(observation)[None])})
            if Columns.ACTIONS in out:
                action = out[Columns.ACTIONS]
            else:
                action = dist_cls.from_logits(out[Columns.ACTION_DIST_INPUTS]).to_deterministic().sample()
        action = unsquash_action(action.numpy()[0], action_space)
        return np.clip(action, low, high).astype(np.float32)

    return act


def evaluate_self_play(
    act: Callable[[np.ndarray], np.ndarray], config: Mapping[str, Any], seeds: Sequence[int]
) -> list[AgentEpisode]:
    """Every vehicle of the PettingZoo env driven by ``act``, one episode per seed."""
    env = gtpslam_env.parallel_env(config=dict(config))
    rows: list[AgentEpisode] = []
    try:
        for seed in seeds:
            observations, _ = env.reset(seed=seed)
            total = dict.fromkeys(env.possible_agents, 0.0)
            end: dict[str, tuple[int, bool, bool, bool]] = {}
            while env.agents:
                actions = {agent: act(observations[agent]) for agent in env.agents}
                observations, rewards, terminations, truncations, infos = env.step(actions)
                for agent, reward in rewards.items():
                    total[agent] += float(reward)
                    if terminations[agent] or truncations[agent]:
                        info = infos[agent]
                        finished = bool(truncations[agent] and not terminations[agent])
                        end[agent] = (int(info["step"]), finished, bool(info["collision"]), bool(info["off_road"]))
            rows.extend(AgentEpisode(int(seed), agent, *end[agent], total[agent]) for agent in env.possible_agents)
    finally:
        env.close()
    return rows


def self_play_summary(rows: Sequence[AgentEpisode]) -> dict[str, tuple[float, float, float]]:
    """Per metric ``(mean, low, high)``: the mean over the episodes of the per-episode mean over
    the vehicles, with the percentile-bootstrap 95 % interval over episodes (the vehicles of one
    episode are not independent)."""
    seeds = sorted({r.seed for r in rows})
    out = {}
    for name, attr in SELF_PLAY_METRICS.items():
        per_episode = np.array([np.mean([float(getattr(r, attr)) for r in rows if r.seed == s]) for s in seeds])
        out[name] = (float(per_episode.mean()), *bootstrap_mean_ci(per_episode))
    return out


def ego_policy(act: Callable[[np.ndarray], np.ndarray], observation_space: Any) -> Policy:
    """The trained module as a :class:`gtpslam_env.evaluation.Policy` for the ego of the Gymnasium env."""
    return Policy(
        name="rllib-ppo (shared)",
        make=lambda scenario: lambda observation, step: act(observation),
        config={"observation": "flat"},
        observation_space=observation_space,
    )


def train(args: argparse.Namespace, report: Callable[..., None] = print) -> tuple[Any, list[Iteration], float]:
    """Build the PPO algorithm and run ``args.iterations`` iterations, reporting each; returns the
    algorithm (still running: stop it), the iterations and the total training wall-clock time."""
    import ray.cloudpickle
    from ray.tune.registry import register_env

    if __name__ != "__main__":  # imported (as the test does): ship this module's functions to the env runners by value
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    register_env(ENV_NAME, make_env)
    algo = ppo_config(args).build_algo()
    n_agents = len(gtpslam_env.parallel_env(config=env_config(args)).possible_agents)
    rows: list[Iteration] = []
    start = time.perf_counter()
    previous = 0
    for _ in range(args.iterations):
        t0 = time.perf_counter()
        result = algo.train()
        row = iteration_row(result, n_agents, time.perf_counter() - t0, previous)
        previous = row.env_steps
        rows.append(row)
        report(  # flushed: a long run's progress shows in a log file
            f"iteration {row.iteration:3d}: env steps {row.env_steps:7d}, episodes {row.episodes:4d}, "
            f"mean episode return {row.episode_return_mean:8.1f} ({row.agent_return_mean:6.1f} per agent), "
            f"{row.env_steps_per_s:6.1f} env steps/s ({row.seconds:.1f} s)",
            flush=True,
        )
    return algo, rows, time.perf_counter() - start


def _fmt(mean: float, low: float, high: float, rate: bool) -> str:
    if not math.isfinite(mean):
        return "–"
    if rate:
        return f"{mean:.0%} [{low:.0%}, {high:.0%}]"
    return f"{mean:.1f} [{low:.1f}, {high:.1f}]"


def results_markdown(
    args: argparse.Namespace,
    argv: Sequence[str],
    iterations: Sequence[Iteration],
    training_seconds: float,
    self_play: Sequence[AgentEpisode],
    ego: Sequence[Evaluation],
) -> str:
    import gymnasium
    import pettingzoo
    import ray
    import torch

    summary = self_play_summary(self_play)
    seeds = sorted({r.seed for r in self_play})
    command = shlex.join(["python", "examples/rllib_ppo.py", *argv])
    lines = [
        f"# RLlib PPO, one policy shared by every vehicle: `ParallelPettingZooEnv`, flat observation, "
        f"scenario {args.scenario!r}",
        "",
        "Command (from the repository root):",
        "",
        "```",
        command,
        "```",
        "",
        f"Training: {len(iterations)} iteration(s) of {args.train_batch_size} env steps, {args.workers} env runner(s), "
        f"seed {args.seed}, minibatch {args.minibatch_size} agent steps, {args.epochs} epochs, lr {args.lr:g}, "
        f"gamma {args.gamma:g}, the rest RLlib's PPO defaults; {training_seconds:.0f} s wall-clock in total, "
        f"{iterations[-1].env_steps} env steps ({iterations[-1].agent_steps} agent steps), "
        f"{iterations[-1].env_steps / training_seconds:.0f} env steps/s overall (sampling and learning).",
        "",
        "| iteration | env steps | episodes | mean episode return (sum over agents) | per agent | env steps/s |",
        "|---|---|---|---|---|---|",
    ]
    for it in iterations:
        lines.append(
            f"| {it.iteration} | {it.env_steps} | {it.episodes} | {it.episode_return_mean:.1f} | "
            f"{it.agent_return_mean:.1f} | {it.env_steps_per_s:.0f} |"
        )
    lines += [
        "",
        "The mean episode return is RLlib's moving mean over the last 100 training episodes (stochastic actions).",
        "",
        f"## Self-play evaluation: every vehicle driven by the policy ({len(seeds)} episode(s), seeds "
        f"{seeds[0]}..{seeds[-1]}, deterministic actions)",
        "",
        "Per episode the fraction of the vehicles that finish / collide / leave the road, and the mean return "
        "per vehicle; mean over the episodes [bootstrap 95 % interval over episodes].",
        "",
        "| finish rate | collision rate | off-road rate | return per vehicle |",
        "|---|---|---|---|",
        "| " + " | ".join(_fmt(*summary[k], rate=k.endswith("_rate")) for k in SELF_PLAY_METRICS) + " |",
        "",
        "## Ego evaluation: the policy drives `vehicle_0` among the default opponents (`gtpslam evaluate`)",
        "",
        summary_table(ego),
        "",
        f"Versions: gtpslam-env {gtpslam_env.__version__}, ray {ray.__version__}, torch {torch.__version__}, "
        f"gymnasium {gymnasium.__version__}, pettingzoo {pettingzoo.__version__}, numpy {np.__version__}.",
        "",
    ]
    return "\n".join(lines)


def write_outputs(
    out: Path,
    markdown: str,
    iterations: Sequence[Iteration],
    self_play: Sequence[AgentEpisode],
) -> list[Path]:
    """``results.md``, ``training.csv`` and ``evaluation.csv`` in ``out``, each written atomically."""
    paths = []
    for name, rows in (("training.csv", iterations), ("evaluation.csv", self_play)):
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=list(asdict(rows[0])))
        writer.writeheader()
        writer.writerows(asdict(r) for r in rows)
        paths.append(atomic_write_text(out / name, buffer.getvalue()))
    paths.append(atomic_write_text(out / "results.md", markdown))
    return paths


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Train, evaluate, print and (with ``--out``) write; returns the iterations, the self-play
    episodes, their summary and the ego evaluations."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    import ray
    import torch

    torch.set_num_threads(1)
    ray.init(
        num_cpus=max(args.workers, 1),  # one per env runner (the driver is no Ray task)
        include_dashboard=False,
        logging_level="ERROR",
        runtime_env={"env_vars": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}},
        ignore_reinit_error=True,
    )
    try:
        algo, iterations, training_seconds = train(args)
        try:
            module = algo.get_module(POLICY_ID)
            module.eval()
            probe = gtpslam_env.parallel_env(config=env_config(args))
            agent = probe.possible_agents[0]
            observation_space, action_space = probe.observation_space(agent), probe.action_space(agent)
            probe.close()
            act = greedy_policy(module, action_space)
            seeds = evaluation_seeds(args.eval_episodes, args.eval_seed)
            self_play = evaluate_self_play(act, env_config(args), seeds)
            ego = [
                evaluate(p, scenario=args.scenario, episodes=args.eval_episodes, seed=args.eval_seed)
                for p in (ego_policy(act, observation_space), "lane-keeping")
            ]
        finally:
            algo.stop()
    finally:
        ray.shutdown()
    summary = self_play_summary(self_play)
    print(
        f"self-play evaluation ({len(seeds)} episodes, every vehicle the policy): finish rate "
        f"{_fmt(*summary['finish_rate'], rate=True)}, collision rate {_fmt(*summary['collision_rate'], rate=True)}, "
        f"off-road rate {_fmt(*summary['off_road_rate'], rate=True)}, return per vehicle "
        f"{_fmt(*summary['return'], rate=False)}"
    )
    print("ego evaluation (vehicle_0 among the default opponents):")
    print(summary_table(ego))
    if args.out is not None:
        markdown = results_markdown(args, argv, iterations, training_seconds, self_play, ego)
        for path in write_outputs(args.out, markdown, iterations, self_play):
            print(f"wrote {path}")
    return {"iterations": iterations, "self_play": self_play, "summary": summary, "ego": ego}


if __name__ == "__main__":
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    main()
