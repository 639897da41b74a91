"""Minari datasets of the Nash drivers: the ego's Gymnasium view of feedback-Nash episodes.

:func:`make_minari_datasets` (``gtpslam dataset minari --scenario highway --episodes 1000
--policy nash``) writes two `Minari <https://minari.farama.org>`_ datasets per scenario:

- ``gtpslam/<scenario>/nash-v0``: the ego (``vehicle_0``) plays its own share of the feedback
  Nash equilibrium (:class:`agents.feedback.NashFeedbackAgent`: ``u = ū − P(x − x̄)`` on the
  true states) among the env's default opponents (``"feedback"``, the other shares);
- ``gtpslam/<scenario>/nash-noisy-v0``: the same worlds (the same seeds), with Gaussian noise
  of σ ``action_noise`` [rad/s] (default :data:`ACTION_NOISE`) added to each expert action
  (clipped to the action bound); the actions recorded are the ones applied.

Each episode records what the env emits, whatever its config (dict or flat observation,
normalised or not): observations (``K + 1``), actions, rewards, terminations and
truncations; the episode's seed is its Minari ``seed``. Metadata: ``env_spec`` and
``eval_env`` (the registered id, ``gtpslam_env/Highway-v0`` etc., with the env's full
validated config as its ``config`` kwarg, so ``dataset.recover_environment()`` rebuilds
exactly that env), ``ref_min_score`` (the mean return of the uniform random policy over
``min(episodes, 100)`` episodes), ``ref_max_score`` (the expert's mean return: the
``nash-v0`` episodes'), ``algorithm_name``, ``code_permalink``, ``requirements`` and a
description. Seeds: :func:`gtpslam_env.datasets.seeds.minari_seed` of the scenario's name
(random reference: ``<scenario>/random``), so they repeat none of the benchmark's or the
estimation splits'.

Everything is local: ``root`` (or ``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``)
is where the datasets are written and where ``minari.load_dataset(id)`` finds them; no
network is used. Needs ``pip install "gtpslam-env[datasets]"`` (``minari[hdf5]``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env.datasets.seeds import minari_seed

ACTION_NOISE = 0.05  # [rad/s] σ of the noisy variant's action noise (the yaw-rate bound is 0.5)
NAMESPACE = "gtpslam"
CODE_PERMALINK = "gtpslam_env/datasets/nash_minari.py"  # in the gtpslam-env source tree (no public remote yet)
RANDOM_EPISODES = 100


class MinariError(ValueError):
    """A Minari dataset cannot be written (it exists, a bad argument, the scenario's expert fails)."""


@dataclass(frozen=True)
class Written:
    """One Minari dataset written: its id, size, the scores and how long it took [s]."""

    dataset_id: str
    episodes: int
    steps: int
    mean_return: float
    finish_rate: float
    ref_min_score: float
    ref_max_score: float
    seconds: float


def dataset_ids(scenario: str) -> tuple[str, str]:
    """The ids of ``scenario``'s datasets: ``gtpslam/<scenario>/nash-v0`` and ``…/nash-noisy-v0``."""
    return f"{NAMESPACE}/{scenario}/nash-v0", f"{NAMESPACE}/{scenario}/nash-noisy-v0"


@contextmanager
def datasets_root(root: str | os.PathLike | None) -> Iterator[Path]:
    """Set ``MINARI_DATASETS_PATH`` to ``root`` inside the block (None: leave it); yields the folder used."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    if root is not None:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(root).resolve())
    try:
        yield Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))
    finally:
        if root is not None:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old


def make_env(scenario: str, config: dict[str, Any] | None = None):
    """The scenario's registered single-agent env with its full validated config (what ``eval_env`` records)."""
    import gymnasium as gym

    from gtpslam_env.config import validate_config
    from gtpslam_env.scenarios import SCENARIOS

    if scenario not in SCENARIOS:
        raise MinariError(f"scenario {scenario!r} is unknown: expected one of {', '.join(SCENARIOS)}")
    overrides = dict(config or {})
    if overrides.get("scenario", scenario) != scenario:
        raise MinariError(f"config['scenario'] = {overrides['scenario']!r} contradicts --scenario {scenario!r}")
    full = validate_config({**overrides, "scenario": scenario})
    return gym.make(SCENARIOS[scenario].gym_id, config=full)


def expert_policy(env) -> Callable[[Any, dict[str, Any]], np.ndarray]:
    """The ego's feedback Nash share in ``env`` (after its reset): ``policy(observation, info) -> action``."""
    from agents.feedback import NashFeedbackAgent

    agent = NashFeedbackAgent(env.unwrapped.scenario, 0)
    return lambda observation, info: agent(observation, info["step"], env.unwrapped.states)


def play(env, seed: int, policy: str, action_noise: float = 0.0) -> dict[str, Any]:
    """One episode of ``env`` from ``seed`` with ``policy`` (``"nash"`` or ``"random"``): the arrays a
    Minari episode holds, its return and whether the ego drove to the end (not terminated)."""
    observation, info = env.reset(seed=seed)
    space = env.action_space
    if policy == "nash":
        act = expert_policy(env)
    elif policy == "random":
        space.seed(seed)
        act = lambda observation, info: space.sample()  # noqa: E731
    else:
        raise MinariError(f"policy {policy!r} is unknown: expected 'nash' or 'random'")
    noise = np.random.default_rng([seed % (1 << 63), 1]) if action_noise else None
    observations, actions, rewards, terminations, truncations = [observation], [], [], [], []
    done = False
    while not done:
        action = np.asarray(act(observation, info), dtype=np.float32)
        if noise is not None:
            action = np.clip(action + noise.normal(0.0, action_noise, action.shape), space.low, space.high)
            action = action.astype(np.float32)
        observation, reward, terminated, truncated, info = env.step(action)
        observations.append(observation)
        actions.append(action)
        rewards.append(float(reward))
        terminations.append(bool(terminated))
        truncations.append(bool(truncated))
        done = terminated or truncated
    if isinstance(observations[0], dict):
        stacked: Any = {key: np.stack([o[key] for o in observations]) for key in observations[0]}
    else:
        stacked = np.stack(observations)
    return {
        "observations": stacked,
        "actions": np.stack(actions),
        "rewards": rewards,
        "terminations": terminations,
        "truncations": truncations,
        "return": float(np.sum(rewards)),
        "finished": not terminations[-1],
    }


def requirements() -> list[str]:
    """The packages (pinned to the versions installed) a user needs to recover the env."""
    from gtpslam_env.datasets.make import versions

    v = versions()
    return [f"{name}=={v[name]}" for name in ("gtpslam-env", "highway-env", "gymnasium") if v[name] != "absent"]


def make_minari_datasets(
    scenario: str,
    episodes: int,
    *,
    root: str | os.PathLike | None = None,
    config: dict[str, Any] | None = None,
    action_noise: float | None = None,
    force: bool = False,
    progress: Callable[[str], None] | None = None,
) -> list[Written]:
    """Write ``scenario``'s ``nash-v0`` and ``nash-noisy-v0`` datasets of ``episodes`` episodes each into
    ``root`` (see the module doc); returns what was written. :class:`MinariError` if a dataset of that
    id exists (``force`` replaces it) or an argument is bad."""
    import minari
    from minari.data_collector.episode_buffer import EpisodeBuffer

    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise MinariError(f"episodes = {episodes!r} is invalid: expected an integer >= 1")
    sigma = ACTION_NOISE if action_noise is None else float(action_noise)
    if not sigma > 0 or not np.isfinite(sigma):
        raise MinariError(f"action noise σ = {action_noise!r} is invalid: expected a number > 0 [rad/s]")
    env = make_env(scenario, config)
    written = []
    with datasets_root(root) as folder:
        ids = dataset_ids(scenario)
        local = minari.list_local_datasets()
        for dataset_id in ids:
            if dataset_id in local:
                if not force:
                    raise MinariError(f"{folder / dataset_id} exists: pass force (--force) to replace it")
                minari.delete_dataset(dataset_id)
        random_returns = [
            play(env, minari_seed(f"{scenario}/random", i), "random")["return"]
            for i in range(min(episodes, RANDOM_EPISODES))
        ]
        ref_min = float(np.mean(random_returns))
        seeds = [minari_seed(scenario, i) for i in range(episodes)]
        ref_max = None
        for dataset_id, noise in zip(ids, (0.0, sigma), strict=True):
            t0 = time.perf_counter()
            buffers, returns, finished = [], [], []
            for i, seed in enumerate(seeds):
                ep = play(env, seed, "nash", noise)
                buffers.append(
                    EpisodeBuffer(
                        id=i,
                        seed=seed,
                        observations=ep["observations"],
                        actions=ep["actions"],
                        rewards=ep["rewards"],
                        terminations=ep["terminations"],
                        truncations=ep["truncations"],
                    )
                )
                returns.append(ep["return"])
                finished.append(ep["finished"])
                if progress is not None and (i + 1) % max(1, episodes // 10) == 0:
                    progress(f"{dataset_id}: {i + 1}/{episodes} episodes")
            if ref_max is None:
                ref_max = float(np.mean(returns))  # the expert's own mean return
            what = "the ego's feedback Nash share" + (f" with N(0, {noise:g}²) action noise" if noise else "")
            minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=env.spec,
                eval_env=env.spec,
                algorithm_name="feedback Nash equilibrium (agents.feedback.NashFeedbackAgent)"
                + (f" + Gaussian action noise σ={noise:g} rad/s" if noise else ""),
                code_permalink=CODE_PERMALINK,
                author="gtpslam-env",
                ref_min_score=ref_min,
                ref_max_score=ref_max,
                description=(
                    f"gtpslam-env {scenario}: {episodes} episodes of the ego (vehicle_0) playing {what}, among the "
                    "env's feedback-Nash opponents. ref_min_score: uniform random policy; ref_max_score: the "
                    "noise-free expert's mean return."
                ),
                requirements=requirements(),
            )
            written.append(
                Written(
                    dataset_id=dataset_id,
                    episodes=episodes,
                    steps=int(sum(len(b.rewards) for b in buffers)),
                    mean_return=float(np.mean(returns)),
                    finish_rate=float(np.mean(finished)),
                    ref_min_score=ref_min,
                    ref_max_score=ref_max,
                    seconds=time.perf_counter() - t0,
                )
            )
    env.close()
    return written
