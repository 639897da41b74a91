"""The ``gtpslam`` command line.

Subcommands are registered in :data:`COMMANDS` (:func:`register`): each has a help line,
a function adding its arguments to its sub-parser and a function running it (returning
the exit code). ``gtpslam episode`` runs one seeded episode of the four-vehicle env.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Command:
    """A subcommand: ``add_arguments(parser)`` then ``run(args) -> exit code``."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


COMMANDS: dict[str, Command] = {}


def register(name: str, help: str, add_arguments: Callable, run: Callable) -> None:
    """Add (or replace) the subcommand ``name``."""
    COMMANDS[name] = Command(help, add_arguments, run)


def config_argument(value: str) -> dict[str, Any]:
    """``--config``: a JSON object, or the path of a JSON file holding one."""
    path = Path(value)
    try:
        text = path.read_text() if path.is_file() else value
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot read {value!r}: {exc}") from exc
    try:
        config = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"{value!r} is neither a JSON file nor a JSON object: {exc}") from exc
    if not isinstance(config, dict):
        raise argparse.ArgumentTypeError(f'{value!r} is not a JSON object: expected {{"key": value, ...}}')
    return config


def build_parser() -> argparse.ArgumentParser:
    """The parser with one sub-parser per registered command."""
    parser = argparse.ArgumentParser(prog="gtpslam", description="The GTP-SLAM highway benchmark.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, command in COMMANDS.items():
        p = sub.add_parser(name, help=command.help, description=command.help)
        command.add_arguments(p)
        p.set_defaults(run=command.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``gtpslam`` console script."""
    from gtpslam_env.config import ConfigError

    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except ConfigError as exc:
        print(f"gtpslam {args.command}: error: {exc}", file=sys.stderr)
        return 2


# --- gtpslam episode ------------------------------------------------------------------


def _episode_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="the episode's seed (default 0)")
    p.add_argument("--config", type=config_argument, default=None, help="config overrides: JSON object or JSON file")
    p.add_argument("--save", metavar="LOG.npz", type=Path, help="save the episode log here")
    p.add_argument("--render", metavar="PNG", type=Path, help="save the last frame as a PNG image")
    p.add_argument("--video", metavar="DIR", type=Path, help="record the ego's episode as a video in DIR")


def lane_changes(y: np.ndarray, centers: np.ndarray, start_lane: int, settle: float = 1.0) -> int:
    """Lane changes along lateral positions ``y``: arrivals within ``settle`` [m] of another lane's centre."""
    lane, count = int(start_lane), 0
    for value in y.tolist():
        near = np.flatnonzero(np.abs(centers - value) < settle)
        if near.size and int(near[0]) != lane:
            lane, count = int(near[0]), count + 1
    return count


def closest_approach(states: np.ndarray, finish_steps: np.ndarray) -> tuple[float, int, int, int]:
    """Smallest distance between two vehicles while both drove: ``(d, i, j, step)``."""
    best = (float("inf"), -1, -1, -1)
    last = states.shape[1] - 1
    for i in range(states.shape[0]):
        for j in range(i + 1, states.shape[0]):
            end = min(
                last if finish_steps[i] < 0 else finish_steps[i], last if finish_steps[j] < 0 else finish_steps[j]
            )
            d = np.hypot(*(states[i, : end + 1, :2] - states[j, : end + 1, :2]).T)
            k = int(np.argmin(d))
            if d[k] < best[0]:
                best = (float(d[k]), i, j, k)
    return best


def run_episode(args: argparse.Namespace) -> int:
    import gtpslam_env
    import gtpslam_env.envs.parallel  # noqa: F401  (import highway-env before the clock starts)
    from gtpslam_env.opponents import make_opponent

    started = time.perf_counter()
    env = gtpslam_env.parallel_env(config=args.config, render_mode="rgb_array" if args.render else None)
    cfg = env.config
    observations, _ = env.reset(seed=args.seed)
    drivers = {
        agent: make_opponent(cfg["opponent"], env.scenario, i, **cfg["opponent_options"])
        for i, agent in enumerate(env.possible_agents)
    }
    returns = dict.fromkeys(env.possible_agents, 0.0)
    ended: dict[str, str] = {}
    while env.agents:
        k = env.world.k
        actions = {agent: drivers[agent](observations[agent], k) for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
        for agent, reward in rewards.items():
            returns[agent] += reward
            if terminations[agent]:
                why = "collision" if infos[agent]["collision"] else "off road"
                ended[agent] = f"terminated ({why}) at step {infos[agent]['step']}"
            elif truncations[agent]:
                ended[agent] = f"truncated at step {infos[agent]['step']}"
    frame = env.render() if args.render else None
    log = env.episode_log
    finish = env.world.finish_steps.copy()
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
        done = lane_changes(log.states[i, :, 1], sc.lane_centers, int(sc.lane_plan[i, 0]))
        print(f"{agent:<10} {returns[agent]:>12.2f} {f'{done}/{asked}':>13}  {ended.get(agent, '-')}")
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

        args.render.parent.mkdir(parents=True, exist_ok=True)
        matplotlib.image.imsave(args.render, frame)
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
    from gtpslam_env.opponents import make_opponent

    prefix = f"gtpslam-episode-seed{seed}"
    env = gym.make("gtpslam_env/Highway-v0", config=config, render_mode="rgb_array")
    env = RecordVideo(env, video_folder=str(folder), episode_trigger=lambda _: True, name_prefix=prefix)
    observation, _ = env.reset(seed=seed)
    cfg = env.unwrapped.env_config
    ego = make_opponent(cfg["opponent"], env.unwrapped.scenario, 0, **cfg["opponent_options"])
    done, k = False, 0
    while not done:
        observation, _, terminated, truncated, info = env.step(ego(observation, k))
        done, k = terminated or truncated, info["step"]
    env.close()
    return folder / f"{prefix}-episode-0.mp4"


register("episode", "run one seeded episode and print its summary", _episode_arguments, run_episode)


if __name__ == "__main__":
    sys.exit(main())
