"""How much the drivers of a scenario interact: ``python -m gtpslam_env scenario NAME [--seeds N]``.

Per seed, the scenario's true game (:func:`gtpslam_env.scenario.make_scenario`) is solved twice
from the same true starts: the open-loop Nash equilibrium (IBR, as the drivers play it) and the
same game with the interaction terms off (:meth:`gtpslam_env.game.Game.without_interactions`:
each driver's plan if nobody else were on the road). A vehicle's **departure** is the largest
distance, over the horizon, between its equilibrium and its non-interacting positions: what the
game moved it. The episode is then played with the default drivers (:func:`agents.play_episode`)
and scored for its smallest gap, lane changes and collisions.

Printed per scenario: the smallest centre-to-centre gap between two driving vehicles (the
played episodes' minimum), the departures (median and maximum over every vehicle of every
seed), the lane changes per episode, and in how many seeds two equilibrium drivers collided.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from gtpslam_env.config import validate_config
from gtpslam_env.scenarios import SCENARIOS


@dataclass(frozen=True)
class SeedInteraction:
    """One seed's interaction figures (the equilibrium's are ``None`` for a seed only played)."""

    seed: int
    gap: float  # [m], smallest gap of the played episode while both vehicles drove
    lane_changes: int  # in the played episode, all vehicles
    collided: bool  # two vehicles collided in the played episode
    off_road: bool  # a vehicle left the road in the played episode
    departures: np.ndarray | None = None  # (N,) [m], per vehicle
    equilibrium_gap: float | None = None  # [m], smallest gap of the open-loop equilibrium
    converged: bool | None = None  # the equilibrium's IBR converged
    collision_pairs: tuple[tuple[int, int], ...] = ()  # the colliding pairs (i, j), i < j, of the played episode
    collision_step: int | None = None  # the first step two vehicles touched (None: none did)


@dataclass(frozen=True)
class ScenarioInteraction:
    """A scenario's interaction figures over seeds (see the module docstring)."""

    scenario: str
    drivers: str
    seeds: tuple[SeedInteraction, ...]
    n_vehicles: int = 0  # the scenario's vehicles

    @property
    def solved(self) -> tuple[SeedInteraction, ...]:
        """The seeds whose equilibrium and non-interacting plans were solved."""
        return tuple(s for s in self.seeds if s.departures is not None)

    @property
    def departures(self) -> np.ndarray:
        """Every vehicle's departure of every solved seed [m], pooled."""
        return np.concatenate([s.departures for s in self.solved])

    @property
    def collisions(self) -> int:
        """Seeds with a collision between two drivers."""
        return sum(s.collided for s in self.seeds)

    @property
    def colliding_seeds(self) -> tuple[int, ...]:
        """The seeds whose played episode had a collision (to replay them)."""
        return tuple(s.seed for s in self.seeds if s.collided)

    def summary(self) -> dict[str, Any]:
        """The printed row (the equilibrium's figures are NaN when no seed was solved)."""
        solved = self.solved
        d = self.departures if solved else np.full(1, np.nan)
        return {
            "scenario": self.scenario,
            "vehicles": int(self.n_vehicles),
            "seeds": len(solved),
            "played": len(self.seeds),
            "drivers": self.drivers,
            "smallest_gap": float(min(s.gap for s in self.seeds)),
            "equilibrium_gap": float(min(s.equilibrium_gap for s in solved)) if solved else float("nan"),
            "departure_median": float(np.median(d)),
            "departure_max": float(d.max()),
            "lane_changes": float(np.mean([s.lane_changes for s in self.seeds])),
            "collisions": self.collisions,
            "off_road": sum(s.off_road for s in self.seeds),
            "converged": sum(bool(s.converged) for s in solved),
            "colliding_seeds": list(self.colliding_seeds),
        }


def departures(equilibrium_states: np.ndarray, free_states: np.ndarray) -> np.ndarray:
    """Each vehicle's largest distance ``(N,)`` [m] between two ``(N, K+1, 3)`` trajectories."""
    diff = np.asarray(equilibrium_states)[..., :2] - np.asarray(free_states)[..., :2]
    return np.hypot(diff[..., 0], diff[..., 1]).max(axis=1)


