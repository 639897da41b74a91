"""CleanRL-style PPO (PyTorch) on the natively batched env, against ``examples/train_ppo.py`` in the same run.

The environment is ``gym.make_vec("gtpslam_env/Highway-v0", num_envs=B, vectorization_mode="vector_entry_point")``
with the default config (default opponents) except ``observation="flat"`` (the same information as the ``Dict``
in one float32 vector): ``B`` worlds stepped in one array call, autoreset ``NEXT_STEP`` (the step after an
episode's end is the reset step; its transition is left out of the updates, and a truncated episode is
bootstrapped from the value of its last observation). PPO is the CleanRL ``ppo_continuous_action`` recipe:
separate 64-64 tanh actor and critic, a state-independent Gaussian (initial log std ``--log-std-init``) whose
action in ``[-1, 1]`` is mapped onto the yaw-rate bound, GAE, clipped surrogate, the observation as the env gives it
(already scaled to about [-1, 1] by fixed constants, ``config["normalize_observation"]``, the default), rewards
scaled by a running estimate of the return's spread (as SB3's ``VecNormalize`` does), one process, one torch thread.

Evaluation: the trained policy (mean action) drives the evaluation episodes (seeds ``--eval-seed``,
``--eval-seed`` + 1, ...) on the batched env, one world per seed: world ``i`` makes exactly the single env's
transitions of its seed (tested), so these are the single env's episodes. *Finished*: truncated at the horizon,
not terminated by a collision or by leaving the road.

``--baseline`` also trains ``examples/train_ppo.py``'s SB3 PPO on the single env for ``--baseline-timesteps``
on the same seed, in the same process, and evaluates it on the same seeds, so the table compares both wall
times and finish rates measured in one run. Writes ``results.md``, ``results.csv`` and ``training.csv`` into
``--out`` (atomically). Needs torch (and, for ``--baseline``, the ``rl`` extra). Example::

    python examples/train_ppo_vec.py --timesteps 100000 --seed 0 --baseline --out examples/ppo_vec
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import io
import shlex
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import gtpslam_env
from gtpslam_env.atomic import atomic_open, atomic_write_text

ENV_ID = "gtpslam_env/Highway-v0"
CONFIG = {"observation": "flat"}


@dataclass(frozen=True)
class Episode:
    """One episode's outcome."""

    episode_return: float
    length: int
    finished: bool
    collision: bool = False
    off_road: bool = False


@dataclass(frozen=True)
class Run:
    """A trained policy and what its training saw."""

    name: str
    seed: int
    timesteps: int
    seconds: float  # wall-clock time of training (environment and updates)
    cpu_seconds: float
    steps: np.ndarray  # training step at the end of each training episode
    episodes: list[Episode]
    evaluation: list[Episode]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--timesteps", type=int, default=100_000, help="training environment steps (all worlds)")
    p.add_argument("--seed", type=int, default=0, help="training seed (worlds: seed·10⁶ + i)")
    p.add_argument("--num-envs", type=int, default=32, help="worlds B of the batched env")
    p.add_argument("--num-steps", type=int, default=64, help="rollout length per world and update")
    p.add_argument("--minibatches", type=int, default=8, help="minibatches per epoch")
    p.add_argument("--update-epochs", type=int, default=10)
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--clip-coef", type=float, default=0.2)
    p.add_argument("--ent-coef", type=float, default=0.0)
    p.add_argument("--vf-coef", type=float, default=0.5)
    p.add_argument("--max-grad-norm", type=float, default=0.5)
    p.add_argument("--log-std-init", type=float, default=-1.0, help="initial log std of the Gaussian policy")
    p.add_argument("--eval-episodes", type=int, default=20, help="evaluation episodes (one world each)")
    p.add_argument("--eval-seed", type=int, default=10_000, help="seed of the first evaluation episode")
    p.add_argument("--baseline", action="store_true", help="also train and evaluate examples/train_ppo.py's SB3 PPO")
    p.add_argument("--baseline-timesteps", type=int, default=100_000, help="SB3 PPO training steps")
    p.add_argument("--out", type=Path, default=Path("examples/ppo_vec"), help="output directory")
    args = p.parse_args(argv)
    for name in ("timesteps", "num_envs", "num_steps", "minibatches", "update_epochs", "eval_episodes"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} = {getattr(args, name)}: expected a positive integer")
    if args.baseline and args.baseline_timesteps < 1:
        p.error(f"--baseline-timesteps = {args.baseline_timesteps}: expected a positive integer")
    if (args.num_envs * args.num_steps) % args.minibatches:
        p.error(f"--minibatches {args.minibatches} must divide num_envs × num_steps = {args.num_envs * args.num_steps}")
    return args


