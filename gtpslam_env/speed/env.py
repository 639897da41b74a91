"""Environment speed, one run: the Gymnasium env with its default reactive opponents against highway-env's
``highway-fast-v0`` in two configurations (interleaved), the four-vehicle ParallelEnv and the batched env at
B = 1, 64, 1024.

    python -m gtpslam_env speed env [--rounds 15] [--gym-episodes 3] [--highway-steps 40] [--default-steps 10]
        [--episodes 20] [--vector-sizes 1 64 1024] [--vector-steps 340] [--vector-opponents feedback lane-keeping]
        [--vector-workers 1 2] [--vector-scenarios overtaking merge dense ring] [--kernel-times] [--kernel-ablation 8]
        [--vector-batch-ablation 3] [--vector-reset-times 5]

- The Gymnasium env against highway-fast-v0 (:func:`single_env_comparison`): ``--rounds`` rounds, each timing in
  turn ``--gym-episodes`` episodes of the Gymnasium env, ``--highway-steps`` steps of highway-fast-v0 like for like
  and ``--default-steps`` of its default, all in this process, so a change of the machine's load hits all three
  alike. Each round gives a ratio; the median, quartiles and range over the rounds are printed, wall-clock and per
  CPU-second, beside each side's totals.
- the Gymnasium env (``gym.make("gtpslam_env/Highway-v0")``, default config): the ego driven by
  :class:`agents.LaneKeepingAgent` so that episodes run to the end of the stretch, the three
  opponents by the default ``"feedback"`` policy; a new seed every episode, resets
  included. The one-off equilibrium solve and gain recursion of the config (cached, shared by
  every seed) is made before the timing and printed on its own line.
- the same with ``"receding"`` opponents (``--receding-episodes``, default 1): what
  re-solving the game costs, for comparison.
- ParallelEnv: sensors on, no rendering, every agent sending a zero yaw rate; initial states
  not perturbed so that all four vehicles drive the whole 1 km (166 steps) and every step
  simulates four agents. Resets included.
- the batched env (``gym.make_vec(..., vectorization_mode="vector_entry_point")``, default config):
  every world's ego driven by the lane-keeping law (:func:`agents.scripted.lane_keeping_yaw_rate`,
  :class:`agents.LaneKeepingAgent`'s) on its observation, the default ``"feedback"`` opponents,
  autoreset (NEXT_STEP) included; env-steps/s = worlds × steps / wall time. ``--vector-workers 1 2``: each
  row also sharded over 2 worker processes (``num_workers=2``, both cores; its CPU time is the parent's and the
  workers'). ``--vector-scenarios``: the
  same at the largest size for other scenarios of the suite (``config={"scenario": name}``, their default
  opponents; on the ring the egos' law reads the road's lateral offset and heading error).
- highway-fast-v0, two configurations, continuous action (random actions), resets included (one episode
  carried on across the rounds, reset where it ends):
  *like for like* (``vehicles_count`` 3, ``simulation_frequency`` 5, ``policy_frequency`` 5: four
  vehicles and a 0.2 s policy step, as here) and highway-env's *default* (1 s policy steps, more vehicles).

Each row prints steps per wall-clock second and per second of the process's CPU time (``time.process_time``):
on a machine shared with other jobs the wall figures fall with the load, the CPU figures much less.
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Sequence
from typing import Any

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
    start, cpu = time.perf_counter(), time.process_time()
    for episode in range(episodes):
        t0 = time.perf_counter()
        env.reset(seed=seed + episode)
        while env.agents:
            agent_steps += len(env.agents)
            env.step({agent: zero[agent] for agent in env.agents})
            steps += 1
        env.episode_log  # noqa: B018  (part of a full episode's cost)
        episode_times.append(time.perf_counter() - t0)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    env.close()
    return {
        "steps": steps,
        "steps_per_s": steps / elapsed,
        "steps_per_cpu_s": steps / cpu,
        "agent_steps_per_s": agent_steps / elapsed,
        "episode_s": float(np.mean(episode_times)),
        "episode_steps": steps / episodes,
        "dt": float(env.config["dt"]),
    }


def lane_keeping_episodes(env, first_seed: int, episodes: int) -> tuple[int, int, list[float]]:
    """Drive ``episodes`` episodes of the Gymnasium ``env`` (seeds from ``first_seed``) with the
    lane-keeping ego: (steps, episodes that ended early, each reset's wall seconds)."""
    from agents import LaneKeepingAgent

    steps, ended_early, reset_times = 0, 0, []
    for episode in range(episodes):
        t0 = time.perf_counter()
        observation, _ = env.reset(seed=first_seed + episode)
        reset_times.append(time.perf_counter() - t0)
        ego = LaneKeepingAgent(env.unwrapped.scenario, 0)
        done = False
        while not done:
            observation, _, terminated, truncated, _ = env.step(ego(observation))
            steps += 1
            done = terminated or truncated
        ended_early += bool(terminated)
    return steps, ended_early, reset_times


def gym_env_speed(episodes: int = 20, seed: int = 0, config: dict | None = None) -> dict[str, float]:
    """Steps/s of the Gymnasium env with a lane-keeping ego (resets included); ``config``: overrides
    (default: none, i.e. the default ``"feedback"`` opponents)."""
    import gymnasium as gym

    import gtpslam_env  # noqa: F401  (registers the ids)
    from agents.feedback import clear_cache, feedback_strategies

    env = gym.make("gtpslam_env/Highway-v0", config=config)
    opponent = env.unwrapped.env_config["opponent"]
    clear_cache()
    t0 = time.perf_counter()
    env.reset(seed=seed)  # the one-off solve of the config's equilibrium and gains
    setup_s = time.perf_counter() - t0
    gains_s = float("nan")
    relinearised = 0
    strategies = None
    if opponent == "feedback":
        strategies = feedback_strategies(env.unwrapped.scenario)
        gains_s = strategies.gains.wall_time
        relinearised = strategies.relinearised_steps
    start, cpu = time.perf_counter(), time.process_time()
    steps, ended_early, reset_times = lane_keeping_episodes(env, seed, episodes)
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    env.close()
    if strategies is not None:
        relinearised = strategies.relinearised_steps - relinearised
    return {
        "opponent": opponent,
        "steps": steps,
        "episodes": episodes,
        "ended_early": ended_early,
        "steps_per_s": steps / elapsed,
        "steps_per_cpu_s": steps / cpu,
        "reset_s": float(np.mean(reset_times)),
        "setup_s": setup_s,
        "gains_s": gains_s,
        "relinearised": relinearised,
    }


# highway-fast-v0 with this env's size and step: 4 vehicles (the controlled one and 3 others), 0.2 s policy steps
LIKE_FOR_LIKE = {"vehicles_count": 3, "simulation_frequency": 5, "policy_frequency": 5}


def vector_env_speed(
    num_envs: int, steps: int, seed: int = 0, config: dict | None = None, num_workers: int = 1
) -> dict[str, float]:
    """Env-steps/s of the batched env with ``num_envs`` worlds over ``steps`` steps (lane-keeping egos, autoresets
    included); ``config``: overrides (default: none, i.e. the default ``"feedback"`` opponents); ``num_workers``:
    shard the worlds over that many worker processes (the CPU time then counts theirs too). The compiled kernels
    (:mod:`gtpslam_env.jit`) are compiled or loaded before the timing starts: ``jit_warmup_s`` is what that took
    (0 without them), ``jit`` whether they are on."""
    import gymnasium as gym

    import gtpslam_env  # noqa: F401  (registers the ids)
    from agents.scripted import lane_keeping_yaw_rate, road_lane_keeping_yaw_rate
    from gtpslam_env import jit
    from gtpslam_env.config import vehicle_speeds
    from gtpslam_env.observation import physical
    from gtpslam_env.scenario import make_road
    from gtpslam_env.solver.lq import compile_kernels

    warmup = compile_kernels()  # in this process; the shards' workers warm up on their first window
    envs = gym.make_vec(
        "gtpslam_env/Highway-v0",
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        config=config,
        num_workers=num_workers,
    )
    opponent = envs.unwrapped.env_config["opponent"]
    bound = float(envs.single_action_space.high[0])
    cfg = envs.unwrapped.env_config
    observations, _ = envs.reset(seed=seed)
    road = make_road(cfg)
    ego_speed, dt = float(vehicle_speeds(cfg)[0]), float(cfg["dt"])
    ends = 0
    start, cpus = time.perf_counter(), envs.unwrapped.cpu_times()  # each process's CPU seconds, this one first
    for _ in range(steps):
        seen = physical(observations, cfg)  # metres and radians (the observation is normalised by default)
        state, target = seen["state"], seen["lane_target"][:, 0]
        if road.kind == "straight":
            actions = lane_keeping_yaw_rate(state[:, 1], state[:, 2], target, 0.06, 2.7, bound)[:, None]
        else:  # the ring: the same law on the road's lateral offset and heading error
            actions = road_lane_keeping_yaw_rate(road, state, target, ego_speed, dt, (0.06, 2.7, bound))[:, None]
        observations, _, terminated, truncated, _ = envs.step(actions.astype(np.float32))
        ends += int(np.count_nonzero(terminated | truncated))
    elapsed = time.perf_counter() - start
    cpus = [after - before for after, before in zip(envs.unwrapped.cpu_times(), cpus, strict=True)]
    cpu = sum(cpus)
    sizes = envs.unwrapped.shard_sizes
    envs.close()
    return {
        "num_envs": num_envs,
        "num_workers": num_workers,
        "steps": steps,
        "env_steps_per_s": num_envs * steps / elapsed,
        "env_steps_per_cpu_s": num_envs * steps / cpu,
        # each process's own (this one first): its worlds' env-steps per second of its CPU time
        "env_steps_per_cpu_s_per_process": [size * steps / t for size, t in zip(sizes, cpus, strict=True)],
        "episode_ends": ends,
        "opponent": opponent,
        "jit": jit.enabled(),
        "jit_warmup_s": warmup,
    }


def kernel_comparison(num_envs: int, steps: int, rounds: int, seed: int = 0) -> dict[str, list[float]]:
    """What each compiled kernel buys the batched env (default ``feedback`` opponents): ``rounds`` interleaved
    rounds of :func:`vector_env_speed` in this process with the kernels of :mod:`gtpslam_env.solver.lq` switched
    off (the NumPy path, as ``GTPSLAM_JIT=0``), the Riccati kernel alone, the Riccati and the LQ approximation's
    kernels, and all three (the windows' approximation and Riccati step fused, :func:`~gtpslam_env.solver.lq.
    window_gains_batch`); each variant's env-steps per CPU-second, round by round (the opponents' strategies
    re-solved for each, so no window is cached)."""
    import agents.feedback as feedback
    from gtpslam_env.solver import lq

    names = ("_riccati_kernel", "_lq_terms_kernel", "_window_gains_kernel")
    kernels = tuple(getattr(lq, name) for name in names)
    if kernels[0] is None:
        raise RuntimeError("no compiled kernels to compare: numba is not installed or GTPSLAM_JIT=0")
    variants = {
        "NumPy path": (None, None, None),
        "Riccati kernel": (kernels[0], None, None),
        "Riccati and LQ kernels": (kernels[0], kernels[1], None),
        "fused windows": kernels,
    }
    results: dict[str, list[float]] = {name: [] for name in variants}
    try:
        for _ in range(rounds):
            for name, chosen in variants.items():
                for attribute, kernel in zip(names, chosen, strict=True):
                    setattr(lq, attribute, kernel)
                feedback.clear_cache()
                results[name].append(vector_env_speed(num_envs, steps, seed)["env_steps_per_cpu_s"])
    finally:
        for attribute, kernel in zip(names, kernels, strict=True):
            setattr(lq, attribute, kernel)
        feedback.clear_cache()
    return results


# the batched env's compiled passes over every world, by what they cover: (module, attribute) switched off
BATCH_LOOPS = {
    "sensing": (
        ("gtpslam_env.sensors", "LANDMARK_RETURNS_BATCH_KERNEL"),
        ("gtpslam_env.sensors", "VEHICLE_RETURNS_BATCH_KERNEL"),
    ),
    "feedback law": (("agents.feedback", "WORLD_CONTROLS_BATCH_KERNEL"),),
    "window rollout": (("agents.feedback", "WINDOW_ROLLOUT_KERNEL"),),
    "compiled noise draws": (("gtpslam_env.normals", "KEPT_NORMALS_BATCH_KERNEL"),),
}


def batch_loop_comparison(num_envs: int, steps: int, rounds: int, seed: int = 0) -> dict[str, list[float]]:
    """What the batched env's compiled passes over every world buy (default ``feedback`` opponents): ``rounds``
    interleaved rounds of :func:`vector_env_speed` in this process with every pass on, none (the NumPy kernels,
    and noise drawn 16 steps at a time as before ``BATCH_NOISE_CHUNK``), and each of :data:`BATCH_LOOPS` (and the
    64-step noise chunks) alone off; each variant's env-steps per CPU-second, round by round (the opponents'
    strategies re-solved for each, so no window is cached)."""
    import importlib

    import agents.feedback as feedback
    from gtpslam_env import batch

    kernels = {key: getattr(importlib.import_module(key[0]), key[1]) for keys in BATCH_LOOPS.values() for key in keys}
    if any(kernel is None for kernel in kernels.values()):
        raise RuntimeError("no compiled kernels to compare: numba is not installed or GTPSLAM_JIT=0")
    chunk = batch.BATCH_NOISE_CHUNK
    variants: dict[str, tuple[set, int]] = {"every pass": (set(), chunk), "none": (set(kernels), batch.NOISE_CHUNK)}
    for name, keys in BATCH_LOOPS.items():
        variants[f"without {name}"] = (set(keys), chunk)
    variants["16-step noise chunks"] = (set(), batch.NOISE_CHUNK)
    results: dict[str, list[float]] = {name: [] for name in variants}

    def use(off: set, noise_chunk: int) -> None:
        for (module, name), kernel in kernels.items():
            setattr(importlib.import_module(module), name, None if (module, name) in off else kernel)
        batch.BATCH_NOISE_CHUNK = noise_chunk

    try:
        for _ in range(rounds):
            for name, (off, noise_chunk) in variants.items():
                use(off, noise_chunk)
                feedback.clear_cache()
                results[name].append(vector_env_speed(num_envs, steps, seed)["env_steps_per_cpu_s"])
    finally:
        use(set(), chunk)
        feedback.clear_cache()
    return results


def batch_reset_times(num_envs: int, rounds: int, seed: int = 0) -> dict[str, list[float]]:
    """What a batched env's reset and noise draws cost, in this process (default config, ``"lane-keeping"``
    opponents so that no equilibrium is solved): ``rounds`` interleaved rounds, each timing (CPU µs per world) the
    sensor draws of every world for a chunk of :data:`gtpslam_env.batch.BATCH_NOISE_CHUNK` states (one call over the
    worlds' raw states, :mod:`gtpslam_env.normals`) with the compiled draw (``"compiled draw"``; absent without
    numba) and with NumPy's (``"NumPy draw"``, world by world), every world's
    ``WorldBatch.reset`` (``"reset"``: scenario draws, streams, noise draws, first returns), the scenario draws alone
    (``"scenario draw"``: :meth:`~gtpslam_env.scenario.ScenarioFactory.draw`, what the reset reads) and the full
    scenarios' build (``"scenario build"``: every seed's :class:`~gtpslam_env.scenario.Scenario` and its two games,
    what a reset built before it read the draws alone). Fresh seeds every round."""
    from gtpslam_env import batch
    from gtpslam_env.config import validate_config
    from gtpslam_env.opponents import batch_opponent

    config = validate_config({"opponent": "lane-keeping"})
    world = batch.WorldBatch(config, num_envs, batch_opponent("lane-keeping", config, num_envs))
    worlds = np.arange(num_envs)
    world.reset(worlds, [seed + i for i in range(num_envs)])
    kernel = world._normals_kernel
    draws = {"NumPy draw": None} if kernel is None else {"compiled draw": kernel, "NumPy draw": None}
    results: dict[str, list[float]] = {name: [] for name in [*draws, "reset", "scenario draw", "scenario build"]}
    try:
        for r in range(rounds):
            seeds = [seed + (r + 1) * num_envs + i for i in range(num_envs)]
            for name, draw in draws.items():
                world._normals_kernel = draw
                start = time.process_time()
                world._refill_sensor(worlds)  # every world's chunk, in one call
                results[name].append((time.process_time() - start) / num_envs * 1e6)
            world._normals_kernel = kernel
            start = time.process_time()
            world.reset(worlds, seeds)
            results["reset"].append((time.process_time() - start) / num_envs * 1e6)
            start = time.process_time()
            world._factory.draw(seeds)
            results["scenario draw"].append((time.process_time() - start) / num_envs * 1e6)
            start = time.process_time()
            world._factory.build(seeds)
            results["scenario build"].append((time.process_time() - start) / num_envs * 1e6)
    finally:
        world._normals_kernel = kernel
    return results


def highway_fast_speed(steps: int = 300, seed: int = 0, config: dict | None = None) -> dict[str, float]:
    """Steps/s of highway-env's ``highway-fast-v0`` with a continuous action (random actions); ``config``:
    overrides of its config (e.g. :data:`LIKE_FOR_LIKE`)."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-env's ids)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("highway-fast-v0", config={"action": {"type": "ContinuousAction"}, **(config or {})})
        env.action_space.seed(seed)
        env.reset(seed=seed)
        start, cpu = time.perf_counter(), time.process_time()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
        dt = 1.0 / env.unwrapped.config["policy_frequency"]
        vehicles = int(env.unwrapped.config["vehicles_count"]) + 1
        env.close()
    return {
        "steps": steps,
        "steps_per_s": steps / elapsed,
        "steps_per_cpu_s": steps / cpu,
        "action": "ContinuousAction",
        "dt": dt,
        "vehicles": vehicles,
    }


class _GymEpisodes:
    """The Gymnasium env's side of :func:`single_env_comparison`: whole episodes, a new seed each, resets included."""

    def __init__(self, seed: int) -> None:
        import gymnasium as gym

        import gtpslam_env  # noqa: F401  (registers the ids)
        from agents.feedback import clear_cache, feedback_strategies

        self.env = gym.make("gtpslam_env/Highway-v0")
        clear_cache()
        t0 = time.perf_counter()
        self.env.reset(seed=seed)  # the one-off solve of the config's equilibrium and gains (cached per config)
        self.setup_s = time.perf_counter() - t0
        self.strategies = feedback_strategies(self.env.unwrapped.scenario)
        self.relinearised_before = self.strategies.relinearised_steps
        self.seed = seed

    def run(self, episodes: int) -> tuple[int, int]:
        steps, ended_early, _ = lane_keeping_episodes(self.env, self.seed + 1, episodes)
        self.seed += episodes
        return steps, ended_early


class _HighwaySteps:
    """highway-fast-v0's side of :func:`single_env_comparison`: random continuous actions, one episode carried on
    across calls so its resets fall where its episodes end."""

    def __init__(self, seed: int, config: dict | None) -> None:
        import gymnasium as gym
        import highway_env  # noqa: F401  (registers highway-env's ids)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.env = gym.make("highway-fast-v0", config={"action": {"type": "ContinuousAction"}, **(config or {})})
            self.env.action_space.seed(seed)
            self.env.reset(seed=seed)
        self.dt = 1.0 / self.env.unwrapped.config["policy_frequency"]
        self.vehicles = int(self.env.unwrapped.config["vehicles_count"]) + 1

    def run(self, steps: int) -> tuple[int, int]:
        env, resets = self.env, 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for _ in range(steps):
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    env.reset()
                    resets += 1
        return steps, resets


def _timed(run: Any, amount: int) -> tuple[int, int, float, float]:
    start, cpu = time.perf_counter(), time.process_time()
    steps, extra = run(amount)
    return steps, extra, time.perf_counter() - start, time.process_time() - cpu


def _summary(values: Sequence[float]) -> dict[str, float]:
    q1, median, q3 = np.percentile(values, [25, 50, 75])
    low, high = float(min(values)), float(max(values))
    return {"median": float(median), "q1": float(q1), "q3": float(q3), "min": low, "max": high}


# a fresh process's first reset and first step of the Gymnasium env (default config: its feedback opponents' one-off
# equilibrium solve included), then a second reset and step: what the compiled kernels cost before the first episode
_START_PROBE = """
import json, time
import gymnasium as gym
import gtpslam_env
from gtpslam_env import jit
env = gym.make("gtpslam_env/Highway-v0")
action = env.action_space.sample() * 0
out = {"kernels": jit.enabled()}
for name in ("first", "second"):
    wall, cpu = time.perf_counter(), time.process_time()
    env.reset(seed=0)
    env.step(action)
    out[name] = (time.perf_counter() - wall, time.process_time() - cpu)
print(json.dumps(out))
"""


def kernel_start_times() -> dict[str, Any]:
    """What the compiled kernels cost a fresh process before its first episode, in three fresh processes of this
    tree: with an empty numba cache (``"compile"``: every kernel compiled), again with the cache it left
    (``"load"``: loaded from disk, what every later process on the machine pays) and with ``GTPSLAM_JIT=0``
    (``"numpy"``). Each row: the first reset and step ``(wall s, CPU s)`` and the second (``"first"``,
    ``"second"``). The kernels are compiled (or loaded) at the first reset (the simulator and the feedback drivers
    call each once there); the ``"numpy"`` row is the rest of that first reset (the opponents' equilibrium solve)."""
    import json
    import os
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]  # run this tree's package, not an installed one
    rows: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="gtpslam-numba-cache-") as cache:
        for name, extra in (("compile", {}), ("load", {}), ("numpy", {"GTPSLAM_JIT": "0"})):
            env = {**{k: v for k, v in os.environ.items() if k != "GTPSLAM_JIT"}, "NUMBA_CACHE_DIR": cache, **extra}
            done = subprocess.run(
                [sys.executable, "-c", _START_PROBE], cwd=root, env=env, capture_output=True, text=True, check=True
            )
            rows[name] = json.loads(done.stdout.strip().splitlines()[-1])
    return rows


