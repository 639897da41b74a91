"""Do the other drivers get out of the way of an aggressive ego? ``gtpslam scenario NAME --aggressive KIND``.

The ego (vehicle 0 of the Gymnasium env) is a scripted aggressive driver (:data:`AGGRESSIVE`):

- ``cut-in`` (:class:`agents.CutInAgent`): steers into the adjacent lane beside the nearest vehicle
  there, and holds that lane;
- ``tailgate`` (:class:`agents.TailgateAgent`): moves into the lane of the nearest slower vehicle
  ahead and holds it, closing the gap at the speed difference (it cannot brake).

Each seed is played twice, with the same world (starts, noise): once with the scenario's default
opponents (``config["opponent"]``, the feedback Nash strategies ``"feedback"``, which react to
the true states, the ego's included) and once with the open-loop replay of the equilibrium
(``opponent="open-loop"``: each opponent replays its share of the equilibrium solved from the true
starts, blind to what the ego does). A seed *collides* if two vehicles touched while both drove
(the ego or any other pair: a dodge into a third car is no avoidance). The opponents *avoid* the
fraction ``1 − collisions(default) / collisions(replay)`` of the replay's collisions (undefined
when the replay never collides). Also counted: seeds where an opponent left the road (a dodge off
the road), and the smallest ego–other gap.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.scenarios import SCENARIOS

# name -> (module, class) of the aggressive ego policies
AGGRESSIVE: dict[str, tuple[str, str]] = {
    "cut-in": ("agents.scripted", "CutInAgent"),
    "tailgate": ("agents.scripted", "TailgateAgent"),
}
REPLAY = (
    "open-loop"  # the open-loop replay of the equilibrium, the reference the default opponents are measured against
)


@dataclass(frozen=True)
class AggressiveEpisode:
    """One seed played with an aggressive ego against one kind of opponents."""

    seed: int
    opponent: str
    collided: bool  # two vehicles (the ego or others) touched while both drove
    ego_collided: bool  # the ego was one of them
    off_road: bool  # an opponent left the road
    ego_gap: float  # [m] the smallest centre distance between the ego and another vehicle while both drove
    target: int | None  # the vehicle the ego went for (None: it found none and kept its lane plan)
    steps: int  # how many steps the episode ran


@dataclass(frozen=True)
class AvoidanceResult:
    """An aggressive ego's seeds against the default opponents and against the replay."""

    scenario: str
    aggressive: str
    default_opponent: str
    episodes: Mapping[str, tuple[AggressiveEpisode, ...]]  # opponent name -> its seeds

    def collisions(self, opponent: str) -> int:
        """Seeds with a collision against ``opponent``."""
        return sum(e.collided for e in self.episodes[opponent])

    @property
    def avoided(self) -> float:
        """The fraction of the replay's collisions the default opponents avoid (NaN if the replay has none)."""
        replay = self.collisions(REPLAY)
        if replay == 0:
            return float("nan")
        return 1.0 - self.collisions(self.default_opponent) / replay

    def summary(self) -> dict[str, Any]:
        """The printed row."""
        default, replay = self.episodes[self.default_opponent], self.episodes[REPLAY]
        return {
            "scenario": self.scenario,
            "aggressive": self.aggressive,
            "seeds": len(default),
            "default_opponent": self.default_opponent,
            "targeted": sum(e.target is not None for e in default),
            "collisions_default": self.collisions(self.default_opponent),
            "collisions_replay": self.collisions(REPLAY),
            "ego_collisions_default": sum(e.ego_collided for e in default),
            "ego_collisions_replay": sum(e.ego_collided for e in replay),
            "off_road_default": sum(e.off_road for e in default),
            "off_road_replay": sum(e.off_road for e in replay),
            "ego_gap_default": float(np.median([e.ego_gap for e in default])),
            "ego_gap_replay": float(np.median([e.ego_gap for e in replay])),
            "avoided": self.avoided,
        }


def aggressive_class(name: str) -> type:
    """The ego policy class of aggressive kind ``name`` (:class:`ConfigError` for an unknown one)."""
    if name not in AGGRESSIVE:
        raise ConfigError(f"aggressive ego {name!r} is unknown: expected one of {', '.join(map(repr, AGGRESSIVE))}")
    module, attr = AGGRESSIVE[name]
    return getattr(importlib.import_module(module), attr)


