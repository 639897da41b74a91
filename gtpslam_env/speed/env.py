"""Environment speed: steps per second of the four-vehicle ParallelEnv next to highway-env's
``highway-fast-v0``, measured in the same run.

    python -m gtpslam_env.speed.env [--episodes 20] [--highway-steps 300]

The ParallelEnv runs with sensors on and no rendering, every agent sending a zero yaw
rate; initial states are not perturbed so that all four vehicles drive the whole 1 km
(166 steps) and every step simulates four agents. Resets are included in the timing.
highway-fast-v0 runs with a continuous action (random actions), resets included.
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Sequence

import numpy as np

BENCH_CONFIG = {"initial_state_std": [0.0, 0.0, 0.0]}


def parallel_env_speed(episodes: int = 20, seed: int = 0) -> dict[str, float]:
    """Steps/s of the ParallelEnv and the mean time of one full episode (reset, 166 steps and its log)."""
    import gtpslam_env

    env = gtpslam_env.parallel_env(config=BENCH_CONFIG)
    zero = {agent: np.zeros(1, dtype=np.float32) for agent in env.possible_agents}
    env.reset(seed=seed)  # warm-up
    steps, agent_steps = 0, 0
    episode_times = []
    start = time.perf_counter()
    for episode in range(episodes):
        t0 = time.perf_counter()
        env.reset(seed=seed + episode)
        while env.agents:
            agent_steps += len(env.agents)
            env.step({agent: zero[agent] for agent in env.agents})
            steps += 1
        env.episode_log  # noqa: B018  (part of a full episode's cost)
        episode_times.append(time.perf_counter() - t0)
    elapsed = time.perf_counter() - start
    env.close()
    return {
        "steps": steps,
        "steps_per_s": steps / elapsed,
        "agent_steps_per_s": agent_steps / elapsed,
        "episode_s": float(np.mean(episode_times)),
        "episode_steps": steps / episodes,
        "dt": float(env.config["dt"]),
    }


def highway_fast_speed(steps: int = 300, seed: int = 0) -> dict[str, float]:
    """Steps/s of highway-env's ``highway-fast-v0`` with a continuous action (random actions)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-env's ids)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("highway-fast-v0", config={"action": {"type": "ContinuousAction"}})
        env.action_space.seed(seed)
        env.reset(seed=seed)
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
        elapsed = time.perf_counter() - start
        dt = 1.0 / env.unwrapped.config["policy_frequency"]
        env.close()
    return {"steps": steps, "steps_per_s": steps / elapsed, "action": "ContinuousAction", "dt": dt}


def main(argv: Sequence[str] | None = None) -> int:
    """Measure and print both environments' speed."""
    parser = argparse.ArgumentParser(prog="python -m gtpslam_env.speed.env", description=__doc__)
    parser.add_argument("--episodes", type=int, default=20, help="ParallelEnv episodes (default 20)")
    parser.add_argument("--highway-steps", type=int, default=300, help="highway-fast-v0 steps (default 300)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    ours = parallel_env_speed(args.episodes, args.seed)
    theirs = highway_fast_speed(args.highway_steps, args.seed)
    print("environment speed (one process, no rendering; resets included)")
    print(f"{'environment':<44} {'steps/s':>10}")
    print(
        f"{'gtpslam_env ParallelEnv (4 agents, sensors on)':<44} {ours['steps_per_s']:>10.0f}"
        f"   ({ours['agent_steps_per_s']:.0f} agent-steps/s, {ours['steps']} steps)"
    )
    print(f"{'highway-env highway-fast-v0 (' + theirs['action'] + ')':<44} {theirs['steps_per_s']:>10.0f}")
    print(
        f"full 1 km episode ({ours['episode_steps']:.0f} steps, reset and log included): "
        f"{ours['episode_s'] * 1e3:.1f} ms"
    )
    print(f"ratio: {ours['steps_per_s'] / theirs['steps_per_s']:.1f}x highway-fast-v0 steps/s")
    print(
        f"(a step is {ours['dt']:g} s of driving here and {theirs['dt']:g} s in highway-fast-v0: "
        f"{ours['steps_per_s'] * ours['dt']:.0f} vs {theirs['steps_per_s'] * theirs['dt']:.0f} simulated s per wall s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