def print_kernel_start_times(rows: dict[str, Any]) -> None:
    """Print :func:`kernel_start_times`."""
    if not rows["compile"]["kernels"]:
        print("compiled kernels: off (numba not installed or GTPSLAM_JIT=0): nothing to compile")
        return
    parts = []
    labels = {"compile": "empty numba cache (compiles)", "load": "cached (loads)", "numpy": "GTPSLAM_JIT=0"}
    for name, label in labels.items():
        wall, cpu = rows[name]["first"]
        parts.append(f"{label} {wall:.2f} s ({cpu:.2f} CPU-s)")
    print(
        "a fresh process's first reset + step (default config, its one-off equilibrium solve in each row): "
        + ", ".join(parts)
        + f"; the second reset + step {rows['load']['second'][0] * 1e3:.1f} ms"
    )


# the single env's compiled kernels: (label, module, attribute); each attribute None is that kernel's NumPy path
SINGLE_ENV_KERNELS = (
    ("motion step", "gtpslam_env.dynamics", "ADVANCE_KERNEL"),
    ("landmark returns", "gtpslam_env.sensors", "LANDMARK_RETURNS_KERNEL"),
    ("inter-vehicle returns", "gtpslam_env.sensors", "VEHICLE_RETURNS_KERNEL"),
    ("collisions", "gtpslam_env.simulation", "COLLISIONS_KERNEL"),
    ("stage costs", "gtpslam_env.game", "STRAIGHT_STAGE_COSTS_KERNEL"),
    ("rewards", "gtpslam_env.reward", "REWARDS_KERNEL"),
    ("feedback opponents' law", "agents.feedback", "WORLD_CONTROLS_KERNEL"),
)