def smallest_gap(states: np.ndarray, finish_steps: np.ndarray | None = None) -> float:
    """The smallest centre distance [m] between two vehicles of ``(N, K+1, 3)`` while both drove
    (``finish_steps`` ``(N,)``: the last step each drove; ``None`` or −1: all of them)."""
    states = np.asarray(states)
    n, k1 = states.shape[:2]
    if n < 2:
        return float("inf")
    last = np.full(n, k1 - 1) if finish_steps is None else np.where(finish_steps < 0, k1 - 1, finish_steps)
    i, j = np.triu_indices(n, 1)
    d = np.hypot(*(states[i, :, :2] - states[j, :, :2]).transpose(2, 0, 1))  # (pairs, K+1)
    steps = np.arange(k1)
    d = np.where(steps[None, :] <= np.minimum(last[i], last[j])[:, None], d, np.inf)
    return float(d.min())


def count_lane_changes(states: np.ndarray, centers: np.ndarray, settle: float = 1.0, road: Any = None) -> int:
    """Lane changes of all vehicles: arrivals within ``settle`` [m] of another lane's centre than
    the last one reached (the start lane: the nearest centre). Lateral offsets are ``y`` or, with a
    ``road`` (:mod:`gtpslam_env.road`), its :meth:`frenet` offsets."""
    total = 0
    lateral = np.asarray(states)[..., 1] if road is None else road.frenet(states)[1]
    for y in lateral:
        near = np.abs(y[:, None] - centers[None, :]) < settle  # (K+1, lanes)
        lane = int(np.argmin(np.abs(centers - y[0])))
        for row in near:
            hit = np.flatnonzero(row)
            if hit.size and int(hit[0]) != lane:
                lane, total = int(hit[0]), total + 1
    return total


def measure_seed(
    config: Mapping[str, Any], seed: int, drivers: str | None = None, *, solve: bool = True, **solver_options: Any
) -> SeedInteraction:
    """The interaction figures of one seed of a validated ``config`` (``drivers`` of the played
    episode: ``None`` is the scenario's default; ``solve=False``: only play and score it)."""
    import agents
    from agents.nash import solve_equilibrium
    from gtpslam_env.scenario import make_scenario

    drivers = drivers or SCENARIOS[config["scenario"]].drivers
    sc = make_scenario(config, seed)
    options, solved = dict(solver_options), {}
    if solve:
        eq = solve_equilibrium(sc.true_game, **solver_options)
        free = solve_equilibrium(sc.true_game.without_interactions(), **solver_options)
        solved = dict(
            departures=departures(eq.states, free.states),
            equilibrium_gap=smallest_gap(eq.states),
            converged=bool(eq.converged),
        )
        if drivers == "open-loop":  # the drivers' own solve, warm-started at this one (it certifies it)
            options["initial"] = (eq.states, eq.controls)
    log = agents.play_episode(config=dict(config), seed=seed, drivers=drivers, **options)
    collided, pairs, off = episode_events(log, sc)
    return SeedInteraction(
        seed=int(seed),
        gap=smallest_gap(log.states, log.finish_steps),
        lane_changes=count_lane_changes(log.states, sc.lane_centers, road=sc.road),
        collided=collided,
        off_road=bool(off.any()),
        collision_pairs=tuple(pairs),
        collision_step=first_contact_step(log) if collided else None,
        **solved,
    )


def first_contact_step(log) -> int | None:
    """The first step at which two driving vehicles of an episode log touched (``None``: never)."""
    _, steps = _contacts(log)
    return int(steps.min()) if steps.size else None


def _events(log, scenario) -> tuple[bool, bool]:
    """Whether the played episode had a collision / a vehicle off the road (re-tested on its states)."""
    collided, _, off = episode_events(log, scenario)
    return collided, bool(off.any())


def _contacts(log) -> tuple[np.ndarray, np.ndarray]:
    """Every contact of two driving vehicles of an episode log: the pairs ``(C, 2)`` (``i < j``) and the
    steps ``(C,)``, re-tested on its states (:func:`gtpslam_env.simulation.rectangles_overlap`)."""
    from gtpslam_env.simulation import VEHICLE_LENGTH, VEHICLE_WIDTH, rectangles_overlap

    states = log.states
    n, k1 = states.shape[:2]
    last = np.where(log.finish_steps < 0, k1 - 1, log.finish_steps)
    i, j = np.triu_indices(n, 1)
    both = np.arange(k1)[None, :] <= np.minimum(last[i], last[j])[:, None]
    d = np.hypot(*(states[i, :, :2] - states[j, :, :2]).transpose(2, 0, 1))
    pi, kk = np.nonzero(both & (d < np.hypot(VEHICLE_LENGTH, VEHICLE_WIDTH)))
    if not pi.size:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=np.int64)
    hit = np.asarray(rectangles_overlap(states[i[pi], kk], states[j[pi], kk], VEHICLE_LENGTH, VEHICLE_WIDTH), bool)
    return np.stack([i[pi[hit]], j[pi[hit]]], axis=1), kk[hit]


