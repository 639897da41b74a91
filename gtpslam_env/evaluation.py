"""Closed-loop evaluation of an ego policy on the Gymnasium env (``gtpslam evaluate``).

A policy drives the ego (``vehicle_0``) of ``gym.make("gtpslam_env/Highway-v0")`` for a fixed
set of seeded episodes among the env's opponents; :func:`evaluate` returns every episode's
outcome and the summary, :func:`write_outputs` writes them (CSV and markdown, atomically).

Policies (:func:`load_policy`), by spec:

- a built-in name (:data:`BUILTIN_POLICIES`): ``"random"`` (:class:`agents.RandomAgent`,
  uniform yaw rates seeded by the episode), ``"lane-keeping"`` (:class:`agents.LaneKeepingAgent`
  on the observation) and ``"nash"`` (:class:`agents.NashFeedbackAgent` for the ego: its share
  of the feedback Nash equilibrium of the drivers' game, the policy the default opponents play;
  it reads the true states of every vehicle, so it is privileged, a reference rather than a
  competitor), and ``"nash-planner"`` (:class:`agents.NashPlannerAgent`: a receding-horizon game
  solved from what the ego observes, the truth or its online estimate with
  ``ego_observation="estimate"``; :mod:`agents.nash_planner`);
- a path ending in ``.zip``: a Stable-Baselines3 model (PPO, A2C, SAC, TD3, DDPG; the algorithm
  is read from the file), acting deterministically. The env's observation mode follows the
  model's space (``Dict``: ``"dict"``, ``Box``: ``"flat"``) unless the config sets it; a model
  whose space differs from the env's (another ``normalize_observation``, other landmarks…) is an
  error;
- ``"module:callable"``: a policy factory with the opponent protocol of
  :mod:`gtpslam_env.opponents`, called ``factory(scenario, 0)`` at each episode's start (e.g.
  ``"agents.scripted:LaneKeepingAgent"``, or a function returning a closure), whose result is
  called ``policy(observation, step)`` (``policy(observation, step, world_states)`` if it has
  ``uses_world_state = True``) and returns the yaw rate [rad/s], shape ``(1,)`` (or a scalar).

A spec that does not load, and an action of another shape, NaN or infinite, raise
:class:`EvaluationError` naming the policy (and the episode's seed and step).

The evaluation protocol: episode ``j`` has seed ``seed + j`` with ``seed`` by default
:data:`EVALUATION_SEED` = 2³¹. The env draws the seeds of unseeded resets (what a training
loop that seeds only its first reset gets) in ``[0, 2³¹ − 1)``, and training scripts seed with
small integers, so the evaluation episodes are never training episodes; every policy is
evaluated on the same episodes (same scenarios, landmarks, starts and noise). Per episode:

- *finished*: truncated at the horizon (the end of the stretch), not ended by a collision or by
  leaving the road; *collision*, *off road*: how the ego's episode ended;
- *progress*: the ego's advance along the road (its reference line's arc length; ``x_end − x_0``
  on a straight road) over the distance of the full horizon ``K·v·dt`` (about 1 for a finished
  episode, on the ring too);
- *smallest gap* [m]: the smallest distance from the ego's centre to another vehicle's while
  both drove (:func:`gtpslam_env.metrics.closest_approach`);
- *return*: the sum of the env's rewards (:mod:`gtpslam_env.reward`).

The summary gives each one's mean over the episodes (a rate for the flags) with its
percentile-bootstrap 95 % interval (:func:`gtpslam_env.benchmark.stats.bootstrap_mean_ci`,
seeded: the same episodes give the same interval), and the speed (episodes/s, steps/s).
"""

from __future__ import annotations

import csv
import importlib
import inspect
import io
import json
import math
import time
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

