"""The scenario: road, landmarks, vehicles' starts and lane targets, and what differs
between the world and what an estimator is told.

:func:`make_scenario` turns a validated config and a seed into a :class:`Scenario`.
Independent random streams (derived from the seed) draw the landmark layout, the
initial-state perturbation and the hidden driver variation, so changing one setting
(say the noise level) leaves the others' draws unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from gtpslam_env.config import horizon as config_horizon
from gtpslam_env.config import vehicle_speeds
from gtpslam_env.game import WEIGHT_FIELDS, Game, with_objectives
from gtpslam_env.road import RingRoad, Road, StraightRoad, lane_start_states, road_frames

__all__ = [
    "Road",
    "RingRoad",
    "Scenario",
    "ScenarioBatch",
    "ScenarioFactory",
    "StraightRoad",
    "make_scenario",
    "make_scenarios",
    "make_road",
]  # the roads live in gtpslam_env.road

LANDMARK_KINDS = ("speed_limit_sign", "exit_sign", "light_pole")
# New streams go at the end: SeedSequence.spawn gives child i the same entropy whatever
# the count, so appending a name leaves every existing stream's draws unchanged.
STREAMS = ("layout", "perturbation", "driver", "process", "sensors", "odometry")


def random_streams(seed: int | None, names: tuple[str, ...] | None = None) -> dict[str, np.random.Generator]:
    """One independent generator per purpose (see ``STREAMS``), all derived from ``seed``; ``names``: only
    those (the same generators, fewer built)."""
    if seed is not None and names is not None:
        return {name: stream(seed, name) for name in STREAMS if name in names}
    children = np.random.SeedSequence(seed).spawn(len(STREAMS))
    return {
        name: np.random.default_rng(child)
        for name, child in zip(STREAMS, children, strict=False)
        if names is None or name in names
    }


def stream(seed: int, name: str) -> np.random.Generator:
    """The generator ``random_streams(seed)[name]``, built alone (an integer ``seed``).

    ``SeedSequence(seed).spawn(n)[i]`` is ``SeedSequence(seed, spawn_key=(i,))`` (NumPy's spawn rule), so one
    stream costs one seed sequence instead of all of them (a test pins the equality)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(STREAMS.index(name),)))


# NumPy's SeedSequence hash and PCG64 seeding constants (numpy/random/bit_generator.pyx, pcg64.h)
_INIT_A, _MULT_A, _INIT_B, _MULT_B = 0x43B0D7E5, 0x931E8875, 0x8B51F9DD, 0x58F38DED
_MIX_L, _MIX_R, _MASK32 = 0xCA01F9DD, 0x4973F715, 0xFFFFFFFF
_PCG_MULT, _MASK128 = 0x2360ED051FC65DA44385DF649FCCF645, (1 << 128) - 1


def stream_states(seeds: Sequence[int], name: str) -> list[dict[str, Any]]:
    """``stream(seed, name).bit_generator.state`` for each integer seed, without building the generators.

    Setting a kept generator's ``bit_generator.state`` to one of these is ten times cheaper than building
    ``default_rng(SeedSequence(seed, spawn_key=(i,)))`` (what a batched reset of many worlds would do per
    world and stream). For seeds in ``[0, 2³²)`` NumPy's ``SeedSequence`` hash (pool of 4 words, entropy
    ``[seed, 0, 0, 0, i]``) runs vectorised over the seeds and the PCG64 seeding on its 256-bit output
    follows; other seeds (and calls of fewer than :data:`KEPT_STREAMS_FROM` seeds) take NumPy's own path. A test
    pins the states against NumPy's for many seeds.
    """
    seeds = [int(s) for s in seeds]
    key = STREAMS.index(name)
    states: list[dict[str, Any] | None] = [None] * len(seeds)
    fast = [i for i, s in enumerate(seeds) if 0 <= s <= _MASK32]
    if len(fast) < KEPT_STREAMS_FROM:  # too few for the vectorised hash to pay
        fast = []
    for i, s in enumerate(seeds):
        if states[i] is None and (not fast or not 0 <= s <= _MASK32):
            states[i] = np.random.PCG64(np.random.SeedSequence(s, spawn_key=(key,))).state
    if fast:
        words = _seed_sequence_words(np.array([seeds[i] for i in fast], dtype=np.uint64), key)
        for row, i in enumerate(fast):
            w = [int(x) for x in words[row]]
            initstate = (w[1] << 96) | (w[0] << 64) | (w[3] << 32) | w[2]
            initseq = (w[5] << 96) | (w[4] << 64) | (w[7] << 32) | w[6]
            inc = ((initseq << 1) | 1) & _MASK128
            state = (((inc + initstate) & _MASK128) * _PCG_MULT + inc) & _MASK128
            states[i] = {
                "bit_generator": "PCG64",
                "state": {"state": state, "inc": inc},
                "has_uint32": 0,
                "uinteger": 0,
            }
    return states  # type: ignore[return-value]


