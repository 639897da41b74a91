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
        k = env.sim.k
        states = env.sim.states  # for drivers with uses_world_state (the Gymnasium env's protocol)
        actions = {
            agent: drivers[agent](observations[agent], k, states)
            if getattr(drivers[agent], "uses_world_state", False)
            else drivers[agent](observations[agent], k)
            for agent in env.agents
        }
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
    from gtpslam_env.opponents import make_opponent

    prefix = f"gtpslam-episode-seed{seed}"
    env = gym.make("gtpslam_env/Highway-v0", config=config, render_mode="rgb_array")
    env = RecordVideo(env, video_folder=str(folder), episode_trigger=lambda _: True, name_prefix=prefix)
    observation, _ = env.reset(seed=seed)
    cfg = env.unwrapped.env_config
    ego = make_opponent(cfg["opponent"], env.unwrapped.scenario, 0, **cfg["opponent_options"])
    done, k = False, 0
    while not done:
        if getattr(ego, "uses_world_state", False):
            action = ego(observation, k, env.unwrapped.states)
        else:
            action = ego(observation, k)
        observation, _, terminated, truncated, info = env.step(action)
        done, k = terminated or truncated, info["step"]
    env.close()
    return folder / f"{prefix}-episode-0.mp4"


register("episode", "run one seeded episode and print its summary", _episode_arguments, run_episode)


# --- gtpslam estimate -----------------------------------------------------------------


def _estimate_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, help="an episode log (.npz) from `gtpslam episode --save` or EpisodeLog.save")
    p.add_argument(
        "--estimator",
        default="gtp-slam",
        help="a registered estimator, with options as name:key=value,... (default gtp-slam)",
    )
    p.add_argument("--plot", type=Path, help="save truth against estimate to this image (png, svg, pdf)")
    p.add_argument("--json", action="store_true", help="print the metrics and diagnostics as JSON")


def run_estimate(args: argparse.Namespace) -> int:
    import estimators
    from gtpslam_env.log import EpisodeLog, LogFormatError
    from gtpslam_env.metrics import rmse

    try:
        log = EpisodeLog.load(args.log)
    except FileNotFoundError:
        print(f"gtpslam estimate: error: no such file: {args.log}", file=sys.stderr)
        return 2
    except LogFormatError as exc:
        print(f"gtpslam estimate: error: {exc}", file=sys.stderr)
        return 2
    from gtpslam_env.benchmark.experiment import online_cells, online_estimator_names

    online = None
    try:
        name, options = estimators.parse_spec(args.estimator)
        if name in online_estimator_names():  # replayed step by step: the final estimate, plus the filtered one
            run = estimators.run_online(name, log, **options)
            estimate, online = run.estimate, online_cells(run, log)
        else:
            estimate = estimators.make(name, **options).estimate(log.problem())
    except estimators.EstimatorError as exc:
        print(f"gtpslam estimate: error: {exc}", file=sys.stderr)
        return 2
    metrics = rmse(estimate, log)
    d = estimate.diagnostics
    report = {
        "estimator": args.estimator,
        "metrics": metrics,
        "diagnostics": {
            "converged": d.converged,
            "wall_time": d.wall_time,
            "lm_iterations": d.lm_iterations,
            "ibr_rounds": d.ibr_rounds,
            "potential": d.potential,
            **{k: v for k, v in d.extra.items() if k != "potentials"},
        },
    }
    if online is not None:
        report["online"] = online
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print(
            f"{args.estimator} on {args.log} (seed {log.seed}, noise σ = {log.config['noise_std']}, {log.steps} steps)"
        )
        print(f"  vehicle position RMSE  {metrics['position']:.4f} m  (ego {metrics['ego_position']:.4f} m)")
        print("  per vehicle            " + "  ".join(f"{v:.4f}" for v in metrics["vehicle_position"]))
        print(f"  heading RMSE           {metrics['heading']:.5f} rad")
        print(f"  landmark RMSE          {metrics['landmark']:.4f} m  ({metrics['landmarks_measured']} measured)")
        print(
            f"  converged {d.converged}, {d.lm_iterations} LM iterations, {d.ibr_rounds} IBR rounds, "
            f"{d.wall_time:.3f} s"
        )
        for key in ("potential_gap", "nash_gap"):
            if key in d.extra:
                print(f"  {key} {d.extra[key]:.3g}")
        if online is not None:
            print(
                f"  online: filtered vehicle RMSE {online['filtered_position']:.4f} m "
                f"(ego {online['filtered_ego_position']:.4f} m), update latency median "
                f"{1e3 * online['latency_median']:.2f} ms, p95 {1e3 * online['latency_p95']:.2f} ms, "
                f"{int(online['failed_updates'])} updates did not converge"
            )
    if args.plot:
        from gtpslam_env.plotting import plot_estimate

        title = f"{args.estimator}: vehicle RMSE {metrics['position']:.3f} m, landmark RMSE {metrics['landmark']:.3f} m"
        print(f"  plot: {plot_estimate(estimate, log, args.plot, title=title)}")
    return 0