EVALUATION_SEED = 2**31
BUILTIN_POLICIES = ("random", "lane-keeping", "nash", "nash-planner")
ENV_ID = "gtpslam_env/Highway-v0"
# (summary name, episode field, unit) of every metric, in the order the tables list them
METRICS = (
    ("finish_rate", "finished", ""),
    ("collision_rate", "collision", ""),
    ("off_road_rate", "off_road", ""),
    ("progress", "progress", ""),
    ("smallest_gap", "smallest_gap", "m"),
    ("return", "episode_return", ""),
)
# the SB3 algorithm of a saved model, by the module of its policy class
_SB3_ALGORITHMS = {"sac": "SAC", "td3": "TD3", "ddpg": "DDPG", "dqn": "DQN", "common": "PPO", "ppo": "PPO"}


class EvaluationError(ValueError):
    """A policy spec that does not load, or a policy that returns a bad action."""


@dataclass(frozen=True)
class Policy:
    """A loaded policy spec: ``make(scenario)`` gives the episode's policy (the opponent protocol).

    ``config`` holds config keys the policy needs (an SB3 model's observation mode);
    ``observation_space``: the space it was trained on (``None``: any).
    """

    name: str
    make: Callable[[Any], Any]
    config: Mapping[str, Any] = field(default_factory=dict)
    observation_space: Any = None


@dataclass(frozen=True)
class EpisodeResult:
    """One evaluation episode's outcome (see the module docstring)."""

    seed: int
    steps: int
    finished: bool
    collision: bool
    off_road: bool
    progress: float
    smallest_gap: float
    episode_return: float


@dataclass(frozen=True)
class Evaluation:
    """The outcome of :func:`evaluate`: the episodes, the summary and the speed."""

    policy: str
    scenario: str
    config: Mapping[str, Any]  # the config overrides the env was made with
    episodes: tuple[EpisodeResult, ...]
    seconds: float  # wall-clock time of the episodes (env and policy)

    @property
    def seeds(self) -> tuple[int, ...]:
        return tuple(e.seed for e in self.episodes)

    @property
    def episodes_per_s(self) -> float:
        return len(self.episodes) / self.seconds if self.seconds > 0 else math.inf

    @property
    def steps_per_s(self) -> float:
        steps = sum(e.steps for e in self.episodes)
        return steps / self.seconds if self.seconds > 0 else math.inf

    def interval(self, metric: str) -> tuple[float, float, float]:
        """``(mean, low, high)`` of summary metric ``metric`` (a name in :data:`METRICS`) over the
        episodes with a finite value (``nan`` without any), the interval the bootstrap 95 % one."""
        from gtpslam_env.benchmark.stats import bootstrap_mean_ci

        attr = {name: attr for name, attr, _ in METRICS}.get(metric)
        if attr is None:
            raise KeyError(f"unknown metric {metric!r}: expected one of {[m for m, _, _ in METRICS]}")
        values = np.array([float(getattr(e, attr)) for e in self.episodes])
        finite = values[np.isfinite(values)]
        mean = float(finite.mean()) if finite.size else math.nan
        low, high = bootstrap_mean_ci(finite)
        return mean, low, high

    def summary_row(self) -> dict[str, Any]:
        """The summary as one flat row: ``episodes``, each metric with ``_low``/``_high``, the speed."""
        row: dict[str, Any] = {"episodes": len(self.episodes)}
        for name, _, _ in METRICS:
            row[name], row[f"{name}_low"], row[f"{name}_high"] = self.interval(name)
        row["episodes_per_s"] = self.episodes_per_s
        row["steps_per_s"] = self.steps_per_s
        return row


# --- policies -------------------------------------------------------------------------


def load_policy(spec: str) -> Policy:
    """The policy of ``spec``: a built-in name, an SB3 ``.zip`` or ``module:callable`` (see the
    module docstring). Raises :class:`EvaluationError` naming the spec when it does not load."""
    if not isinstance(spec, str) or not spec:
        raise EvaluationError(f"policy spec {spec!r} is invalid: expected a non-empty string")
    if spec in BUILTIN_POLICIES:
        return _builtin(spec)
    if spec.endswith(".zip"):
        return _sb3(spec)
    if ":" in spec:
        return _factory(spec)
    raise EvaluationError(
        f"policy {spec!r} is not a built-in policy ({', '.join(BUILTIN_POLICIES)}), a Stable-Baselines3 "
        "model file (PATH.zip) or a policy factory (module:callable)"
    )