def kernel_ablation(rounds: int = 8, episodes: int = 2, seed: int = 0) -> dict[str, Any]:
    """What each compiled kernel buys the Gymnasium env: CPU µs per step (default config, lane-keeping ego, resets
    included) with every kernel, with none (the NumPy kernels, as ``GTPSLAM_JIT=0``) and with each one alone
    switched off, interleaved in one process (``rounds`` rounds of ``episodes`` episodes per variant, the same seeds
    for every variant of a round). Returns each variant's per-round figures and median (``"variants"``) and each
    kernel's saving, the median over rounds of (its variant − all kernels) (``"saved"``). Empty without numba."""
    import importlib

    import gymnasium as gym

    import gtpslam_env  # noqa: F401  (registers the ids)

    slots = [(label, importlib.import_module(module), name) for label, module, name in SINGLE_ENV_KERNELS]
    compiled = {label: getattr(module, name) for label, module, name in slots}
    if any(kernel is None for kernel in compiled.values()):
        return {"variants": {}, "saved": {}}

    def use(off: set[str]) -> None:
        for label, module, name in slots:
            setattr(module, name, None if label in off else compiled[label])

    env = gym.make("gtpslam_env/Highway-v0")
    env.reset(seed=seed)  # the config's one-off equilibrium solve and the kernels' compile or load

    def run(first_seed: int) -> float:
        cpu = time.process_time()
        steps, _, _ = lane_keeping_episodes(env, first_seed, episodes)
        return (time.process_time() - cpu) / steps * 1e6

    variants = {"all kernels": set(), "no kernels": set(compiled)} | {f"without {label}": {label} for label in compiled}
    figures: dict[str, list[float]] = {name: [] for name in variants}
    try:
        for r in range(rounds):
            for name, off in variants.items():
                use(off)
                figures[name].append(run(seed + 1 + r * episodes))
    finally:
        use(set())
        env.close()
    base = figures["all kernels"]
    saved = {
        label: float(np.median([a - b for a, b in zip(figures[f"without {label}"], base, strict=True)]))
        for label in compiled
    }
    saved["all"] = float(np.median([a - b for a, b in zip(figures["no kernels"], base, strict=True)]))
    return {"variants": {n: {"rounds": f, "median": float(np.median(f))} for n, f in figures.items()}, "saved": saved}


