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
    # [m/s²] the hardest braking of an opponent while it drove (the speed channel; 0 at constant speed)
    max_braking: float = 0.0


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
            "max_braking_default": float(max(e.max_braking for e in default)),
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
    braking = 0.0
    if log.controls.ndim == 3 and log.steps > 0:  # the speed channel: the speeds over the steps, from v_{−1}
        from gtpslam_env.dynamics import acceleration_of

        v = log.speeds
        before = np.concatenate([log.true_game.initial_speed[:, None], v[:, :-1]], axis=1)
        accel = acceleration_of(before, v, log.dt)[1:]
        drove = np.arange(log.steps)[None, :] < finish[1:, None]
        braking = float(max(0.0, -accel[drove].min())) if drove.any() else 0.0
    return AggressiveEpisode(
        seed=int(seed),
        opponent=str(cfg["opponent"]),
        collided=collided,
        ego_collided=any(0 in p for p in pairs),
        off_road=bool(np.any(off[1:])),
        ego_gap=float(min(ego_pairs)) if ego_pairs else float("inf"),
        target=ego.target_vehicle,
        steps=int(log.steps),
        max_braking=braking,
    )


def _play_log(scenario: str, aggressive: str, opponent: str, seed: int, config: Mapping[str, Any] | None):
    """The episode log and scenario of one :func:`play_aggressive` episode."""
    import gymnasium as gym

    cfg = validate_config({**dict(config or {}), "opponent": opponent, "scenario": scenario})
    env = gym.make(SCENARIOS[scenario].gym_id, config=cfg)
    try:
        observation, _ = env.reset(seed=int(seed))
        world = env.unwrapped
        ego = aggressive_class(aggressive)(world.scenario, 0)
        done, k = False, 0
        while not done:
            observation, _, terminated, truncated, _ = env.step(ego(observation, k, world.states))
            done, k = terminated or truncated, k + 1
        return world.episode_log, world.scenario, ego.target_vehicle
    finally:
        env.close()


@dataclass(frozen=True)
class KnownEgoResponse:
    """The other drivers' equilibrium answer to a fixed (known) aggressive ego trajectory, one seed."""

    seed: int
    longitudinal: str
    collided: bool  # two vehicles' rectangles overlapped at some step
    ego_collided: bool  # the ego was one of them
    ego_gap: float  # [m] the smallest ego–other centre distance
    converged: bool  # the best responses stopped moving (tol 1 cm)
    rounds: int
    speed_range: tuple[float, float]  # [m/s] the others' lowest and highest speed (constant: their speeds)
    max_braking: float  # [m/s²] the others' hardest deceleration (0 at constant speed)


def known_ego_response(
    scenario: str,
    aggressive: str,
    seed: int,
    longitudinal: str,
    config: Mapping[str, Any] | None = None,
    *,
    max_rounds: int = 30,
    tol: float = 0.01,
    replay: tuple | None = None,
) -> KnownEgoResponse:
    """One seed of :func:`measure_known_ego` (``replay``: the ``(log, scenario, target)`` of the replay's
    episode, to share between the longitudinal models)."""
    from dataclasses import replace as dc_replace
    from types import SimpleNamespace

    from gtpslam_env import dynamics
    from gtpslam_env.interaction import _contacts
    from gtpslam_env.solver.ibr import best_response, trajectory_change

    if longitudinal not in dynamics.LONGITUDINAL:
        raise ConfigError(f"longitudinal {longitudinal!r} is unknown: expected one of {dynamics.LONGITUDINAL}")
    log, _, _ = replay if replay is not None else _play_log(scenario, aggressive, REPLAY, seed, config)
    cfg = validate_config({**dict(config or {}), "scenario": scenario})
    base = log.true_game  # cut to the steps the episode ran
    states = np.array(log.states, dtype=float)
    yaw = np.array(log.controls, dtype=float)
    if longitudinal == "acceleration":
        game = dc_replace(
            base,
            longitudinal="acceleration",
            sigma_speed=float(cfg["sigma_speed"]),
            sigma_accel=float(cfg["sigma_accel"]),
            initial_speed=base.speed.copy(),
        )
        controls = np.stack([yaw, np.broadcast_to(base.speed[:, None], yaw.shape)], axis=-1)
    else:
        game = base
        controls = yaw
    n = game.n_players
    # the replayed trajectories of the others, rolled out without the world's process noise
    for i in range(1, n):
        states[i] = dynamics.rollout_controls(states[i, 0], controls[i], game.speed[i], game.dt, game.longitudinal)
    converged, rounds = False, 0
    while rounds < max_rounds:
        rounds += 1
        change = 0.0
        for i in range(1, n):  # the ego (0) is held at its trajectory
            br = best_response(i, game, states, controls)
            change = max(change, float(trajectory_change(states[i], br.states[i])))
            states, controls = br.states, br.controls
        if change < tol:
            converged = True
            break
    pairs, _ = _contacts(SimpleNamespace(states=states, finish_steps=np.full(n, -1)))
    d = np.hypot(*(states[1:, :, :2] - states[:1, :, :2]).transpose(2, 0, 1))
    if game.speed_channel:
        v = controls[1:, :, 1]
        accel = np.diff(np.concatenate([game.initial_speed[1:, None], v], axis=1), axis=1) / game.dt
        speed_range, braking = (float(v.min()), float(v.max())), float(max(0.0, -accel.min()))
    else:
        speed_range, braking = (float(game.speed[1:].min()), float(game.speed[1:].max())), 0.0
    return KnownEgoResponse(
        seed=int(seed),
        longitudinal=longitudinal,
        collided=bool(len(pairs)),
        ego_collided=bool(np.any(pairs[:, 0] == 0)) if len(pairs) else False,
        ego_gap=float(d.min()),
        converged=converged,
        rounds=rounds,
        speed_range=speed_range,
        max_braking=braking,
    )