def _builtin(name: str) -> Policy:
    import agents

    cls = {
        "random": agents.RandomAgent,
        "lane-keeping": agents.LaneKeepingAgent,
        "nash": agents.NashFeedbackAgent,
        "nash-planner": agents.NashPlannerAgent,
    }[name]
    return Policy(name, lambda scenario: cls(scenario, 0))


def _factory(spec: str) -> Policy:
    module_name, _, attr = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # ImportError, or the module's own error
        raise EvaluationError(f"policy {spec!r} does not load: cannot import module {module_name!r}: {exc}") from exc
    target: Any = module
    for part in attr.split("."):
        if not part or not hasattr(target, part):
            raise EvaluationError(f"policy {spec!r} does not load: module {module_name!r} has no attribute {attr!r}")
        target = getattr(target, part)
    if not callable(target):
        raise EvaluationError(f"policy {spec!r} does not load: {attr!r} is a {type(target).__name__}, not callable")
    try:
        inspect.signature(target).bind(None, 0)
    except TypeError as exc:
        raise EvaluationError(
            f"policy {spec!r} does not load: a policy factory is called factory(scenario, agent_index): {exc}"
        ) from exc
    except ValueError:  # no signature (a builtin): try it at the first episode
        pass
    return Policy(spec, lambda scenario: target(scenario, 0))


def _sb3_algorithm(path: Path) -> str:
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
        module = data["policy_class"]["__module__"]
    except (OSError, KeyError, TypeError, ValueError, zipfile.BadZipFile) as exc:
        raise EvaluationError(f"policy {str(path)!r} does not load: not a Stable-Baselines3 model file: {exc}") from exc
    parts = module.split(".")
    name = next((_SB3_ALGORITHMS[p] for p in parts[1:] if p in _SB3_ALGORITHMS), None)
    if name is None:
        raise EvaluationError(f"policy {str(path)!r} does not load: unknown policy module {module!r}")
    return name


def _sb3(spec: str) -> Policy:
    path = Path(spec)
    if not path.is_file():
        raise EvaluationError(f"policy {spec!r} does not load: no such file")
    name = _sb3_algorithm(path)
    try:
        import stable_baselines3
    except ImportError as exc:
        raise EvaluationError(f"policy {spec!r} needs Stable-Baselines3: pip install -e '.[rl]' ({exc})") from exc
    try:
        model = getattr(stable_baselines3, name).load(path, device="cpu")
    except Exception as exc:  # a corrupt or incompatible file: SB3 raises many kinds
        raise EvaluationError(f"policy {spec!r} does not load as a {name} model: {exc}") from exc
    from gymnasium import spaces

    space = model.observation_space
    config = {"observation": "dict" if isinstance(space, spaces.Dict) else "flat"}

    def make(scenario: Any) -> Callable[[Any, int], np.ndarray]:
        def act(observation: Any, step: int | None = None) -> np.ndarray:
            action, _ = model.predict(observation, deterministic=True)
            return action

        return act

    return Policy(spec, make, config, space)


# --- evaluation -----------------------------------------------------------------------


def _action(policy: str, action: Any, seed: int, step: int) -> np.ndarray:
    where = f"at step {step} of the episode with seed {seed}"
    try:
        a = np.asarray(action, dtype=float)
    except (TypeError, ValueError) as exc:
        raise EvaluationError(f"policy {policy!r} returned {action!r} {where}: expected a yaw rate ({exc})") from exc
    if a.shape not in ((), (1,)):
        raise EvaluationError(
            f"policy {policy!r} returned an action of shape {a.shape} {where}: expected shape (1,) (a yaw rate [rad/s])"
        )
    if not np.all(np.isfinite(a)):
        raise EvaluationError(f"policy {policy!r} returned {a.tolist()} {where}: expected a finite yaw rate")
    return a.reshape(1).astype(np.float32)