def make_env(num_envs: int, **kwargs: Any) -> gym.vector.VectorEnv:
    return gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", config=CONFIG, **kwargs)


class RunningMeanStd:
    """Running mean and variance over a batch axis (Chan et al.'s parallel update, as SB3's)."""

    def __init__(self, shape: tuple[int, ...] = ()) -> None:
        self.mean, self.var, self.count = np.zeros(shape), np.ones(shape), 1e-4

    def update(self, x: np.ndarray) -> None:
        mean, var, count = x.mean(axis=0), x.var(axis=0), x.shape[0]
        delta, total = mean - self.mean, self.count + count
        self.mean = self.mean + delta * count / total
        self.var = (self.var * self.count + var * count + delta**2 * self.count * count / total) / total
        self.count = total


def build_agent(obs_dim: int, log_std_init: float):
    import torch
    from torch import nn

    def layer(n_in: int, n_out: int, std: float = np.sqrt(2)) -> nn.Linear:
        linear = nn.Linear(n_in, n_out)
        nn.init.orthogonal_(linear.weight, std)
        nn.init.constant_(linear.bias, 0.0)
        return linear

    class Agent(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.critic = nn.Sequential(layer(obs_dim, 64), nn.Tanh(), layer(64, 64), nn.Tanh(), layer(64, 1, 1.0))
            self.actor = nn.Sequential(layer(obs_dim, 64), nn.Tanh(), layer(64, 64), nn.Tanh(), layer(64, 1, 0.01))
            self.log_std = nn.Parameter(torch.full((1, 1), float(log_std_init)))

        def value(self, x):
            return self.critic(x)[:, 0]

        def policy(self, x, action=None):
            mean = self.actor(x)
            dist = torch.distributions.Normal(mean, self.log_std.expand_as(mean).exp())
            if action is None:
                action = dist.sample()
            return action, dist.log_prob(action).sum(1), dist.entropy().sum(1), self.critic(x)[:, 0]

    return Agent()


def train(args: argparse.Namespace) -> tuple[Any, Run]:
    """Train PPO on the batched env for ``args.timesteps`` steps; returns the agent and the run (without its
    evaluation)."""
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    b, t_len = args.num_envs, args.num_steps
    envs = make_env(b)
    bound = float(envs.single_action_space.high[0])
    obs_dim = envs.single_observation_space.shape[0]
    agent = build_agent(obs_dim, args.log_std_init)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    ret_rms = RunningMeanStd()
    returns_now = np.zeros(b)

    obs_buf = np.zeros((t_len + 1, b, obs_dim), dtype=np.float32)
    act_buf = np.zeros((t_len, b, 1), dtype=np.float32)
    logp_buf = np.zeros((t_len, b), dtype=np.float32)
    rew_buf = np.zeros((t_len, b))
    term_buf = np.zeros((t_len, b), dtype=bool)
    done_buf = np.zeros((t_len, b), dtype=bool)
    valid_buf = np.zeros((t_len, b), dtype=bool)
    steps_at_end: list[int] = []
    episodes: list[Episode] = []
    ep_return, ep_length = np.zeros(b), np.zeros(b, dtype=np.int64)

    wall, cpu = time.perf_counter(), time.process_time()
    raw, _ = envs.reset(seed=args.seed * 1_000_000)
    autoreset = np.zeros(b, dtype=bool)
    global_step = 0
    while global_step < args.timesteps:  # environment steps, reset steps not counted
        lr = args.learning_rate * (1.0 - global_step / args.timesteps)
        for group in optimizer.param_groups:
            group["lr"] = lr
        for t in range(t_len):
            obs_buf[t] = raw
            valid_buf[t] = ~autoreset
            with torch.no_grad():
                action, logp, _, _ = agent.policy(torch.from_numpy(obs_buf[t]))
            action = action.numpy()
            act_buf[t], logp_buf[t] = action, logp.numpy()
            raw, reward, terminated, truncated, infos = envs.step(np.clip(action, -1.0, 1.0) * bound)
            done = terminated | truncated
            returns_now = returns_now * args.gamma + reward
            ret_rms.update(returns_now[~autoreset])
            returns_now[done | autoreset] = 0.0
            rew_buf[t] = np.clip(reward / np.sqrt(ret_rms.var + 1e-8), -10.0, 10.0)
            term_buf[t], done_buf[t] = terminated, done
            stepped = ~autoreset
            ep_return[stepped] += reward[stepped]
            ep_length[stepped] += 1
            global_step += int(stepped.sum())
            for i in np.flatnonzero(done).tolist():
                episodes.append(
                    Episode(
                        float(ep_return[i]),
                        int(ep_length[i]),
                        bool(truncated[i] and not terminated[i]),
                        bool(infos["collision"][i]),
                        bool(infos["off_road"][i]),
                    )
                )
                steps_at_end.append(global_step)
            ep_return[done], ep_length[done] = 0.0, 0
            autoreset = done
        obs_buf[t_len] = raw
        with torch.no_grad():
            values = agent.value(torch.from_numpy(obs_buf.reshape(-1, obs_dim))).numpy().reshape(t_len + 1, b)
        # GAE over valid transitions: a done step bootstraps from its last observation (truncation) or 0
        # (termination) and cuts the trace; the reset step after it is left out of the loss.
        advantages = np.zeros((t_len, b))
        last = np.zeros(b)
        for t in reversed(range(t_len)):
            delta = rew_buf[t] + args.gamma * values[t + 1] * ~term_buf[t] - values[t]
            last = delta + args.gamma * args.gae_lambda * ~done_buf[t] * last
            last = np.where(valid_buf[t], last, 0.0)
            advantages[t] = last
        targets = advantages + values[:t_len]
        mask = valid_buf.reshape(-1)
        flat_obs = torch.from_numpy(obs_buf[:t_len].reshape(-1, obs_dim)[mask])
        flat_act = torch.from_numpy(act_buf.reshape(-1, 1)[mask])
        flat_logp = torch.from_numpy(logp_buf.reshape(-1)[mask])
        flat_adv = torch.from_numpy(advantages.reshape(-1)[mask].astype(np.float32))
        flat_ret = torch.from_numpy(targets.reshape(-1)[mask].astype(np.float32))
        n = int(mask.sum())
        size = max(1, n // args.minibatches)
        for _ in range(args.update_epochs):
            order = rng.permutation(n)
            for start in range(0, n - size + 1, size):
                mb = torch.from_numpy(order[start : start + size])
                _, logp, entropy, value = agent.policy(flat_obs[mb], flat_act[mb])
                ratio = (logp - flat_logp[mb]).exp()
                adv = flat_adv[mb]
                adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                pg_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean()
                v_loss = 0.5 * ((value - flat_ret[mb]) ** 2).mean()
                loss = pg_loss - args.ent_coef * entropy.mean() + args.vf_coef * v_loss
                optimizer.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    envs.close()
    run = Run(
        "PPO, batched env (this script)", args.seed, global_step, wall, cpu, np.asarray(steps_at_end), episodes, []
    )
    return agent, run


def evaluate(agent: Any, args: argparse.Namespace) -> list[Episode]:
    """The policy's mean action on ``args.eval_episodes`` worlds seeded ``args.eval_seed + i``, first episode each."""
    import torch

    b = args.eval_episodes
    envs = make_env(b)  # NEXT_STEP autoreset: a world that finished restarts and is ignored
    bound = float(envs.single_action_space.high[0])
    raw, _ = envs.reset(seed=args.eval_seed)
    running = np.ones(b, dtype=bool)
    total, length = np.zeros(b), np.zeros(b, dtype=np.int64)
    out: list[Episode | None] = [None] * b
    while running.any():
        with torch.no_grad():
            action = agent.actor(torch.from_numpy(np.asarray(raw, dtype=np.float32))).numpy()
        raw, reward, terminated, truncated, infos = envs.step(np.clip(action, -1.0, 1.0) * bound)
        total[running] += reward[running]
        length[running] += 1
        for i in np.flatnonzero(running & (terminated | truncated)).tolist():
            out[i] = Episode(
                float(total[i]),
                int(length[i]),
                bool(truncated[i] and not terminated[i]),
                bool(infos["collision"][i]),
                bool(infos["off_road"][i]),
            )
            running[i] = False
    envs.close()
    return [e for e in out if e is not None]


def baseline(args: argparse.Namespace) -> Run:
    """``examples/train_ppo.py``'s SB3 PPO on the single env, same seed, evaluated on the same seeds."""
    path = Path(__file__).resolve().parent / "train_ppo.py"
    spec = importlib.util.spec_from_file_location("train_ppo", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["train_ppo"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    sb3_args = module.parse_args(
        ["--timesteps", str(args.baseline_timesteps), "--seeds", str(args.seed), "--eval-seed", str(args.eval_seed),
         "--eval-episodes", str(args.eval_episodes)]
    )  # fmt: skip
    run = module.train(args.seed, sb3_args)
    evaluation = module.evaluate(module.ppo_policy(run), sb3_args)
    convert = [Episode(e.episode_return, e.length, e.finished, e.collision, e.off_road) for e in evaluation]
    trained = [Episode(e.episode_return, e.length, e.finished, e.collision, e.off_road) for e in run.episodes]
    return Run(
        "SB3 PPO, single env (examples/train_ppo.py)",
        args.seed,
        args.baseline_timesteps,
        run.seconds,
        run.cpu_seconds,
        run.steps,
        trained,
        convert,
    )


def summary(run: Run) -> dict[str, Any]:
    returns = np.array([e.episode_return for e in run.evaluation])
    return {
        "policy": run.name,
        "training_seed": run.seed,
        "timesteps": run.timesteps,
        "train_wall_s": round(run.seconds, 2),
        "train_cpu_s": round(run.cpu_seconds, 2),
        "episodes": len(run.evaluation),
        "return_mean": float(returns.mean()),
        "return_std": float(returns.std()),
        "finish_rate": float(np.mean([e.finished for e in run.evaluation])),
        "collisions": sum(e.collision for e in run.evaluation),
        "off_road": sum(e.off_road for e in run.evaluation),
    }


def write_outputs(rows: list[dict[str, Any]], runs: list[Run], args: argparse.Namespace, argv: Sequence[str]) -> None:
    import torch

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    with atomic_open(out / "results.csv", "w") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    with atomic_open(out / "training.csv", "w") as fh:
        w = csv.writer(fh)
        w.writerow(["policy", "step", "return", "length", "finished", "collision", "off_road"])
        for run in runs:
            for step, e in zip(run.steps.tolist(), run.episodes, strict=True):
                w.writerow([run.name, step, f"{e.episode_return:.6g}", e.length, int(e.finished), int(e.collision),
                            int(e.off_road)])  # fmt: skip
    text = io.StringIO()
    text.write(f"# PPO on the batched `{ENV_ID}` (`gym.make_vec`, `vector_entry_point`)\n\n")
    text.write("Command (from the repository root):\n\n```\n")
    text.write("python examples/train_ppo_vec.py " + " ".join(shlex.quote(a) for a in argv) + "\n```\n\n")
    text.write(
        f"This script: {args.num_envs} worlds × {args.num_steps} steps per update, {args.update_epochs} epochs of "
        f"{args.minibatches} minibatches, one process, one torch thread. Evaluation: {args.eval_episodes} episodes, "
        f"seeds {args.eval_seed}..{args.eval_seed + args.eval_episodes - 1}, deterministic actions, the same seeds "
        "for every policy. *Finished*: truncated at the horizon, not terminated.\n\n"
    )
    text.write("| policy | seed | training steps | training wall [s] | CPU [s] | return (mean ± std) | finish rate |")
    text.write(" collisions | off road |\n|---|---|---|---|---|---|---|---|---|\n")
    for r in rows:
        text.write(
            f"| {r['policy']} | {r['training_seed']} | {r['timesteps']} | {r['train_wall_s']:.1f} | "
            f"{r['train_cpu_s']:.1f} | {r['return_mean']:.1f} ± {r['return_std']:.1f} | {r['finish_rate']:.0%} | "
            f"{r['collisions']} | {r['off_road']} |\n"
        )
    if len(rows) > 1:
        text.write(
            f"\nWall-time ratio (baseline / this script): {rows[1]['train_wall_s'] / rows[0]['train_wall_s']:.1f}×\n"
        )
    text.write(
        f"\nVersions: gtpslam-env {gtpslam_env.__version__}, torch {torch.__version__}, gymnasium {gym.__version__}, "
        f"numpy {np.__version__}.\n"
    )
    atomic_write_text(out / "results.md", text.getvalue())


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Train (and with ``--baseline`` the SB3 baseline), evaluate and write the outputs; returns the table's rows."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    agent, run = train(args)
    run = Run(run.name, run.seed, run.timesteps, run.seconds, run.cpu_seconds, run.steps, run.episodes,
              evaluate(agent, args))  # fmt: skip
    runs = [run]
    print(f"{run.name}: {run.timesteps} steps in {run.seconds:.1f} s ({run.timesteps / run.seconds:.0f} steps/s)")
    if args.baseline:
        runs.append(baseline(args))
        print(f"{runs[1].name}: {runs[1].timesteps} steps in {runs[1].seconds:.1f} s")
    rows = [summary(r) for r in runs]
    write_outputs(rows, runs, args, argv)
    for r in rows:
        print(
            f"{r['policy']}: return {r['return_mean']:.1f} ± {r['return_std']:.1f}, finished {r['finish_rate']:.0%}, "
            f"training {r['train_wall_s']:.1f} s"
        )
    return rows


if __name__ == "__main__":
    main()