register("estimate", "run an estimator on an episode log and print its RMSE", _estimate_arguments, run_estimate)


# --- gtpslam export -------------------------------------------------------------------


def _export_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", type=Path, help="an episode log (.npz) from `gtpslam episode --save` or EpisodeLog.save")
    p.add_argument(
        "--estimator",
        default="gtp-slam",
        help="a registered estimator, with options as name:key=value,... (default gtp-slam)",
    )
    p.add_argument("--format", default="tum", help="the file format (default tum; the only one so far)")
    p.add_argument("--out", type=Path, required=True, help="the folder to write (created if missing)")


def run_export(args: argparse.Namespace) -> int:
    import estimators
    from gtpslam_env.export import FORMATS, ExportError, export
    from gtpslam_env.log import EpisodeLog, LogFormatError
    from gtpslam_env.metrics import rmse, rpe

    def fail(message: str) -> int:
        print(f"gtpslam export: error: {message}", file=sys.stderr)
        return 2

    if args.format not in FORMATS:  # before the estimator runs
        return fail(f"unknown format {args.format!r}: expected one of {', '.join(FORMATS)}")
    try:
        log = EpisodeLog.load(args.log)
    except FileNotFoundError:
        return fail(f"no such file: {args.log}")
    except LogFormatError as exc:
        return fail(str(exc))
    try:
        name, options = estimators.parse_spec(args.estimator)
        estimate = estimators.make(name, **options).estimate(log.problem())
    except estimators.EstimatorError as exc:
        return fail(str(exc))
    try:
        written = export(estimate, log, args.out, format=args.format)
    except ExportError as exc:
        return fail(str(exc))
    except OSError as exc:
        return fail(f"cannot write {args.out}: {exc}")
    absolute, relative = rmse(estimate, log), rpe(estimate, log)
    print(f"{args.estimator} on {args.log} (seed {log.seed}, {log.steps} steps): {args.format} files in {args.out}")
    for i, (truth, est) in enumerate(zip(written.truth, written.estimate, strict=True)):
        print(f"  vehicle_{i}: {truth.name}, {est.name} (steps 0..{int(log.finish_steps[i])})")
    print(f"  {written.landmarks.name}: {absolute['landmarks_measured']} landmarks")
    print(
        f"  position RMSE {absolute['position']:.4f} m (steps k >= 1), "
        f"RPE (delta 1) {relative['position']:.4f} m, {relative['heading']:.5f} rad"
    )
    print(f"  e.g. evo_ape tum {written.truth[0]} {written.estimate[0]}")
    return 0


register(
    "export",
    "run an estimator on an episode log and write truth and estimate as files for evo (TUM)",
    _export_arguments,
    run_export,
)


# --- gtpslam benchmark ----------------------------------------------------------------

DRIVER_VARIATION = {"driver_lane_offset_std": 0.3, "driver_weight_std": 0.2}