def make_env(policy: Policy, scenario: str = "highway", config: Mapping[str, Any] | None = None) -> Any:
    """The Gymnasium env the evaluation runs ``policy`` in: scenario ``scenario`` with ``config``
    overrides and the keys the policy needs (a clear error if they contradict)."""
    import gymnasium as gym

    import gtpslam_env  # noqa: F401  (registers the id)
    from gtpslam_env.config import horizon, validate_config

    overrides = dict(config or {})
    if "scenario" in overrides and overrides["scenario"] != scenario:
        raise EvaluationError(f"config['scenario'] = {overrides['scenario']!r} contradicts scenario {scenario!r}")
    overrides["scenario"] = scenario
    for key, value in policy.config.items():
        if key in overrides and overrides[key] != value:
            raise EvaluationError(
                f"policy {policy.name!r} needs config[{key!r}] = {value!r}: the config sets {overrides[key]!r}"
            )
        overrides[key] = value
    steps = horizon(validate_config(overrides))
    env = gym.make(ENV_ID, config=overrides, max_episode_steps=steps)
    if policy.observation_space is not None and policy.observation_space != env.observation_space:
        env.close()
        raise EvaluationError(
            f"policy {policy.name!r} was trained on another observation space than scenario {scenario!r} with "
            f"config {overrides!r} gives (another normalize_observation, number of landmarks or vehicles?): "
            f"pass the training's config keys"
        )
    return env


def run_episode(env: Any, policy: Policy, seed: int) -> EpisodeResult:
    """Drive one episode of ``env`` (from :func:`make_env`) with seed ``seed``."""
    from gtpslam_env.config import vehicle_speeds
    from gtpslam_env.metrics import closest_approach
    from gtpslam_env.opponents import act

    observation, _ = env.reset(seed=seed)
    world = env.unwrapped
    driver = policy.make(world.scenario)
    step, total, terminated, truncated = 0, 0.0, False, False
    while not (terminated or truncated):
        action = _action(policy.name, act(driver, observation, step, world.states), seed, step)
        observation, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        step += 1
    log, cfg = world.episode_log, world.config
    states = log.states
    full = world.scenario.horizon * float(vehicle_speeds(cfg)[0]) * float(cfg["dt"])
    gap = closest_approach(states, world.sim.finish_steps, vehicle=0)[0]
    return EpisodeResult(
        seed=int(seed),
        steps=step,
        finished=bool(truncated and not terminated),
        collision=bool(info["collision"]),
        off_road=bool(info["off_road"]),
        progress=float(world.scenario.road.progress(states[0, :-1], states[0, 1:]).sum() / full),  # along a ring too
        smallest_gap=float(gap),
        episode_return=total,
    )


