"""Helpers of the environment tests: drive whole episodes and compare their records."""

from __future__ import annotations

from dataclasses import fields, is_dataclass
from typing import Any

import numpy as np

import gtpslam_env
from agents import LaneKeepingAgent


def lane_keeping_drivers(env) -> dict[str, LaneKeepingAgent]:
    """One lane-keeping driver per agent of a reset ParallelEnv."""
    return {agent: LaneKeepingAgent(env.scenario, i) for i, agent in enumerate(env.possible_agents)}


def run_parallel(config: dict | None = None, seed: int = 0, drivers: str = "lane-keeping") -> tuple[list, Any]:
    """Play one episode of the ParallelEnv; returns the per-step records and the episode log.

    ``drivers``: ``"lane-keeping"``, ``"zero"`` (zero yaw rate) or ``"random"`` (seeded by ``seed``).
    """
    env = gtpslam_env.parallel_env(config=config)
    observations, infos = env.reset(seed=seed)
    records: list = [(observations, infos)]
    policy = lane_keeping_drivers(env) if drivers == "lane-keeping" else None
    rng = np.random.default_rng(seed)
    while env.agents:
        if drivers == "lane-keeping":
            actions = {a: policy[a](observations[a]) for a in env.agents}
        elif drivers == "random":
            actions = {a: rng.uniform(-0.5, 0.5, 1).astype(np.float32) for a in env.agents}
        else:
            actions = {a: np.zeros(1, dtype=np.float32) for a in env.agents}
        observations, *rest = env.step(actions)
        records.append((observations, *rest))
    return records, env.episode_log


def assert_same(a: Any, b: Any, path: str = "") -> None:
    """Exact equality of nested dicts / lists / tuples / dataclasses / arrays / scalars."""
    if is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), path
        for f in fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{path}: keys {a.keys()} != {b.keys()}"
        for key in a:
            assert_same(a[key], b[key], f"{path}[{key!r}]")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, path
        assert np.array_equal(a, b), f"{path}: arrays differ"
    else:
        assert a == b, f"{path}: {a!r} != {b!r}"


def logs_equal(a, b) -> None:
    """Exact equality of two episode logs (every field)."""
    assert_same(a, b, "log")


class StepRecorder:
    """An opponent built through ``from_scenario`` that records the steps it is called at."""

    built: list[StepRecorder] = []

    def __init__(self, agent_index: int, rate: float) -> None:
        self.agent_index, self.rate, self.steps = agent_index, rate, []

    @classmethod
    def from_scenario(cls, scenario, agent_index: int, *, rate: float = 0.0) -> StepRecorder:
        policy = cls(agent_index, rate)
        cls.built.append(policy)
        return policy

    def __call__(self, observation, step: int) -> np.ndarray:
        self.steps.append(step)
        return np.array([self.rate])


class WorldStateRecorder(StepRecorder):
    """An opponent that asks for the world state (``uses_world_state``) and records it."""

    uses_world_state = True
    built: list[WorldStateRecorder] = []

    def __init__(self, agent_index: int, rate: float) -> None:
        super().__init__(agent_index, rate)
        self.world_states: list[np.ndarray] = []

    def __call__(self, observation, step: int, world_states: np.ndarray) -> np.ndarray:
        self.world_states.append(np.array(world_states))
        return super().__call__(observation, step)