def print_kernel_ablation(result: dict[str, Any]) -> None:
    """Print :func:`kernel_ablation`."""
    if not result["variants"]:
        print("compiled kernels: off (numba not installed or GTPSLAM_JIT=0): no ablation")
        return
    v = result["variants"]
    print(
        f"what each compiled kernel buys (Highway-v0, CPU us per step, median of {len(v['all kernels']['rounds'])} "
        f"interleaved rounds): all kernels {v['all kernels']['median']:.0f}, none {v['no kernels']['median']:.0f} "
        f"(saves {result['saved']['all']:.0f})"
    )
    for label, saved in result["saved"].items():
        if label != "all":
            print(f"  {label:<28} saves {saved:>6.1f} us a step (alone off: {v[f'without {label}']['median']:.0f})")


def single_env_comparison(
    rounds: int = 15,
    gym_episodes: int = 2,
    highway_steps: int = 40,
    default_steps: int = 10,
    seed: int = 0,
) -> dict[str, Any]:
    """The Gymnasium env against highway-fast-v0, interleaved in one process so that load changes hit both alike.

    Each of ``rounds`` rounds times, in turn, ``gym_episodes`` whole episodes of ``gym.make("gtpslam_env/Highway-v0")``
    (default config: the ``"feedback"`` opponents, a :class:`agents.LaneKeepingAgent` ego, a new seed each, resets
    included), ``highway_steps`` steps of highway-fast-v0 *like for like* (:data:`LIKE_FOR_LIKE`: 4 vehicles, 0.2 s
    policy steps) and ``default_steps`` steps of highway-fast-v0 at its default (1 s policy steps, 21 vehicles),
    both with random continuous actions, each carrying its episode on across rounds and resetting where it ends.
    Every round gives each side's steps per wall-clock second and per CPU-second and the two ratios; the result holds
    the per-round figures (``"rounds"``), their median, quartiles and range (``"ratios"``) and each side's totals
    (``"gym"``, ``"like"``, ``"default"``: all its steps over all its time).
    """
    ours = _GymEpisodes(seed)
    like = _HighwaySteps(seed, LIKE_FOR_LIKE)
    theirs = _HighwaySteps(seed, None)
    sides = {"gym": (ours.run, gym_episodes), "like": (like.run, highway_steps), "default": (theirs.run, default_steps)}
    totals = {name: {"steps": 0, "extra": 0, "wall": 0.0, "cpu": 0.0} for name in sides}
    per_round = []
    for _ in range(rounds):
        row = {}
        for name, (run, amount) in sides.items():  # A B C, A B C, ...
            steps, extra, wall, cpu = _timed(run, amount)
            total = totals[name]
            total["steps"] += steps
            total["extra"] += extra
            total["wall"] += wall
            total["cpu"] += cpu
            row[name] = (steps / wall, steps / cpu)
        per_round.append(row)
    ours.env.close()
    like.env.close()
    theirs.env.close()
    ratios = {
        f"{other}_{kind}": _summary([r["gym"][j] / r[other][j] for r in per_round])
        for other in ("like", "default")
        for j, kind in enumerate(("wall", "cpu"))
    }
    result: dict[str, Any] = {"rounds": per_round, "ratios": ratios}
    for name, total in totals.items():
        result[name] = {
            "steps": total["steps"],
            "steps_per_s": total["steps"] / total["wall"],
            "steps_per_cpu_s": total["steps"] / total["cpu"],
        }
    result["gym"]["ended_early"] = totals["gym"]["extra"]
    result["gym"]["episodes"] = rounds * gym_episodes
    result["gym"]["setup_s"] = ours.setup_s
    result["gym"]["gains_s"] = ours.strategies.gains.wall_time
    result["gym"]["relinearised"] = ours.strategies.relinearised_steps - ours.relinearised_before
    for name, side in (("like", like), ("default", theirs)):
        result[name].update(resets=totals[name]["extra"], dt=side.dt, vehicles=side.vehicles)
    return result


