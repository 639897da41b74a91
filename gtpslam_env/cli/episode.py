"""``gtpslam episode``: run one seeded episode of the four-vehicle env and print its summary."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env.cli import config_argument, register


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="the episode's seed (default 0)")
    p.add_argument("--config", type=config_argument, default=None, help="config overrides: JSON object or JSON file")
    p.add_argument("--save", metavar="LOG.npz", type=Path, help="save the episode log here")
    p.add_argument("--render", metavar="PNG", type=Path, help="save the last frame as a PNG image")
    p.add_argument("--video", metavar="DIR", type=Path, help="record the ego's episode as a video in DIR")


def run(args: argparse.Namespace) -> int:
    import gtpslam_env
    import gtpslam_env.envs.parallel  # noqa: F401  (import highway-env before the clock starts)
    from gtpslam_env.metrics import closest_approach, lane_changes
    from gtpslam_env.opponents import act, make_opponent

    started = time.perf_counter()
    env = gtpslam_env.parallel_env(config=args.config, render_mode="rgb_array" if args.render else None)
    cfg = env.config
    observations, _ = env.reset(seed=args.seed)
    drivers = {
        agent: make_opponent(cfg["opponent"], env.scenario, i, **cfg["opponent_options"])
        for i, agent in enumerate(env.possible_agents)
    }
    episode_returns = dict.fromkeys(env.possible_agents, 0.0)
    ended: dict[str, str] = {}
    while env.agents:
        k, states = env.sim.k, env.sim.states  # the world states, for drivers with uses_world_state
        actions = {agent: act(drivers[agent], observations[agent], k, states) for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
        for agent, reward in rewards.items():
            episode_returns[agent] += reward
            if terminations[agent]:
                why = "collision" if infos[agent]["collision"] else "off road"
                ended[agent] = f"terminated ({why}) at step {infos[agent]['step']}"
            elif truncations[agent]:
                ended[agent] = f"truncated at step {infos[agent]['step']}"
    frame = env.render() if args.render else None
    log = env.episode_log
    finish = env.sim.finish_steps.copy()
    env.close()
    wall = time.perf_counter() - started

    sc = env.scenario
    observer = int(cfg["observer"])
    lm, rel = log.landmark_returns, log.relative_returns
    print(
        f"gtpslam episode: seed {args.seed}, opponent policy {cfg['opponent']!r}, "
        f"{log.steps} steps, wall time {wall:.3f} s"
    )
    print(f"{'vehicle':<10} {'return':>12} {'lane changes':>13}  end")
    for i, agent in enumerate(env.possible_agents):
        asked = int(np.count_nonzero(np.diff(sc.lane_plan[i, : log.steps + 1]) != 0))
        done = lane_changes(sc.road.frenet(log.states[i])[1], sc.lane_centers, int(sc.lane_plan[i, 0]))
        print(f"{agent:<10} {episode_returns[agent]:>12.2f} {f'{done}/{asked}':>13}  {ended.get(agent, '-')}")
    if log.n_vehicles > 1:
        d, i, j, k = closest_approach(log.states, finish)
        print(f"closest approach: {d:.2f} m (vehicle_{i} and vehicle_{j} at step {k})")
    print(
        f"landmark returns: {len(lm)} (observer vehicle_{observer}: {int(np.count_nonzero(lm.observer == observer))}); "
        f"inter-vehicle returns: {len(rel)} (observer: {int(np.count_nonzero(rel.observer == observer))})"
    )
    if args.save:
        print(f"saved log: {log.save(args.save)}")
    if args.render:
        import matplotlib.image

        from gtpslam_env.atomic import atomic_open

        with atomic_open(args.render, "wb") as fh:
            matplotlib.image.imsave(fh, frame, format=args.render.suffix.lstrip(".") or "png")
        print(f"saved frame: {args.render}")
    if args.video:
        print(f"saved video: {record_video(args.config, args.seed, args.video)}")
    return 0


def record_video(config: dict[str, Any] | None, seed: int, folder: Path) -> Path:
    """Record one episode of the single-agent env (the ego driven by the configured
    opponent policy too) with Gymnasium's ``RecordVideo``; returns the video's path."""
    import gymnasium as gym
    from gymnasium.wrappers import RecordVideo

    import gtpslam_env  # noqa: F401  (registers the env id)
    from gtpslam_env.opponents import act, make_opponent

    prefix = f"gtpslam-episode-seed{seed}"
    env = gym.make("gtpslam_env/Highway-v0", config=config, render_mode="rgb_array")
    env = RecordVideo(env, video_folder=str(folder), episode_trigger=lambda _: True, name_prefix=prefix)
    observation, _ = env.reset(seed=seed)
    cfg = env.unwrapped.env_config
    ego = make_opponent(cfg["opponent"], env.unwrapped.scenario, 0, **cfg["opponent_options"])
    done, k = False, 0
    while not done:
        observation, _, terminated, truncated, info = env.step(act(ego, observation, k, env.unwrapped.states))
        done, k = terminated or truncated, info["step"]
    env.close()
    return folder / f"{prefix}-episode-0.mp4"


register("episode", "run one seeded episode and print its summary", add_arguments, run)