def _seed_sequence_words(seeds: np.ndarray, key: int) -> np.ndarray:
    """``SeedSequence(seed, spawn_key=(key,)).generate_state(8, np.uint32)`` ``(S, 8)`` of seeds ``(S,)`` in
    ``[0, 2³²)``, in uint64 arithmetic masked to 32 bits."""
    mask = np.uint64(_MASK32)
    shift = np.uint64(16)
    hash_const = _INIT_A

    def hashmix(value: np.ndarray) -> np.ndarray:
        nonlocal hash_const
        value = value ^ np.uint64(hash_const)
        hash_const = (hash_const * _MULT_A) & _MASK32
        value = (value * np.uint64(hash_const)) & mask
        return value ^ (value >> shift)

    def mix(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        result = (np.uint64(_MIX_L) * x - np.uint64(_MIX_R) * y) & mask
        return result ^ (result >> shift)

    zeros = np.zeros_like(seeds)
    entropy = [seeds, zeros, zeros, zeros, np.full_like(seeds, key)]  # run entropy padded to the pool, spawn key
    pool = [hashmix(entropy[i]) for i in range(4)]
    for src in range(4):
        for dst in range(4):
            if src != dst:
                pool[dst] = mix(pool[dst], hashmix(pool[src]))
    for dst in range(4):
        pool[dst] = mix(pool[dst], hashmix(entropy[4]))
    out = np.empty((seeds.size, 8), dtype=np.uint64)
    hash_const = _INIT_B
    for i in range(8):
        value = pool[i % 4] ^ np.uint64(hash_const)
        hash_const = (hash_const * _MULT_B) & _MASK32
        value = (value * np.uint64(hash_const)) & mask
        out[:, i] = value ^ (value >> shift)
    return out


@dataclass(frozen=True)
class Scenario:
    """Everything about an episode that is fixed before the first step."""

    config: dict[str, Any]
    seed: int | None
    lane_centers: np.ndarray  # (lanes,) lateral offset (y on the straight road) of each lane centre [m]
    road_edges: tuple[float, float]  # (d_min, d_max) [m]: lateral offsets (y on the straight road)
    road: Road
    landmarks: np.ndarray  # (L, 2)
    landmark_kinds: np.ndarray  # (L,) str, one of LANDMARK_KINDS
    nominal_initial_states: np.ndarray  # (N, 3)
    initial_states: np.ndarray  # (N, 3): the perturbed truth
    lane_plan: np.ndarray  # (N, K+1) int: target lane of each state
    driver_lane_offsets: np.ndarray  # (N,) hidden [m]
    driver_weight_scales: np.ndarray  # (N, 3) hidden scales of σ_lane, σ_heading, σ_control
    true_game: Game  # the drivers' objectives, from their true initial states
    # what an estimator is told: the nominal objectives, the initial-state knowledge, and a
    # dynamics σ that adds the process noise to the drivers' planning σ (hypot, per component)
    nominal_game: Game

    @property
    def n_vehicles(self) -> int:
        return int(self.initial_states.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.lane_plan.shape[1] - 1)


def lane_plan(config: Mapping[str, Any], horizon: int) -> np.ndarray:
    """Target lane ``(N, K+1)`` of each vehicle's state at each step, from the start lanes
    and the ``lane_changes`` ([vehicle, step, lane]: from state ``step`` on)."""
    start = np.asarray(config["start_lanes"], dtype=np.int64)
    plan = np.repeat(start[:, None], horizon + 1, axis=1)
    for vehicle, step, lane in sorted(config["lane_changes"], key=lambda c: c[1]):
        if step <= horizon:
            plan[vehicle, step:] = lane
    return plan


def make_road(config: Mapping[str, Any]) -> Road:
    """The road description of a validated config (:mod:`gtpslam_env.road`): ``road_shape`` with
    ``lanes_count`` lanes of ``lane_width`` (and ``ramp_end`` or ``ring_radius``)."""
    width = float(config["lane_width"])
    centers = (np.arange(config["lanes_count"]) * config["lane_width"]).astype(float)
    if config.get("road_shape", "straight") == "ring":
        return RingRoad(float(config["ring_radius"]), centers, width)
    return StraightRoad(centers, width, config.get("ramp_end"))


def _landmark_draws(config: Mapping[str, Any], rng: Any) -> tuple[np.ndarray, ...]:
    """The ``"layout"`` stream's draws of one seed, in order: the landmarks' jitter, shoulder offsets and kinds."""
    count = config["landmarks_count"]
    lo, hi = config["landmark_offset_range"]
    return rng.uniform(-1.0, 1.0, count), rng.uniform(lo, hi, count), rng.integers(0, len(LANDMARK_KINDS), count)


def _seed_draws(
    config: Mapping[str, Any], n: int, streams: Mapping[str, np.random.Generator]
) -> tuple[np.ndarray, ...]:
    """One seed's draws of a scenario, in order: the ``"layout"`` stream's (:func:`_landmark_draws`), the
    ``"perturbation"`` stream's ``(N, 3)`` start perturbation and the ``"driver"`` stream's ``(N,)`` lane offsets and
    ``(N, 3)`` weight log-scales (standard normals, scaled by the caller)."""
    driver = streams["driver"]
    return (
        *_landmark_draws(config, streams["layout"]),
        streams["perturbation"].standard_normal((n, 3)),
        driver.standard_normal(n),
        driver.standard_normal((n, 3)),
    )


def _landmarks_at(
    config: Mapping[str, Any], road: Road, jitter: np.ndarray, offset: np.ndarray, kind: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Landmarks ``(..., L, 2)`` at even arc-length spacing (``jitter`` in [-1, 1] of the jitter bound) along the
    road, ``offset`` beyond its lower and upper edges alternately (on a ring: outside and inside it); ``kind``
    indexes :data:`LANDMARK_KINDS`. Any leading axes (one per seed)."""
    edges = road.edges
    count = config["landmarks_count"]
    length = road.length if road.closed else config["road_length"]
    spacing = length / max(count, 1)
    x = (np.arange(count) + 0.5) * spacing + jitter * min(config["landmark_jitter"], spacing / 2)
    side = np.arange(count) % 2 == 0  # alternate shoulders
    y = np.where(side, edges[0] - offset, edges[1] + offset)
    kinds = np.asarray(LANDMARK_KINDS, dtype=object)[kind].astype(str)
    return road.pose_at(x, y)[..., :2].copy(), kinds


def _landmarks(config: Mapping[str, Any], road: Road, rng: np.random.Generator):
    """Landmarks ``(L, 2)`` and their kinds ``(L,)`` of one seed's ``"layout"`` stream (see :func:`_landmarks_at`)."""
    return _landmarks_at(config, road, *_landmark_draws(config, rng))


def nominal_initial_states(config: Mapping[str, Any]) -> np.ndarray:
    """The nominal (unperturbed) initial states ``(N, 3)``: ``start_offsets`` along the road (arc
    length), the centre of each vehicle's ``start_lanes`` lane, heading along the lane
    (:func:`gtpslam_env.road.lane_start_states`; on the straight road ``(x, y, 0)``)."""
    n = len(config["start_lanes"])
    offsets = np.asarray(config["start_lanes"]) * float(config["lane_width"])
    if config.get("road_shape", "straight") == "ring":
        s = np.asarray(config["start_offsets"], dtype=float)
        return lane_start_states(make_road(config), s, offsets, vehicle_speeds(config), float(config["dt"]))
    nominal = np.zeros((n, 3))
    nominal[:, 0] = config["start_offsets"]
    nominal[:, 1] = offsets
    return nominal


def traffic_terms(
    config: Mapping[str, Any], road: Road, nominal: np.ndarray, speeds: np.ndarray, horizon: int
) -> dict[str, Any]:
    """The game's speed-channel, proximity, contact and road fields of a config (:mod:`gtpslam_env.game`;
    empty when off).

    The road limits of driver ``i`` at step ``k`` are the road's edges at its nominal position
    ``s̄_0 + v_i·k·dt``, inset by ``road_margin``: time-indexed like its lane targets (lateral
    offsets, read in the road frames on a curved road).
    """
    out: dict[str, Any] = {}
    if config.get("longitudinal", "constant") != "constant":
        # the speed channel: each driver prefers its configured speed and drives at it now (v_{−1})
        out.update(
            longitudinal=str(config["longitudinal"]),
            sigma_speed=float(config["sigma_speed"]),
            sigma_accel=float(config["sigma_accel"]),
            initial_speed=speeds.astype(float),
        )
    if config.get("proximity") is not None:
        a, b = config["proximity"]
        out.update(
            proximity_length=float(a), proximity_width=float(b), sigma_proximity=float(config["sigma_proximity"])
        )
    if config.get("contact") is not None:
        a, b = config["contact"]
        out.update(contact_length=float(a), contact_width=float(b), sigma_contact=float(config["sigma_contact"]))
    margin = config.get("road_margin")
    if margin is not None:
        x = nominal[:, :1] + speeds[:, None] * float(config["dt"]) * np.arange(horizon + 1)[None, :]
        out.update(
            road_low=road.lower_edge(x) + margin,
            road_high=np.full(x.shape, road.edges[1] - margin),
            sigma_road=float(config["sigma_road"]),
        )
        barrier = config.get("road_barrier")
        if barrier is not None:  # e is measured from the road's edges: the limits moved out by the margin
            out.update(
                road_barrier_width=float(barrier[0]),
                road_barrier_inset=float(margin),
                sigma_road_barrier=float(barrier[1]),
                road_barrier_relax=float(barrier[2]),
            )
    return out


class ScenarioFactory:
    """The scenarios of one validated config, many seeds at a time.

    What does not depend on the seed (the road, the nominal starts, the lane plan and targets, the
    road frames, the traffic terms, the told dynamics σ, and the two games but for their starts) is built once,
    here; :meth:`draw` then draws each seed's streams (:func:`random_streams`: ``"layout"``, ``"perturbation"``,
    ``"driver"``, the same draws in the same order as one seed alone; many integer seeds on the streams' raw
    states, :class:`gtpslam_env.normals.RawStreams`) and turns them into every seed's landmarks and initial states
    in one array call (a :class:`ScenarioBatch`), and :meth:`build` into full scenarios. :func:`make_scenario` is
    its one-seed case, so ``factory.build(seeds)[i]`` is ``make_scenario(config, seeds[i])``, field for field (a
    test checks it). The batched env keeps one factory and reads one :meth:`draw` per reset (no
    :class:`Scenario` built unless one is asked for).
    """

    def __init__(self, config: Mapping[str, Any]) -> None:
        self.config = config
        self.horizon = k = config_horizon(config)
        self.n = n = len(config["start_lanes"])
        width = config["lane_width"]
        self.centers = np.arange(config["lanes_count"]) * width
        self.road = road = make_road(config)
        self.nominal = nominal = nominal_initial_states(config)
        self.init_std = init_std = np.asarray(config["initial_state_std"], dtype=float)
        if road.closed:
            # initial_state_std is (along, across, θ) of the road: turned into the world frame at each start,
            # and told as an isotropic position prior of the larger σ (the Game's prior is world-diagonal)
            told = np.array([init_std[:2].max(), init_std[:2].max(), init_std[2]])
            c, s = np.cos(nominal[:, 2]), np.sin(nominal[:, 2])
            self._start_frame: tuple[np.ndarray, np.ndarray] | None = (c, s)
        else:
            told = init_std
            self._start_frame = None
        self.told_std = np.broadcast_to(told, (n, 3))
        self.plan = plan = lane_plan(config, k)
        self.targets = targets = self.centers[plan]
        self.speeds = speeds = vehicle_speeds(config)
        frames, control_ref = road_frames(
            road, config["start_offsets"], targets.astype(float), speeds, float(config["dt"])
        )
        self._curved = {} if frames is None else {"road_frames": frames, "control_ref": control_ref}
        self._traffic = traffic_terms(config, road, nominal, speeds, k)
        self.sigma_dynamics = np.asarray(config["sigma_dynamics"], dtype=float)
        # The estimator's dynamics factor models the world's process noise too (the paper's Σ_f):
        # a stiffer one cannot follow the true, noise-driven trajectories.
        self.told_dynamics = np.hypot(self.sigma_dynamics, np.asarray(config["process_noise_std"], dtype=float))
        known = config["known_initial_states"]
        self.known = np.ones(n, dtype=bool) if known == "all" else np.arange(n) == config["observer"]
        # the two games of every seed but for its starts (and hidden objectives), built and checked once here;
        # each seed's are copies of these with its own starts (_derived_game)
        ones = np.ones(n)
        common = dict(
            speed=self.speeds,
            dt=float(config["dt"]),
            sigma_interaction=float(config["sigma_interaction"]),
            lane_targets=self.targets.astype(float),
            sigma_lane=config["sigma_lane"] * ones,
            sigma_heading=config["sigma_heading"] * ones,
            sigma_control=config["sigma_control"] * ones,
            **self._traffic,
            **self._curved,
        )
        self._true_template = Game(
            **common, sigma_dynamics=self.sigma_dynamics, initial_states=nominal, initial_std=np.zeros((n, 3))
        )
        self._nominal_template = Game(
            **common, sigma_dynamics=self.told_dynamics, initial_states=nominal, initial_std=np.zeros((n, 3))
        )

    @property
    def true_template(self) -> Game:
        """The true game of every seed but for its starts and hidden objectives (built and checked once): its
        road, traffic and curved-road fields are every seed's. Read it; do not modify it."""
        return self._true_template

    def build(self, seeds: Sequence[int | None]) -> list[Scenario]:
        """The scenario of each of ``seeds`` (``None``: fresh OS entropy, as :func:`random_streams`)."""
        batch = self.draw(seeds)
        return [batch[i] for i in range(len(batch))]

    def draw(self, seeds: Sequence[int | None]) -> ScenarioBatch:
        """Every seed's draws, as stacked arrays (:class:`ScenarioBatch`; its ``[i]`` is ``build(seeds)[i]``): the
        batched env reads these and builds no :class:`Scenario` (nor its two games) unless one is asked for."""
        cfg, n = self.config, self.n
        seeds = list(seeds)
        if not seeds:
            return ScenarioBatch(self, (), *(np.zeros((0,) + shape) for shape in self._draw_shapes()))
        if len(seeds) >= KEPT_STREAMS_FROM and all(s is not None for s in seeds):
            jitter, offset, kind, perturbation, lane_offsets, log_scales = self._kept_draws(seeds)
        else:
            draws = [_seed_draws(cfg, n, random_streams(seed, _SCENARIO_STREAMS)) for seed in seeds]
            jitter, offset, kind, perturbation, lane_offsets, log_scales = (
                np.stack(d) for d in zip(*draws, strict=True)
            )
        landmarks, kinds = _landmarks_at(cfg, self.road, jitter, offset, kind)
        nominal = self.nominal
        initial = nominal + perturbation * self.init_std  # (S, N, 3)
        if self._start_frame is not None:
            c, s = self._start_frame
            delta = initial - nominal
            initial = nominal + np.stack(
                [c * delta[..., 0] - s * delta[..., 1], s * delta[..., 0] + c * delta[..., 1], delta[..., 2]], -1
            )
        lane_offsets = lane_offsets * cfg["driver_lane_offset_std"]
        log_scales = log_scales * cfg["driver_weight_std"]
        scales = np.exp(log_scales)
        initial_told = np.where(self.known[:, None], initial, nominal)
        return ScenarioBatch(
            self, tuple(seeds), landmarks, kinds, initial, initial_told, lane_offsets, log_scales, scales
        )

    def _kept_draws(self, seeds: list[int]) -> tuple[np.ndarray, ...]:
        """:func:`_seed_draws` of many integer seeds at once, stacked: each stream of every seed on its raw PCG64 state
        (:class:`gtpslam_env.normals.RawStreams`: the same numbers as each seed's ``Generator``, one call per draw)."""
        from gtpslam_env import normals  # it imports this module

        streams = {name: normals.RawStreams.of(normals.stream_raw_states(seeds, name)) for name in _SCENARIO_STREAMS}
        return _seed_draws(self.config, self.n, streams)

    def _draw_shapes(self) -> tuple[tuple[int, ...], ...]:
        """The per-seed shapes of a :class:`ScenarioBatch`'s arrays, in its field order."""
        n, n_lm = self.n, int(self.config["landmarks_count"])
        return (n_lm, 2), (n_lm,), (n, 3), (n, 3), (n,), (n, 3), (n, 3)

    def scenario(self, batch: ScenarioBatch, i: int) -> Scenario:
        """The full :class:`Scenario` of seed ``i`` of ``batch`` (a draw of this factory): its two games and
        fresh copies of every shared array (no two scenarios share a mutable array)."""
        offsets, log_scales = batch.driver_lane_offsets[i], batch.driver_log_scales[i]
        # the scenario's and its true game's (one array, as they are one state)
        initial = batch.initial_states[i].copy()
        base = _derived_game(self._true_template, initial_states=initial)
        if _varied(offsets, log_scales):
            true_game = with_objectives(base, offsets, log_scales)
        else:  # no hidden variation: with_objectives would add 0 to each lane target and scale each σ by exp(0) = 1
            true_game = base
        initial_std_told = np.where(self.known[:, None], 0.0, self.told_std)
        nominal_game = _derived_game(
            self._nominal_template, initial_states=batch.initial_told[i].copy(), initial_std=initial_std_told
        )
        return Scenario(
            config=dict(self.config),
            seed=batch.seeds[i],
            lane_centers=self.centers.astype(float),
            road_edges=self.road.edges,
            road=self.road,
            landmarks=batch.landmarks[i].copy(),
            landmark_kinds=batch.landmark_kinds[i].copy(),
            nominal_initial_states=self.nominal.copy(),
            initial_states=initial,
            lane_plan=self.plan.copy(),
            driver_lane_offsets=offsets.copy(),
            driver_weight_scales=batch.driver_weight_scales[i].copy(),
            true_game=true_game,
            nominal_game=nominal_game,
        )

    def true_objectives(self, batch: ScenarioBatch) -> dict[str, np.ndarray]:
        """The true games' objective fields of every seed of ``batch``, stacked (fresh arrays): ``"lane_targets"``
        ``(S, N, K+1)`` and the :data:`~gtpslam_env.game.WEIGHT_FIELDS` ``(S, N)``, i.e. ``batch[i].true_game``'s
        (the template's where a seed has no hidden variation, else :func:`~gtpslam_env.game.with_objectives`'s)."""
        template = self._true_template
        out = {name: np.repeat(getattr(template, name)[None], len(batch), axis=0) for name in _OBJECTIVE_FIELDS}
        offsets, log_scales = batch.driver_lane_offsets, batch.driver_log_scales
        for i in np.flatnonzero(offsets.any(axis=1) | log_scales.any(axis=(1, 2))).tolist():  # _varied, by seed
            game = with_objectives(template, offsets[i], log_scales[i])
            for name, value in out.items():
                value[i] = getattr(game, name)
        return out


@dataclass(frozen=True, eq=False)
class ScenarioBatch:
    """The seed-dependent draws of many seeds' scenarios of one :class:`ScenarioFactory`, stacked (leading axis: the
    seed; :meth:`ScenarioFactory.draw`). ``batch[i]`` is the full :class:`Scenario` of ``seeds[i]`` (built at each
    access), field for field ``make_scenario(config, seeds[i])``; the batched env reads the arrays alone."""

    factory: ScenarioFactory = field(repr=False)
    seeds: tuple[int | None, ...]
    landmarks: np.ndarray  # (S, L, 2)
    landmark_kinds: np.ndarray  # (S, L) str
    initial_states: np.ndarray  # (S, N, 3): the perturbed truth
    initial_told: np.ndarray  # (S, N, 3): the nominal game's starts (the truth where known, else nominal)
    driver_lane_offsets: np.ndarray  # (S, N) hidden [m]
    driver_log_scales: np.ndarray  # (S, N, 3) hidden log-scales of σ_lane, σ_heading, σ_control
    driver_weight_scales: np.ndarray  # (S, N, 3) their exponentials

    def __len__(self) -> int:
        return len(self.seeds)

    def __getitem__(self, i: int) -> Scenario:
        if not -len(self.seeds) <= i < len(self.seeds):
            raise IndexError(f"seed index {i} is out of range for a batch of {len(self.seeds)} seeds")
        return self.factory.scenario(self, i % len(self.seeds))


def _derived_game(template: Game, **fields: Any) -> Game:
    """``dataclasses.replace(template, **fields)`` with a fresh copy of every other array field (no two
    scenarios share a mutable array), without running ``Game.__post_init__`` again: the factory's per-seed
    fields (starts, their σ) have the template's shapes, and its checks read only the lane targets', the
    road fields' and the speed's shapes and values, which the template passed (a few µs a game instead of
    tens: most of a batched env's reset)."""
    game = object.__new__(Game)
    values = game.__dict__
    for name, value in template.__dict__.items():
        values[name] = value.copy() if isinstance(value, np.ndarray) else value
    values.update(fields)
    return game


def _varied(offsets: np.ndarray, log_scales: np.ndarray) -> bool:
    """Whether a seed has hidden driver variation (a non-zero lane offset or weight log-scale)."""
    return bool(offsets.any() or log_scales.any())


_SCENARIO_STREAMS = ("layout", "perturbation", "driver")
_OBJECTIVE_FIELDS = ("lane_targets", *WEIGHT_FIELDS)
KEPT_STREAMS_FROM = 8  # integer seeds per draw from which the streams' raw states are used instead of Generators


def make_scenarios(config: Mapping[str, Any], seeds: Sequence[int | None]) -> list[Scenario]:
    """The scenarios of ``seeds`` from one validated config, in one call (:class:`ScenarioFactory`):
    ``make_scenarios(config, seeds)[i]`` is ``make_scenario(config, seeds[i])``."""
    return ScenarioFactory(config).build(seeds)


def make_scenario(config: Mapping[str, Any], seed: int | None = None) -> Scenario:
    """Build the scenario of one episode from a validated config and a seed."""
    return ScenarioFactory(config).build([seed])[0]