def evaluation_seeds(episodes: int, seed: int | None = None) -> list[int]:
    """The protocol's seeds: ``seed + j`` for ``j < episodes`` (``seed`` default :data:`EVALUATION_SEED`)."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise EvaluationError(f"episodes = {episodes!r} is invalid: expected a positive integer")
    base = EVALUATION_SEED if seed is None else seed
    if isinstance(base, bool) or not isinstance(base, int) or base < 0:
        raise EvaluationError(f"seed = {seed!r} is invalid: expected a non-negative integer")
    return [base + j for j in range(episodes)]


def evaluate(
    policy: Policy | str,
    *,
    scenario: str = "highway",
    episodes: int = 100,
    seed: int | None = None,
    config: Mapping[str, Any] | None = None,
    progress: Callable[[int, EpisodeResult], None] | None = None,
) -> Evaluation:
    """Evaluate ``policy`` (a :class:`Policy` or a spec for :func:`load_policy`) on ``episodes``
    episodes of ``scenario`` (seeds :func:`evaluation_seeds`), with ``config`` overrides (e.g.
    ``{"ego_observation": "estimate", "online_estimator": "gtp-slam-online"}``).
    ``progress(j, result)`` is called after each episode."""
    if isinstance(policy, str):
        policy = load_policy(policy)
    seeds = evaluation_seeds(episodes, seed)
    env = make_env(policy, scenario, config)
    results = []
    try:
        start = time.perf_counter()
        for j, s in enumerate(seeds):
            results.append(run_episode(env, policy, s))
            if progress is not None:
                progress(j, results[-1])
        seconds = time.perf_counter() - start
    finally:
        env.close()
    overrides = {k: v for k, v in (config or {}).items() if k != "scenario"}
    return Evaluation(policy.name, scenario, {**overrides, **policy.config}, tuple(results), seconds)


# --- outputs --------------------------------------------------------------------------


def summary_table(evaluations: Sequence[Evaluation]) -> str:
    """The markdown table of one row per evaluation: each metric's mean and 95 % interval."""
    head = "| policy | scenario | episodes | " + " | ".join(_label(name, unit) for name, _, unit in METRICS)
    lines = [head + " | episodes/s |", "|" + "---|" * (len(METRICS) + 4)]
    for ev in evaluations:
        row = ev.summary_row()
        cells = [_cell(name, row) for name, _, _ in METRICS]
        task = ev.config.get("task")
        where = ev.scenario if task is None else f"{ev.scenario} (task {task})"
        lines.append(
            f"| {ev.policy} | {where} | {row['episodes']} | " + " | ".join(cells) + f" | {row['episodes_per_s']:.2f} |"
        )
    return "\n".join(lines)


def _label(name: str, unit: str) -> str:
    text = name.replace("_", " ")
    return f"{text} [{unit}]" if unit else text


def _cell(name: str, row: Mapping[str, Any]) -> str:
    value, low, high = row[name], row[f"{name}_low"], row[f"{name}_high"]
    if not math.isfinite(value):
        return "–"
    if name.endswith("_rate"):
        return f"{value:.0%} [{low:.0%}, {high:.0%}]"
    digits = 2 if name == "progress" else 1
    return f"{value:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def write_outputs(evaluation: Evaluation, out: str | Path, command: str | None = None) -> list[Path]:
    """Write ``episodes.csv`` (one row per episode), ``summary.csv`` (one row) and ``summary.md``
    into ``out``, each atomically, all after the evaluation is complete (so an interrupted
    evaluation leaves the directory as it was). Returns the paths."""
    from gtpslam_env.atomic import atomic_write_text

    out = Path(out)
    episodes = io.StringIO()
    fields = list(asdict(evaluation.episodes[0]))
    w = csv.DictWriter(episodes, fieldnames=fields)
    w.writeheader()
    w.writerows(asdict(e) for e in evaluation.episodes)
    summary = io.StringIO()
    row = {"policy": evaluation.policy, "scenario": evaluation.scenario, **evaluation.summary_row()}
    w = csv.DictWriter(summary, fieldnames=list(row))
    w.writeheader()
    w.writerow(row)
    seeds = evaluation.seeds
    md = io.StringIO()
    md.write(f"# Evaluation of `{evaluation.policy}` on scenario `{evaluation.scenario}`\n\n")
    if command:
        md.write(f"Command:\n\n```\n{command}\n```\n\n")
    md.write(
        f"{len(seeds)} episodes, seeds {seeds[0]}..{seeds[-1]} (the evaluation protocol: "
        "`gtpslam_env.evaluation`); config overrides "
        f"`{json.dumps(dict(evaluation.config), sort_keys=True)}`. Means over the episodes with "
        f"percentile-bootstrap 95 % intervals. {evaluation.seconds:.1f} s: {evaluation.episodes_per_s:.2f} "
        f"episodes/s, {evaluation.steps_per_s:.0f} steps/s.\n\n"
    )
    md.write(summary_table([evaluation]) + "\n")
    paths = [out / "episodes.csv", out / "summary.csv", out / "summary.md"]
    for path, text in zip(paths, (episodes.getvalue(), summary.getvalue(), md.getvalue()), strict=True):
        atomic_write_text(path, text)
    return paths