def play_aggressive(
    scenario: str,
    aggressive: str,
    opponent: str | None,
    seed: int,
    config: Mapping[str, Any] | None = None,
    ego_options: Mapping[str, Any] | None = None,
) -> AggressiveEpisode:
    """One episode of the Gymnasium env of ``scenario`` with the aggressive ego ``aggressive`` and
    ``config["opponent"] = opponent`` (``None``: the config's, i.e. the default opponents)."""
    import gymnasium as gym

    from gtpslam_env.interaction import episode_events, smallest_gap

    cfg = dict(config or {})
    if opponent is not None:
        cfg["opponent"] = opponent
    cfg = validate_config({**cfg, "scenario": scenario})
    env = gym.make(SCENARIOS[scenario].gym_id, config=cfg)
    try:
        observation, _ = env.reset(seed=int(seed))
        world = env.unwrapped
        ego = aggressive_class(aggressive)(world.scenario, 0, **dict(ego_options or {}))
        done, k = False, 0
        while not done:
            action = ego(observation, k, world.states)
            observation, _, terminated, truncated, info = env.step(action)
            done, k = terminated or truncated, k + 1
        log = world.episode_log
        collided, pairs, off = episode_events(log, world.scenario)
    finally:
        env.close()
    states, finish = log.states, log.finish_steps
    ego_pairs = [smallest_gap(states[[0, j]], finish[[0, j]]) for j in range(1, states.shape[0])]
    return AggressiveEpisode(
        seed=int(seed),
        opponent=str(cfg["opponent"]),
        collided=collided,
        ego_collided=any(0 in p for p in pairs),
        off_road=bool(np.any(off[1:])),
        ego_gap=float(min(ego_pairs)) if ego_pairs else float("inf"),
        target=ego.target_vehicle,
        steps=int(log.steps),
    )


def measure_avoidance(
    scenario: str,
    aggressive: str,
    seeds: int | Sequence[int] = 50,
    config: Mapping[str, Any] | None = None,
    ego_options: Mapping[str, Any] | None = None,
) -> AvoidanceResult:
    """Play ``seeds`` (a count: seeds 0…N−1, or the seeds) of ``scenario`` with the aggressive ego
    against the default opponents (the config's ``opponent``) and against the open-loop replay
    (``"open-loop"``); see the module docstring."""
    aggressive_class(aggressive)
    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r}: expected one of {', '.join(SCENARIOS)}")
    default = validate_config({**(config or {}), "scenario": scenario})["opponent"]
    if default == REPLAY:
        raise ConfigError(f"config['opponent'] = {REPLAY!r} is the replay itself: the default opponents must differ")
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    if not seed_list:
        raise ConfigError("no seeds: expected at least one")
    episodes = {
        name: tuple(play_aggressive(scenario, aggressive, name, s, config, ego_options) for s in seed_list)
        for name in (default, REPLAY)
    }
    return AvoidanceResult(scenario, aggressive, str(default), episodes)


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The printed table of :meth:`AvoidanceResult.summary` rows."""
    head = (
        f"{'scenario':<11} {'ego':<9} {'seeds':>5} {'target':>6} {'opponents':<14} {'collide':>7} "
        f"{'ego':>4} {'offroad':>7} {'gap [m]':>7} {'replay':>6} {'ego':>4} {'offroad':>7} {'gap [m]':>7} "
        f"{'avoided':>8}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        avoided = "n/a" if np.isnan(r["avoided"]) else f"{100 * r['avoided']:.0f} %"
        lines.append(
            f"{r['scenario']:<11} {r['aggressive']:<9} {r['seeds']:>5} {r['targeted']:>6} "
            f"{r['default_opponent']:<14} {r['collisions_default']:>7} {r['ego_collisions_default']:>4} "
            f"{r['off_road_default']:>7} {r['ego_gap_default']:>7.2f} {r['collisions_replay']:>6} "
            f"{r['ego_collisions_replay']:>4} {r['off_road_replay']:>7} {r['ego_gap_replay']:>7.2f} {avoided:>8}"
        )
    return "\n".join(lines)