def _kernels_state() -> str:
    from gtpslam_env import jit

    if jit.enabled():
        return f"on (numba {jit.numba.__version__}; compiled or loaded at the first reset, before the timing)"
    return "off (GTPSLAM_JIT=0 or numba not installed: the NumPy kernels)"


def print_single_env_comparison(result: dict[str, Any]) -> None:
    """Print :func:`single_env_comparison`'s rows and ratios."""
    gym_row, like, theirs = result["gym"], result["like"], result["default"]
    rounds = len(result["rounds"])
    print(
        f"the Gymnasium env against highway-fast-v0, interleaved: {rounds} rounds of "
        f"{gym_row['episodes'] // rounds} Highway-v0 episodes, {like['steps'] // rounds} like-for-like and "
        f"{theirs['steps'] // rounds} default highway-fast-v0 steps in turn (one process, resets included)"
    )
    print(f"{'environment (all rounds)':<72} {'steps/s':>10} {'per CPU-s':>10}")
    print(
        f"{'gtpslam_env Highway-v0, feedback opponents, lane-keeping ego':<72} "
        f"{gym_row['steps_per_s']:>10.0f} {gym_row['steps_per_cpu_s']:>10.0f}   "
        f"({gym_row['steps']} steps, {gym_row['episodes']} seeds, {gym_row['ended_early']} ended early)"
    )
    for label, row in (("like for like", like), ("default", theirs)):
        name = f"highway-env highway-fast-v0, {label} ({row['vehicles']} vehicles, {row['dt']:g} s steps, random)"
        print(
            f"{name:<72} {row['steps_per_s']:>10.0f} {row['steps_per_cpu_s']:>10.0f}   "
            f"({row['steps']} steps, {row['resets']} resets)"
        )
    for other, label in (
        ("like", "like for like (4 vehicles, 0.2 s policy steps), target >= 30x"),
        ("default", f"default ({theirs['vehicles']} vehicles, {theirs['dt']:g} s policy steps)"),
    ):
        wall, cpu = result["ratios"][f"{other}_wall"], result["ratios"][f"{other}_cpu"]
        print(
            f"Highway-v0 / highway-fast-v0 {label}: per round median {wall['median']:.1f}x steps/s "
            f"(quartiles {wall['q1']:.1f}-{wall['q3']:.1f}, range {wall['min']:.1f}-{wall['max']:.1f}), "
            f"{cpu['median']:.1f}x per CPU-s ({cpu['q1']:.1f}-{cpu['q3']:.1f}, range {cpu['min']:.1f}-{cpu['max']:.1f})"
        )
    print(f"compiled kernels (the fast extra, numba): {_kernels_state()}")
    print(
        f"one-off per config, not in the timing: equilibrium solve + gains {gym_row['setup_s'] * 1e3:.0f} ms "
        f"(the coupled Riccati recursion alone {gym_row['gains_s'] * 1e3:.1f} ms); "
        f"re-linearised steps in the timed episodes: {gym_row['relinearised']}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Measure and print both environments' speed."""
    parser = argparse.ArgumentParser(prog="python -m gtpslam_env.speed.env", description=__doc__)
    parser.add_argument("--episodes", type=int, default=20, help="ParallelEnv episodes (default 20)")
    parser.add_argument(
        "--rounds",
        type=int,
        default=15,
        help="interleaved rounds of the Gymnasium env against highway-fast-v0 (default 15)",
    )
    parser.add_argument(
        "--gym-episodes", type=int, default=3, help="Gymnasium env episodes per round (default 3, 166 steps each)"
    )
    parser.add_argument(
        "--receding-episodes",
        type=int,
        default=1,
        help='Gymnasium env episodes with "receding" opponents (default 1, about 6 s each; 0: skip)',
    )
    parser.add_argument(
        "--highway-steps", type=int, default=40, help="highway-fast-v0 like-for-like steps per round (default 40)"
    )
    parser.add_argument(
        "--default-steps", type=int, default=10, help="highway-fast-v0 default-config steps per round (default 10)"
    )
    parser.add_argument(
        "--vector-sizes", type=int, nargs="*", default=[1, 64, 1024], help="batched env sizes B (default 1 64 1024)"
    )
    parser.add_argument(
        "--vector-steps",
        type=int,
        default=340,
        help="steps of each batched env (default 340: two 166-step episodes per world and their resets)",
    )
    parser.add_argument(
        "--vector-opponents",
        nargs="*",
        default=["feedback"],
        help="opponents of the batched env rows (default feedback; 'none' for straight driving)",
    )
    parser.add_argument(
        "--vector-workers",
        type=int,
        nargs="*",
        default=[1],
        help="worker processes of the batched env rows (default 1: one process; e.g. 1 2 for both, "
        "a sharded row at each size of at least that many worlds)",
    )
    parser.add_argument(
        "--vector-scenarios",
        nargs="*",
        default=[],
        help="other scenarios of the suite (overtaking, merge, dense, ring) for batched rows at the largest "
        "--vector-sizes, each with its own default opponents (default: none)",
    )
    parser.add_argument(
        "--kernel-times",
        action="store_true",
        help="also time what the compiled kernels cost a fresh process's first reset: compiling (empty numba "
        "cache), loading the cache, and GTPSLAM_JIT=0, three subprocesses (tens of seconds)",
    )
    parser.add_argument(
        "--kernel-ablation",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="also time the Gymnasium env with every compiled kernel, none, and each alone off, interleaved in "
        "ROUNDS rounds of 2 episodes (default 0: skip)",
    )
    parser.add_argument(
        "--vector-kernel-ablation",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="interleaved rounds of the batched env (largest --vector-sizes, feedback opponents) without the "
        "compiled LQ kernels, with the Riccati kernel, with it and the LQ approximation's, and with the fused "
        "windows (all three; default 0: skip)",
    )
    parser.add_argument(
        "--vector-batch-ablation",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="interleaved rounds of the batched env (largest --vector-sizes, feedback opponents) with its compiled "
        "passes over every world on, off, and each alone off (default 0: skip)",
    )
    parser.add_argument(
        "--vector-reset-times",
        type=int,
        default=0,
        metavar="ROUNDS",
        help="interleaved rounds timing the batched env's reset of the largest --vector-sizes worlds, its scenario "
        "build and a world's sensor draws compiled and by NumPy, CPU µs per world (default 0: skip)",
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    for name in ("rounds", "gym_episodes", "highway_steps", "default_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}: expected a positive count")
    from gtpslam_env.solver.lq import compile_kernels

    warmup = compile_kernels()  # before any timing: the feedback drivers' windows use the kernels in every env
    comparison = single_env_comparison(
        args.rounds, args.gym_episodes, args.highway_steps, args.default_steps, args.seed
    )
    gym_row = comparison["gym"]
    receding = None
    if args.receding_episodes > 0:
        receding = gym_env_speed(args.receding_episodes, args.seed, {"opponent": "receding"})
    ours = parallel_env_speed(args.episodes, args.seed)
    vectors = [
        vector_env_speed(b, args.vector_steps, args.seed, {"opponent": None if name == "none" else name}, workers)
        for name in args.vector_opponents
        for b in args.vector_sizes
        for workers in args.vector_workers
        if workers <= b
    ]
    if args.vector_scenarios:
        from gtpslam_env.scenarios import SCENARIOS

        unknown = [name for name in args.vector_scenarios if name not in SCENARIOS]
        if unknown:
            parser.error(f"--vector-scenarios {unknown} unknown: expected some of {sorted(SCENARIOS)}")
        size = max(args.vector_sizes, default=1024)
        for name in args.vector_scenarios:
            row = vector_env_speed(size, args.vector_steps, args.seed, {"scenario": name})
            vectors.append({**row, "scenario": name})
    kernels = None
    if args.vector_kernel_ablation > 0:
        kernels = kernel_comparison(
            max(args.vector_sizes, default=1024), args.vector_steps, args.vector_kernel_ablation, args.seed
        )
    batch_loops = None
    if args.vector_batch_ablation > 0:
        batch_loops = batch_loop_comparison(
            max(args.vector_sizes, default=1024), args.vector_steps, args.vector_batch_ablation, args.seed
        )
    resets = None
    if args.vector_reset_times > 0:
        resets = batch_reset_times(max(args.vector_sizes, default=1024), args.vector_reset_times, args.seed)
    like, theirs = comparison["like"], comparison["default"]
    print_single_env_comparison(comparison)
    if args.kernel_times:
        print_kernel_start_times(kernel_start_times())
    if args.kernel_ablation > 0:
        print_kernel_ablation(kernel_ablation(args.kernel_ablation, 2, args.seed))
    print()
    print("environment speed (one process unless workers are named, no rendering; resets included)")
    print("(steps/s: wall clock; per CPU-s: steps per second of this process's CPU time, what a busy machine hides)")
    print(f"{'environment':<72} {'steps/s':>10} {'per CPU-s':>10}")
    print(
        f"{'gtpslam_env ParallelEnv (4 agents, zero yaw, sensors on)':<72} {ours['steps_per_s']:>10.0f} "
        f"{ours['steps_per_cpu_s']:>10.0f}"
        f"   ({ours['agent_steps_per_s']:.0f} agent-steps/s, {ours['steps']} steps)"
    )
    for row in vectors:
        where = f"{row['scenario']}, " if "scenario" in row else ""
        if row["num_workers"] > 1:
            where += f"{row['num_workers']} workers, "
        name = f"gtpslam_env batched env, {where}B = {row['num_envs']} ({row['opponent']} opponents, lane-keeping egos)"
        print(
            f"{name:<72} {row['env_steps_per_s']:>10.0f} {row['env_steps_per_cpu_s']:>10.0f}   (env-steps; "
            f"{row['steps']} steps, {row['episode_ends']} episode ends; "
            f"{row['env_steps_per_s'] / gym_row['steps_per_s']:.1f}x Highway-v0, "
            f"{row['env_steps_per_cpu_s'] / gym_row['steps_per_cpu_s']:.1f}x per CPU-s"
            + (
                "; per CPU-s of each process " + " / ".join(f"{v:.0f}" for v in row["env_steps_per_cpu_s_per_process"])
                if row["num_workers"] > 1
                else ""
            )
            + ")"
        )
    from gtpslam_env import batch as batch_module
    from gtpslam_env import jit

    state = "on" if jit.enabled() else "off (numba not installed or GTPSLAM_JIT=0)"
    print(
        f"compiled kernels (gtpslam_env.jit): {state}; compiled or loaded before any timing in {warmup:.2f} s "
        "(20-60 s the first time on a machine, then numba's disk cache)"
    )
    if kernels is not None:
        size = max(args.vector_sizes, default=1024)
        print(f"what the compiled kernels buy, batched env B = {size}, feedback opponents, env-steps per CPU-s:")
        base = float(np.median(kernels["NumPy path"]))
        for name, values in kernels.items():
            median = float(np.median(values))
            rounds = " / ".join(f"{v:.0f}" for v in values)
            print(f"  {name:<16} median {median:>8.0f} ({median / base - 1.0:+.0%})   rounds: {rounds}")
    if batch_loops is not None:
        size = max(args.vector_sizes, default=1024)
        print(f"what the batched env's compiled passes buy, B = {size}, feedback opponents, env-steps per CPU-s:")
        base = float(np.median(batch_loops["every pass"]))
        for name, values in batch_loops.items():
            median = float(np.median(values))
            rounds = " / ".join(f"{v:.0f}" for v in values)
            print(f"  {name:<28} median {median:>8.0f} ({median / base - 1.0:+.0%} against every pass)   {rounds}")
    if resets is not None:
        size = max(args.vector_sizes, default=1024)
        chunk = batch_module.BATCH_NOISE_CHUNK
        print(f"the batched env's resets and noise draws, B = {size}, CPU µs per world (median; rounds):")
        for name, values in resets.items():
            what = f"sensor draws of {chunk} states" if "draw" in name else name
            rounds = " / ".join(f"{v:.0f}" for v in values)
            print(f"  {name:<16} {what:<28} {float(np.median(values)):>8.1f}   {rounds}")
    if receding is not None:
        print(
            f"{'gtpslam_env Highway-v0, receding opponents, lane-keeping ego':<72} "
            f"{receding['steps_per_s']:>10.0f}   ({receding['steps']} steps, "
            f"{receding['steps'] / receding['steps_per_s']:.1f} s; re-solves every 10 steps per opponent)"
        )
    print(
        f"full 1 km episode ({ours['episode_steps']:.0f} steps, reset and log included): "
        f"{ours['episode_s'] * 1e3:.1f} ms"
    )
    print(
        f"ParallelEnv / highway-fast-v0: {ours['steps_per_s'] / like['steps_per_s']:.1f}x like for like, "
        f"{ours['steps_per_s'] / theirs['steps_per_s']:.1f}x default"
    )
    print(
        f"(a step is {ours['dt']:g} s of driving here, {like['dt']:g} s in highway-fast-v0 like for like and "
        f"{theirs['dt']:g} s by default: {ours['steps_per_s'] * ours['dt']:.0f} vs "
        f"{like['steps_per_s'] * like['dt']:.0f} / {theirs['steps_per_s'] * theirs['dt']:.0f} simulated s per wall s)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