def _benchmark_arguments(p: argparse.ArgumentParser) -> None:
    import math

    from gtpslam_env.benchmark import DEFAULT_ESTIMATORS, DRIVERS, PRESETS, SPARSE_SENSING

    p.add_argument(
        "--preset",
        choices=list(PRESETS),
        default="quick",
        help="quick (default, ~2 min), paper (20 levels x 50 runs), sparse (the paper's levels and runs, "
        f"inter-vehicle returns only within {SPARSE_SENSING['vehicle_sensing_range']:g} m and a "
        f"{math.degrees(SPARSE_SENSING['vehicle_field_of_view']):.0f}° field of view) or matched (the ego "
        "alone in a world bundle adjustment models exactly, with covariances: the consistency check); "
        "--config, --driver-variation, --known-initial-states and --drivers apply on top",
    )
    p.add_argument("--noise", type=float, nargs="+", help="noise levels σ (default: the preset's)")
    p.add_argument("--runs", type=int, help="experiments per noise level (default: the preset's)")
    p.add_argument(
        "--estimators",
        nargs="+",
        default=None,
        help="registered estimators, each with options as name:key=value (default: the preset's, else "
        f"{' '.join(DEFAULT_ESTIMATORS)}); online estimators (estimators.online_names(), e.g. gtp-slam-online) "
        "replay each episode's log step by step and add the filtered RMSE and the per-step latency to their rows",
    )
    p.add_argument(
        "--covariances",
        action="store_true",
        help="covariances=True to the estimators that take it: NEES per row, ANEES in the summary and "
        "consistency.png (the matched preset sets it)",
    )
    p.add_argument("--seed", type=int, default=0, help="base seed; each run's seed derives from (seed, σ, run)")
    p.add_argument("--workers", type=int, default=None, help="processes (default: the CPU count)")
    p.add_argument("--backend", choices=("local", "ray"), default="local", help="local process pool or Ray")
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray instance)")
    p.add_argument("--out", type=Path, help="output folder (default: runs/<preset>-<spec hash>)")
    p.add_argument(
        "--driver-variation",
        action="store_true",
        help=f"hidden per-driver variation of the objectives ({DRIVER_VARIATION})",
    )
    p.add_argument("--known-initial-states", choices=("ego", "all"), default=None, help="what an estimator knows")
    p.add_argument("--config", type=config_argument, default=None, help="more environment overrides (JSON)")
    p.add_argument(
        "--drivers",
        choices=DRIVERS,
        default=DRIVERS[0],
        help="open-loop (default): the vehicles replay their Nash plan; feedback: they play feedback Nash "
        "strategies on the true states (agents.play_episode's drivers)",
    )
    p.add_argument(
        "--rpe-delta",
        type=int,
        default=None,
        metavar="STEPS",
        help="the step offset of the relative pose error columns (metrics.rpe; default 1)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def benchmark_spec(args: argparse.Namespace):
    """The :class:`~gtpslam_env.benchmark.BenchmarkSpec` of parsed ``gtpslam benchmark`` arguments:
    the preset, then ``--config``, ``--driver-variation`` and ``--known-initial-states`` over its config."""
    from gtpslam_env.benchmark import BenchmarkSpec

    config = dict(args.config or {})
    if args.driver_variation:
        config.update(DRIVER_VARIATION)
    if args.known_initial_states:
        config["known_initial_states"] = args.known_initial_states
    return BenchmarkSpec.preset(
        args.preset,
        noise=tuple(args.noise) if args.noise else None,
        runs=args.runs,
        seed=args.seed,
        estimators=tuple(args.estimators) if args.estimators else None,
        config=config,
        drivers=args.drivers,
        rpe_delta=args.rpe_delta,
        covariances=True if args.covariances else None,
    )


def run_benchmark_command(args: argparse.Namespace) -> int:
    import os

    from gtpslam_env.benchmark import BenchmarkError, format_summary, run_benchmark, summarise

    try:
        spec = benchmark_spec(args)
        out = args.out or Path("runs") / f"{args.preset}-{spec.fingerprint()}"
        workers = args.workers or os.cpu_count() or 1
        n = len(spec.noise) * spec.runs
        print(
            f"benchmark: {len(spec.noise)} noise levels x {spec.runs} runs = {n} experiments, "
            f"estimators {', '.join(spec.estimators)}, drivers {spec.drivers}, "
            f"{workers} workers ({args.backend}) -> {out}"
        )
        result = run_benchmark(
            spec, out, workers=workers, backend=args.backend, address=args.address, progress=not args.no_progress
        )
    except BenchmarkError as exc:
        print(f"gtpslam benchmark: error: {exc}", file=sys.stderr)
        return 2
    timing = result["timing"]
    rows = [row for rec in result["result"].records for row in rec["rows"]]
    print(format_summary(summarise(rows)))
    rate = timing["experiments_per_s"]
    print(
        f"{timing['experiments_run']} experiments run, {timing['experiments_resumed']} resumed, "
        f"in {timing['elapsed_s']:.1f} s ({rate:.2f} experiments/s)"
    )
    failed = sum(r["status"] == "failed" for r in rows)
    if failed:
        print(f"{failed} estimator runs failed: see the error column of {result['paths']['results']}")
    if timing.get("experiments_from_other_code"):
        print(
            f"warning: {timing['experiments_from_other_code']} of the resumed experiments were computed by other "
            f"code than this (gtpslam_env, estimators, agents changed since): delete {Path(out) / 'experiments'} "
            "to recompute them, or pick another --out",
            file=sys.stderr,
        )
    for name, path in result["paths"].items():
        print(f"  {name}: {path}")
    return 0


register(
    "benchmark", "run the Monte Carlo benchmark (the paper's comparison)", _benchmark_arguments, run_benchmark_command
)


# --- gtpslam speed ----------------------------------------------------------------------

SPEED_MODULES = {
    "env": "gtpslam_env.speed.env",
    "solver": "gtpslam_env.speed.solver",
    "estimators": "gtpslam_env.speed.estimators",
    "start_bias": "gtpslam_env.speed.start_bias",
    "online": "gtpslam_env.speed.online",
    "covariance": "gtpslam_env.speed.covariance",
    "scale": "gtpslam_env.speed.scale",
}


def _speed_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=sorted(SPEED_MODULES), help="which speed benchmark to run")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="its own options (see gtpslam speed WHAT --help)")


def run_speed(args: argparse.Namespace) -> int:
    import importlib

    module = importlib.import_module(SPEED_MODULES[args.what])
    return int(module.main(args.rest) or 0)


register(
    "speed",
    "print the speed figures of the env, the solver, the estimators or the online estimators",
    _speed_arguments,
    run_speed,
)

from gtpslam_env import interaction as _interaction  # noqa: E402, F401  (registers "scenario")

if __name__ == "__main__":
    sys.exit(main())