def measure_known_ego(
    scenario: str,
    aggressive: str,
    seeds: int | Sequence[int] = 6,
    config: Mapping[str, Any] | None = None,
) -> dict[str, tuple[KnownEgoResponse, ...]]:
    """The other drivers' equilibrium answer to the replay's aggressive ego, held fixed and known to them,
    with constant speeds and with the speed channel (module docstring), on the same seeds; with the
    replay's own episodes under ``"replay"`` (as :class:`AggressiveEpisode`)."""
    aggressive_class(aggressive)
    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r}: expected one of {', '.join(SCENARIOS)}")
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    out: dict[str, list] = {"replay": [], "constant": [], "acceleration": []}
    for s in seed_list:
        played = _play_log(scenario, aggressive, REPLAY, s, config)
        out["replay"].append(play_aggressive(scenario, aggressive, REPLAY, s, config))
        for longitudinal in ("constant", "acceleration"):
            out[longitudinal].append(known_ego_response(scenario, aggressive, s, longitudinal, config, replay=played))
    return {key: tuple(value) for key, value in out.items()}


def format_known_ego(scenario: str, aggressive: str, result: Mapping[str, Sequence[Any]]) -> str:
    """The printed rows of :func:`measure_known_ego`: per seed, then the totals."""
    head = (
        f"{'scenario':<11} {'ego':<9} {'seed':>4} {'replay':>6} {'constant':>8} {'gap [m]':>7} "
        f"{'speed ch.':>9} {'gap [m]':>7} {'v range [m/s]':>13} {'brake':>6} {'conv':>5}"
    )
    lines = [head, "-" * len(head)]
    for r, c, a in zip(result["replay"], result["constant"], result["acceleration"], strict=True):
        lines.append(
            f"{scenario:<11} {aggressive:<9} {r.seed:>4} {'hit' if r.collided else '-':>6} "
            f"{'hit' if c.collided else '-':>8} {c.ego_gap:>7.2f} {'hit' if a.collided else '-':>9} {a.ego_gap:>7.2f} "
            f"{a.speed_range[0]:>6.1f}–{a.speed_range[1]:<6.1f} {a.max_braking:>6.2f} "
            f"{('y' if c.converged else 'n') + '/' + ('y' if a.converged else 'n'):>5}"
        )
    totals = {key: sum(e.collided for e in result[key]) for key in ("replay", "constant", "acceleration")}
    lines.append(
        f"{scenario:<11} {aggressive:<9} {'all':>4} {totals['replay']:>6} {totals['constant']:>8} {'':>7} "
        f"{totals['acceleration']:>9}"
    )
    return "\n".join(lines)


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
    # the replay plays the equilibrium open loop: the default opponents' options are not its own
    replay_config = {k: v for k, v in dict(config or {}).items() if k != "opponent_options"}
    episodes = {
        name: tuple(play_aggressive(scenario, aggressive, name, s, cfg, ego_options) for s in seed_list)
        for name, cfg in ((default, config), (REPLAY, replay_config))
    }
    return AvoidanceResult(scenario, aggressive, str(default), episodes)


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The printed table of :meth:`AvoidanceResult.summary` rows."""
    head = (
        f"{'scenario':<11} {'ego':<9} {'seeds':>5} {'target':>6} {'opponents':<14} {'collide':>7} "
        f"{'ego':>4} {'offroad':>7} {'gap [m]':>7} {'replay':>6} {'ego':>4} {'offroad':>7} {'gap [m]':>7} "
        f"{'avoided':>8} {'brake':>6}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        avoided = "n/a" if np.isnan(r["avoided"]) else f"{100 * r['avoided']:.0f} %"
        lines.append(
            f"{r['scenario']:<11} {r['aggressive']:<9} {r['seeds']:>5} {r['targeted']:>6} "
            f"{r['default_opponent']:<14} {r['collisions_default']:>7} {r['ego_collisions_default']:>4} "
            f"{r['off_road_default']:>7} {r['ego_gap_default']:>7.2f} {r['collisions_replay']:>6} "
            f"{r['ego_collisions_replay']:>4} {r['off_road_replay']:>7} {r['ego_gap_replay']:>7.2f} {avoided:>8} "
            f"{r.get('max_braking_default', 0.0):>6.2f}"
        )
    return "\n".join(lines)