def episode_events(log, scenario) -> tuple[bool, list[tuple[int, int]], np.ndarray]:
    """An episode's contacts, re-tested on its states while the vehicles drove: whether two vehicles
    collided, the colliding pairs ``(i, j)`` (``i < j``) and which vehicles ``(N,)`` left the road."""
    states = log.states
    k1 = states.shape[1]
    last = np.where(log.finish_steps < 0, k1 - 1, log.finish_steps)
    driving = np.arange(k1)[None, :] <= last[:, None]  # (N, K+1)
    off = np.any(scenario.road.off_road(states) & driving, axis=1)
    pairs = sorted({(int(a), int(b)) for a, b in _contacts(log)[0]})
    return bool(pairs), pairs, off


def measure(
    scenario: str,
    seeds: int | Sequence[int] = 5,
    config: Mapping[str, Any] | None = None,
    drivers: str | None = None,
    played: int | Sequence[int] | None = None,
    **solver_options: Any,
) -> ScenarioInteraction:
    """The interaction figures of ``scenario`` over ``seeds`` (a count: seeds 0…N−1, or the seeds);
    ``drivers``: of the played episodes (``None``: the scenario's default); ``played``: more seeds
    (a count: seeds 0…M−1, or the seeds) only played and scored for gaps and collisions (no
    equilibrium solves). ``seeds=0`` (or empty) with ``played``: only play."""
    cfg = validate_config({**(config or {}), "scenario": scenario})
    drivers = drivers or SCENARIOS[scenario].drivers

    def as_list(value):
        return [] if value is None else list(range(value)) if isinstance(value, int) else [int(s) for s in value]

    seed_list = as_list(seeds)
    rows = [measure_seed(cfg, s, drivers, **solver_options) for s in seed_list]
    extra = [s for s in as_list(played) if s not in seed_list]
    rows += [measure_seed(cfg, s, drivers, solve=False, **solver_options) for s in extra]
    if not rows:
        raise ValueError(f"scenario {scenario!r}: no seeds to solve or play (seeds={seeds!r}, played={played!r})")
    return ScenarioInteraction(scenario, drivers, tuple(rows), n_vehicles=len(cfg["start_lanes"]))


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The printed table of :meth:`ScenarioInteraction.summary` rows."""
    head = (
        f"{'scenario':<11} {'N':>3} {'seeds':>5} {'played':>6} {'drivers':<9} {'gap [m]':>8} {'eq gap':>7} "
        f"{'dep med':>8} {'dep max':>8} {'lanechg':>8} {'collide':>8} {'offroad':>8} {'conv':>5}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['scenario']:<11} {r['vehicles']:>3} {r['seeds']:>5} {r['played']:>6} {r['drivers']:<9} "
            f"{r['smallest_gap']:>8.2f} "
            f"{_figure(r['equilibrium_gap'], 7)} {_figure(r['departure_median'], 8)} {_figure(r['departure_max'], 8)} "
            f"{r['lane_changes']:>8.1f} {r['collisions']:>8} {r['off_road']:>8} "
            f"{r['converged'] if r['seeds'] else '-':>5}"
        )
    return "\n".join(lines)


def _figure(value: float, width: int) -> str:
    """``value`` to two decimals in ``width`` characters, ``-`` for NaN (not solved)."""
    return f"{'-':>{width}}" if np.isnan(value) else f"{value:>{width}.2f}"


def format_collisions(result: ScenarioInteraction) -> str:
    """One line naming the seeds that collided, the pairs and the first contact step (to replay them)."""
    hits = [s for s in result.seeds if s.collided]
    if not hits:
        return f"{result.scenario}: no collision in {len(result.seeds)} played seeds"
    parts = [
        f"{s.seed} ({', '.join(f'{i}-{j}' for i, j in s.collision_pairs)} at step {s.collision_step})" for s in hits
    ]
    return f"{result.scenario}: collided in seeds " + "; ".join(parts)
