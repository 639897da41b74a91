"""The batched world: the simulator's per-step models over a leading batch axis, and B worlds in one array call.

Two layers, one source of truth:

- the **step kernels** (:func:`advance`, :func:`landmark_returns`, :func:`vehicle_returns`,
  :func:`contacts`, :func:`rectangles_overlap`, :func:`opponent_yaw_rates`): plain functions
  over arrays with any leading axes ``(..., N, 3)``, written once on the model modules
  (:mod:`gtpslam_env.dynamics`, :mod:`gtpslam_env.sensors`, :mod:`gtpslam_env.game`).
  :class:`gtpslam_env.simulation.Simulation` (one world) calls them on ``(N, 3)`` arrays,
  :class:`WorldBatch` on ``(B, N, 3)``;
- :class:`WorldBatch`: ``B`` worlds of one config, each with its own seed, scenario and random
  streams, stepped together (the core of :class:`gtpslam_env.envs.vector.HighwayVectorEnv`).

Random streams. World ``b`` with seed ``s`` draws exactly what the single env with seed ``s``
draws (:func:`gtpslam_env.scenario.random_streams`): the ``"process"`` stream one ``(N, 3)``
standard normal per step, the ``"sensors"`` stream one ``(N, L, 2)`` and one ``(N, N-1, 2)``
per state (step 0 at reset). A world draws them in chunks of :data:`BATCH_NOISE_CHUNK` steps
(:data:`NOISE_CHUNK` with the episode log, which keeps every vehicle's draws) from its own generators (a
draw of shape ``(C, …)`` is the same numbers as ``C`` consecutive draws), so the per-world Python calls
are one per chunk, not one per step; a chunk never reaches past the episode's horizon. Without the episode log only
the ego's returns are computed (and kept from the draws): nobody else's are observed. The streams are kept as raw
PCG64 states (:mod:`gtpslam_env.normals`), and every world due for noise at a step is refilled in one call: with
numba one compiled pass of NumPy's PCG64 and ziggurat over those worlds (the same numbers and states, checked
against NumPy once per process), without it NumPy's ``Generator``, world by world.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium.utils import seeding

from gtpslam_env import dynamics, normals, sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.config import horizon, require_constant_speed, vehicle_speeds
from gtpslam_env.errors import EpisodeOverError
from gtpslam_env.game import road_tuple, stage_costs_at, stage_proximity
from gtpslam_env.noise import SensorNoise
from gtpslam_env.observation import active_normalization, flat_layout, flatten_frame, lane_target_table
from gtpslam_env.reward import RewardWeights, rewards
from gtpslam_env.road import Road
from gtpslam_env.scenario import Scenario, ScenarioBatch, ScenarioFactory, stream

# a vehicle's body [m], highway-env's Vehicle.LENGTH and Vehicle.WIDTH (what the viewer draws)
VEHICLE_LENGTH = 5.0
VEHICLE_WIDTH = 2.0
NOISE_CHUNK = 16  # steps of noise a world draws per call to its generators (the single env; a recording batch)
BATCH_NOISE_CHUNK = 64  # the same in a batch without the episode log (it keeps the ego's draws only)


# --- the step kernels (any leading axes) ------------------------------------------------


def next_episode_seed(np_random: np.random.Generator | None, seed: int | None) -> tuple[np.random.Generator, int]:
    """Gymnasium's ``reset(seed=…)`` rule for one world: ``seed``, or (``None``) a draw from a
    generator seeded by the last explicit seed (unseeded before any). Returns that generator and the seed."""
    if seed is not None or np_random is None:
        np_random, _ = seeding.np_random(seed)
    if seed is None:
        seed = int(np_random.integers(2**31 - 1))
    return np_random, int(seed)


def world_stream(seed: int, name: str) -> np.random.Generator:
    """The generator ``random_streams(seed)[name]`` built alone (:func:`gtpslam_env.scenario.stream`)."""
    return stream(seed, name)


def advance(
    states: np.ndarray,
    controls: np.ndarray,
    speed: float | np.ndarray,
    dt: float,
    process_noise: np.ndarray | None = None,
    stepped: np.ndarray | None = None,
) -> np.ndarray:
    """The states ``(..., N, 3)`` one step on: :func:`gtpslam_env.dynamics.step` plus the process
    noise ``(..., N, 3)`` (``None``: off) of the vehicles that ``stepped`` ``(..., N)`` (``None``: all),
    heading wrapped. ``speed``: a number or one per vehicle ``(N,)``."""
    new = dynamics.step(states, controls, speed, dt)
    if process_noise is not None:
        w = process_noise if stepped is None else process_noise * stepped[..., None]
        new += w
        new[..., 2] = wrap_angle(new[..., 2])
    return new


def landmark_returns(
    observers: np.ndarray,
    landmarks: np.ndarray,
    noise: np.ndarray,
    sensing_range: float | None,
    field_of_view: float | None,
    active: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy (range, bearing) returns ``(..., M, L, 2)`` (zeros where none) and their mask
    ``(..., M, L)`` of landmarks ``(..., L, 2)`` seen from observers ``(..., M, 3)``.

    ``noise`` ``(..., M, L, 2)``: the returns' noise; ``active`` ``(..., M)``: observers still
    driving (``None``: all). Only landmarks within ``sensing_range``/``field_of_view`` return.
    """
    truth = sensors.range_bearing(observers[..., :, None, :], landmarks[..., None, :, :])
    mask = sensors.in_view(truth[..., 0], truth[..., 1], sensing_range, field_of_view)
    z = truth + noise
    z[..., 1] = wrap_angle(z[..., 1])
    if active is not None:
        mask &= active[..., None]
    return np.where(mask[..., None], z, 0.0), mask


def vehicle_returns(
    observers: np.ndarray,
    targets: np.ndarray,
    noise: np.ndarray,
    sensing_range: float | None = None,
    field_of_view: float | None = None,
    active: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy inter-vehicle returns ``(..., M, T, 2)`` (zeros where none) and their mask ``(..., M, T)``:
    targets ``(..., M, T, 3)`` in the frames of observers ``(..., M, 3)``.

    ``active`` ``(..., M, T)``: pairs where observer and target both still drive (``None``: all);
    ``sensing_range``/``field_of_view`` (``None``: unlimited) limit them further.
    """
    rel = sensors.relative_position(observers[..., :, None, :], targets)
    z = rel + noise
    mask = np.ones(rel.shape[:-1], dtype=bool) if active is None else active
    if sensing_range is not None or field_of_view is not None:
        mask = mask & sensors.in_view(
            np.hypot(rel[..., 0], rel[..., 1]), np.arctan2(rel[..., 1], rel[..., 0]), sensing_range, field_of_view
        )
    if active is None and sensing_range is None and field_of_view is None:
        return z, mask
    return np.where(mask[..., None], z, 0.0), mask


def rectangles_overlap(a: np.ndarray, b: np.ndarray, length: float, width: float) -> np.ndarray:
    """Whether the ``length × width`` rectangles centred at states ``a`` and ``b`` ``(M, 3)``,
    oriented by their headings, overlap (touching counts): ``(M,)`` bool.

    The separating-axis test: two convex shapes are apart iff their projections on one of
    the four edge normals are apart. Written here rather than calling highway-env's
    ``utils.are_polygons_intersecting`` so the simulation needs no highway-env vehicle objects
    (their poses are copied only when a frame is drawn) and tests all close pairs in one
    vectorised call; a test checks it agrees with highway-env's on 2,000 random pairs.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    ca, sa, cb, sb = np.cos(a[:, 2]), np.sin(a[:, 2]), np.cos(b[:, 2]), np.sin(b[:, 2])
    axes = np.stack([np.stack([ca, sa], -1), np.stack([-sa, ca], -1), np.stack([cb, sb], -1), np.stack([-sb, cb], -1)])
    d = b[:, :2] - a[:, :2]  # (M, 2)
    half_l, half_w = 0.5 * length, 0.5 * width
    apart = np.zeros(a.shape[0], dtype=bool)
    for u in axes:  # (M, 2)
        proj = np.abs(np.einsum("aij,ij->ai", axes, u))  # |each rectangle axis · u|, (4, M)
        reach = half_l * (proj[0] + proj[2]) + half_w * (proj[1] + proj[3])
        apart |= np.abs(np.einsum("ij,ij->i", d, u)) > reach
    return ~apart


def contacts(
    states: np.ndarray, active: np.ndarray, road: Road, pairs: tuple[np.ndarray, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Per-vehicle collision and off-road flags ``(..., N)`` of the driving vehicles (``active``
    ``(..., N)``) at ``states`` ``(..., N, 3)``.

    Off road: the road's :meth:`~gtpslam_env.road.StraightRoad.off_road` (the centre beyond an edge). Collision:
    a distance pre-filter on the ``pairs`` (``np.triu_indices(N, 1)``), then the exact rectangle
    test (:func:`rectangles_overlap`) of the close pairs.
    """
    off_road = road.off_road(states) & active
    collision = np.zeros(states.shape[:-1], dtype=bool)
    a, b = pairs
    if a.size:
        d = states[..., a, :2] - states[..., b, :2]  # (..., P, 2)
        close = np.einsum("...ij,...ij->...i", d, d) < VEHICLE_LENGTH**2 + VEHICLE_WIDTH**2
        if close.any():
            where = np.nonzero(close)
            batch, p = where[:-1], where[-1]
            i, j = batch + (a[p],), batch + (b[p],)
            hit = rectangles_overlap(states[i], states[j], VEHICLE_LENGTH, VEHICLE_WIDTH) & active[i] & active[j]
            if hit.any():
                collision[tuple(x[hit] for x in i)] = True
                collision[tuple(x[hit] for x in j)] = True
    return collision, off_road


def opponent_yaw_rates(actions: np.ndarray, max_yaw_rate: float) -> np.ndarray:
    """The yaw rates [rad/s] the env applies for built-in opponents' actions (float32, any shape):
    as :func:`gtpslam_env.action.yaw_rate` does for each, the float32 value clipped to the bound."""
    return np.clip(np.asarray(actions, dtype=np.float32).astype(np.float64), -max_yaw_rate, max_yaw_rate)


# --- B worlds -----------------------------------------------------------------------------


class WorldBatch:
    """``num_worlds`` highway worlds of one validated config, stepped in one array call.

    Each world follows :class:`gtpslam_env.simulation.Simulation` exactly (the same kernels,
    the same random draws for its seed): the ego (vehicle 0) takes the given yaw rate, the
    other vehicles the batched opponent policy's (:func:`gtpslam_env.opponents.batch_opponent`).
    A world's episode ends when the ego finishes (collision or off road, when those terminate)
    or at the horizon; other vehicles that finish coast on and leave the game, as in the single env.

    Args:
        config: a validated config.
        num_worlds: ``B``.
        opponents: the batched opponent policy (``start(world, scenario)``, ``actions(steps, states, active)``).
        record_episodes: keep every world's :class:`~gtpslam_env.log.EpisodeLog` (every vehicle's
            returns; slower). Off: only the ego's returns are computed.
    """

    def __init__(self, config: Mapping[str, Any], num_worlds: int, opponents: Any, *, record_episodes: bool = False):
        self.config = config
        self.num_worlds = b = int(num_worlds)
        require_constant_speed(config, "the batched worlds (gtpslam_env.batch, envs/vector.py)")
        self.n_vehicles = n = len(config["start_lanes"])
        self.n_landmarks = n_lm = int(config["landmarks_count"])
        self.horizon = k_max = horizon(config)
        self.opponents = opponents
        # feedback drivers predict the ego by what it does: they are told every vehicle's last controls (NaN: none)
        self._applied = np.full((b, n), np.nan) if getattr(opponents, "predicts_external", False) else None
        self._factory = ScenarioFactory(config)  # the seed-free part of every world's scenario, built once
        self.record_episodes = bool(record_episodes)
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64).reshape(n, n - 1)
        self._pairs = np.triu_indices(n, 1)
        self._weights = RewardWeights.from_config(config)
        self._process_std = np.asarray(config["process_noise_std"], dtype=float)
        self._process_on = bool(np.any(self._process_std > 0.0))
        noise = SensorNoise.from_config(config)
        self._rb_std, self._rel_std = noise.range_bearing_std, noise.relative_position_std
        self._speed = vehicle_speeds(config)  # one per vehicle (N,)
        self._dt = float(config["dt"])
        self._step_length = self._speed * self._dt
        self._sensing = (config["sensing_range"], config["field_of_view"])
        self._vehicle_sensing = (config["vehicle_sensing_range"], config["vehicle_field_of_view"])
        # the compiled sensing over every world (gtpslam_env.jit; None: the NumPy kernels below)
        self._landmark_kernel = sensors.LANDMARK_RETURNS_BATCH_KERNEL
        self._vehicle_kernel = sensors.VEHICLE_RETURNS_BATCH_KERNEL
        self._kernel_sensing = sensors.kernel_limits(*self._sensing)
        self._kernel_vehicle_sensing = sensors.kernel_limits(*self._vehicle_sensing)
        self._terminate = (bool(config["terminate_on_collision"]), bool(config["terminate_off_road"]))
        self._max_yaw_rate = float(config["max_yaw_rate"])
        self._flat = config["observation"] == "flat"
        self._layout = flat_layout(config)
        self._norm = active_normalization(config)
        self._progress = np.arange(k_max + 1, dtype=float) / k_max
        # the sensor draw of one state: (N, L, 2) then (N, N-1, 2); the observed (kept) columns
        self._sensor_size = n * n_lm * 2 + n * (n - 1) * 2
        if self.record_episodes:
            self._sensor_cols = slice(None)
            self._observers = slice(None)
        else:
            lm = np.arange(2 * n_lm)
            rel = n * n_lm * 2 + np.arange(2 * (n - 1))
            self._sensor_cols = np.concatenate([lm, rel])
            self._observers = slice(0, 1)
        m = n if self.record_episodes else 1
        self._m = m
        kept = m * n_lm * 2 + m * (n - 1) * 2
        # the sensor draw's columns -> their kept column (-1: dropped), for the compiled draws
        self._sensor_keep = np.full(self._sensor_size, -1, dtype=np.int64)
        self._sensor_keep[np.arange(self._sensor_size)[self._sensor_cols]] = np.arange(kept)
        self._process_keep = np.arange(n * 3, dtype=np.int64)
        # the noise is stored scaled by its standard deviations (the same products, taken once at the draw)
        self._sensor_scale = np.concatenate([np.tile(self._rb_std, n * n_lm), np.tile(self._rel_std, n * (n - 1))])
        self._process_scale = np.tile(self._process_std, n)
        self._normals_kernel = normals.KEPT_NORMALS_BATCH_KERNEL
        if self._normals_kernel is not None and not normals.kernel_matches_numpy(self._normals_kernel):
            self._normals_kernel = None  # a numba whose normals differ from this NumPy's: keep NumPy's streams
        self._chunk = c = NOISE_CHUNK if self.record_episodes else BATCH_NOISE_CHUNK
        self._sensor_noise = np.zeros((b, c, kept))
        self._process_noise = np.zeros((b, c, n, 3))
        # each world's "sensors" and "process" streams: raw PCG64 states (gtpslam_env.normals.raw_states)
        self._sensor_states = np.zeros((b, 4), dtype=np.uint64)
        self._process_states = np.zeros((b, 4), dtype=np.uint64)
        self._np_random: list[np.random.Generator | None] = [None] * b
        # each world's scenario: (its reset's draws, its index there), the full Scenario built when asked for
        self._scenarios: list[tuple[ScenarioBatch, int] | Scenario | None] = [None] * b
        self.recorders: list[Any] = [None] * b
        self.seeds = np.full(b, -1, dtype=np.int64)
        self.states = np.zeros((b, n, 3))
        self.k = np.zeros(b, dtype=np.int64)
        self.active = np.zeros((b, n), dtype=bool)
        self.done = np.ones(b, dtype=bool)
        self.started = np.zeros(b, dtype=bool)
        self.finish_steps = np.full((b, n), -1, dtype=np.int64)
        self.collision = np.zeros((b, n), dtype=bool)
        self.off_road = np.zeros((b, n), dtype=bool)
        self.landmarks = np.zeros((b, n_lm, 2))
        self.road: Road | None = None  # the config's road: the same in every world
        self._road_bounds: np.ndarray | None = None  # (B, K+1, 2, N) the road term's y limits, step-major
        self._road_constants: tuple[float, ...] = ()  # σ_road and, if on, the road barrier's (game.road_tuple)
        self._proximity: tuple[float, float, float] | None = None
        self._frames: np.ndarray | None = None  # (B, K+1, N, 3) a curved road's frames, step-major
        self._control_ref: np.ndarray | None = None  # (B, K, N) its lane-keeping yaw rates
        self.lane_targets = np.zeros((b, k_max + 1, n))  # step-major: one world's step is a contiguous row
        self._table_cache: dict[bytes, np.ndarray] = {}
        self.sigma_lane = np.ones((b, n))
        self.sigma_heading = np.ones((b, n))
        self.sigma_control = np.ones((b, n))
        self._sigma_interaction = float(config["sigma_interaction"])
        self._lane_target_table = np.zeros((b, k_max + 1, m, 3))
        self._obs: dict[str, np.ndarray] = {
            "state": np.zeros((b, m, 3)),
            "landmarks": np.zeros((b, m, n_lm, 2)),
            "landmarks_mask": np.zeros((b, m, n_lm), dtype=bool),
            "vehicles": np.zeros((b, m, n - 1, 2)),
            "vehicles_mask": np.zeros((b, m, n - 1), dtype=bool),
        }

    # --- episodes ----------------------------------------------------------------------

    def reset(self, worlds: np.ndarray, seeds: Sequence[int | None]) -> None:
        """Start a new episode in each of ``worlds`` (indices), seeded by ``seeds`` (``None``: the
        world's next seed, Gymnasium's rule; see :func:`next_episode_seed`)."""
        worlds = np.asarray(worlds, dtype=np.int64)
        if worlds.size == 0:
            return
        seeds = list(seeds)
        if len(seeds) != worlds.size:
            raise ValueError(f"{len(seeds)} seeds for {worlds.size} worlds: expected one seed per world")
        drawn = []
        for w, seed in zip(worlds.tolist(), seeds, strict=True):
            self._np_random[w], seed = next_episode_seed(self._np_random[w], seed)
            drawn.append(seed)
        batch = self._factory.draw(drawn)  # every world's draws in one call; no Scenario built unless asked for
        self.seeds[worlds] = drawn
        g = self._factory.true_template  # every seed's road, traffic and curved-road fields
        objectives = self._factory.true_objectives(batch)
        self.road = self._factory.road
        self._proximity = stage_proximity(g)
        self.states[worlds] = batch.initial_states
        self.landmarks[worlds] = batch.landmarks
        lane_targets = objectives["lane_targets"]  # (W, N, K+1)
        self.lane_targets[worlds] = lane_targets.transpose(0, 2, 1)
        for name in ("sigma_lane", "sigma_heading", "sigma_control"):
            getattr(self, name)[worlds] = objectives[name]
        if g.road:
            if self._road_bounds is None:
                self._road_bounds = np.zeros((self.num_worlds, self.horizon + 1, 2, self.n_vehicles))
            self._road_bounds[worlds, :, 0] = g.road_low.T
            self._road_bounds[worlds, :, 1] = g.road_high.T
            self._road_constants = road_tuple(g, None, None)[2:]
        if g.curved:
            if self._frames is None:
                self._frames = np.zeros((self.num_worlds, self.horizon + 1, self.n_vehicles, 3))
                self._control_ref = np.zeros((self.num_worlds, self.horizon, self.n_vehicles))
            self._frames[worlds] = g.road_frames.transpose(1, 0, 2)
            self._control_ref[worlds] = g.control_ref.T
        self._lane_target_table[worlds] = np.stack([self._observed_table(t) for t in lane_targets])
        self.k[worlds] = 0  # before the first draws: they are sized by the steps left
        self._process_states[worlds] = normals.stream_raw_states(drawn, "process")
        self._sensor_states[worlds] = normals.stream_raw_states(drawn, "sensors")
        self._refill_sensor(worlds)
        world_list = worlds.tolist()
        for i, w in enumerate(world_list):
            self._scenarios[w] = (batch, i)
        start_worlds = getattr(self.opponents, "start_worlds", None)
        if start_worlds is not None:
            start_worlds(world_list, batch)
        else:
            for w in world_list:
                self.opponents.start(w, self.scenario(w))
        if self._applied is not None:
            self._applied[worlds] = np.nan
        if self.record_episodes:
            from gtpslam_env.recorder import EpisodeRecorder

            for w in world_list:
                sc = self.scenario(w)
                self.recorders[w] = EpisodeRecorder(sc, self._others, self._rb_std, self._rel_std)
                self.recorders[w].record_states(0, sc.initial_states)
        self.active[worlds] = True
        self.done[worlds] = False
        self.started[worlds] = True
        self.finish_steps[worlds] = -1
        self._sense(worlds)
        collision, off_road = contacts(self.states[worlds], self.active[worlds], self.road, self._pairs)
        self.collision[worlds] = collision
        self.off_road[worlds] = off_road

    def scenario(self, world: int) -> Scenario:
        """World ``world``'s :class:`~gtpslam_env.scenario.Scenario` of its current episode (built at the first call
        after its reset: a reset draws the worlds' arrays only, :meth:`~gtpslam_env.scenario.ScenarioFactory.draw`)."""
        entry = self._scenarios[int(world)]
        if entry is None:
            raise EpisodeOverError(f"world {world} has no episode yet: call reset() first")
        if isinstance(entry, tuple):
            batch, i = entry
            entry = self._scenarios[int(world)] = batch[i]
        return entry

    def _observed_table(self, lane_targets: np.ndarray) -> np.ndarray:
        """The observed vehicles' rows of :func:`gtpslam_env.observation.lane_target_table` (cached: without hidden
        driver variation every seed has the same lane targets)."""
        key = lane_targets.tobytes()
        table = self._table_cache.get(key)
        if table is None:
            if len(self._table_cache) > 256:
                self._table_cache.clear()
            table = self._table_cache[key] = lane_target_table(lane_targets, self._dt)[:, self._observers]
        return table

    def _refill_sensor(self, worlds: np.ndarray) -> None:
        """The next chunk of sensor noise of ``worlds`` (indices), each at a multiple of the chunk: the states left in
        its episode from this one, at most a chunk (a shorter draw is the first rows of a longer one, and the
        stream is reseeded at the next reset)."""
        rows = np.minimum(self._chunk, self.horizon + 1 - self.k[worlds])
        normals.kept_normals(
            self._normals_kernel,
            self._sensor_states,
            worlds,
            rows,
            self._sensor_keep,
            self._sensor_scale,
            self._sensor_noise,
        )

    def _refill_process(self, worlds: np.ndarray) -> None:
        """The next chunk of process noise of ``worlds``: the steps left, at most a chunk."""
        rows = np.minimum(self._chunk, self.horizon - self.k[worlds])
        out = self._process_noise.reshape(self.num_worlds, self._chunk, -1)  # a view: (B, C, N * 3)
        normals.kept_normals(
            self._normals_kernel, self._process_states, worlds, rows, self._process_keep, self._process_scale, out
        )

    def stream_state(self, world: int, name: str) -> dict[str, Any]:
        """World ``world``'s ``"sensors"`` or ``"process"`` stream as NumPy's ``bit_generator.state`` (where the
        single env's generator of that stream would be after the same draws)."""
        states = {"sensors": self._sensor_states, "process": self._process_states}
        if name not in states:
            raise ValueError(f"stream {name!r} is not a noise stream of the batch: expected 'sensors' or 'process'")
        return normals.state_dict(states[name][int(world)])

    # --- one step ------------------------------------------------------------------------

    def step(self, ego_controls: np.ndarray, run: np.ndarray) -> dict[str, np.ndarray]:
        """Advance the worlds marked ``run`` ``(B,)`` by one step, the ego with yaw rates
        ``ego_controls`` ``(B,)`` (valid: finite, within the bound). Worlds not run are left as
        they are. Returns per-world arrays ``(B,)`` of the ego: ``reward``, ``stage_cost``,
        ``terminated``, ``truncated`` (meaningless where not run)."""
        if np.any(run & self.done):
            bad = np.flatnonzero(run & self.done)
            raise EpisodeOverError(f"worlds {bad.tolist()} have ended their episodes: reset them first")
        n, b = self.n_vehicles, self.num_worlds
        all_run = bool(run.all())
        k = self.k
        states = self.states
        stepped = self.active if all_run else self.active & run[:, None]
        if self._applied is None:
            actions = self.opponents.actions(k, states, stepped)
        else:
            actions = self.opponents.actions(k, states, stepped, applied=self._applied)
        controls = opponent_yaw_rates(actions, self._max_yaw_rate)
        controls[:, 0] = ego_controls
        controls = np.where(stepped, controls, 0.0)
        if self._applied is not None:
            self._applied[run] = controls[run]
        slot = k % self._chunk
        noise = None
        if self._process_on:
            due = np.flatnonzero((slot == 0) & run)
            if due.size:
                self._refill_process(due)
            noise = self._process_noise[np.arange(b), slot]  # scaled at the draw
        new = advance(states, controls, self._speed, self._dt, noise, stepped)
        if not all_run:
            new = np.where(run[:, None, None], new, states)
        x_before = states[..., 0]
        self.states = new
        k_new = k + run
        self.k = k_new
        if self.record_episodes:
            for w in np.flatnonzero(run).tolist():
                self.recorders[w].record_states(int(k_new[w]), new[w])
                self.recorders[w].record_controls(int(k[w]), controls[w])
        due = np.flatnonzero((k_new % self._chunk == 0) & run)
        if due.size:
            self._refill_sensor(due)
        self._sense(None if all_run else np.flatnonzero(run))
        collision, off_road = contacts(new, self.active, self.road, self._pairs)
        self.collision, self.off_road = collision, off_road
        at = (np.arange(b), np.minimum(k_new, self.horizon))
        lane_y = self.lane_targets[at]
        road = None
        if self._road_bounds is not None:
            bounds = self._road_bounds[at]  # (B, 2, N)
            road = (bounds[:, 0], bounds[:, 1], *self._road_constants)
        frames = {}
        if self._frames is not None:
            ref_at = (np.arange(b), np.clip(k_new - 1, 0, self.horizon - 1))
            frames = {"frames": self._frames[at], "control_ref": self._control_ref[ref_at]}
        costs = stage_costs_at(
            new,
            controls,
            lane_y,
            self.sigma_lane,
            self.sigma_heading,
            self.sigma_control,
            self._sigma_interaction,
            self.active,
            road=road,
            proximity=self._proximity,
            **frames,
        )
        x_after = new[..., 0]
        if self.road.closed:  # the distance gained along the ring's reference line
            x_before, x_after = np.zeros_like(x_after), self.road.progress(states, new)
        step_rewards = rewards(x_before, x_after, costs, collision, off_road, self._step_length, self._weights)
        on_collision, on_off_road = self._terminate
        terminated = np.zeros((b, n), dtype=bool)
        if on_collision:
            terminated |= collision
        if on_off_road:
            terminated |= off_road
        terminated &= run[:, None]
        truncated = (k_new >= self.horizon) & run
        if terminated.any():
            self.finish_steps = np.where(terminated, k_new[:, None], self.finish_steps)
            self.active = self.active & ~terminated
        if truncated.any():
            self.finish_steps = np.where(truncated[:, None] & self.active, k_new[:, None], self.finish_steps)
        ego_terminated = terminated[:, 0]
        self.done = self.done | ((ego_terminated | truncated | ~self.active.any(axis=1)) & run)
        return {
            "reward": step_rewards[:, 0],
            "stage_cost": costs[:, 0],
            "terminated": ego_terminated,
            "truncated": truncated,
            "costs": costs,
            "rewards": step_rewards,
        }

    def _sense(self, worlds: np.ndarray | None) -> None:
        """The observed vehicles' returns at the current step of ``worlds`` (``None``: all)."""
        sel = slice(None) if worlds is None else worlds
        n, n_lm, m = self.n_vehicles, self.n_landmarks, self._m
        s = self.states[sel]
        k = self.k[sel]
        active = self.active[sel]
        rows = np.arange(s.shape[0]) if worlds is None else worlds
        slot = k % self._chunk
        split = m * n_lm * 2  # the chunk's rows are scaled already; each gather is a fresh contiguous array
        lm_noise = self._sensor_noise[rows, slot, :split].reshape(-1, m, n_lm, 2)
        rel_noise = self._sensor_noise[rows, slot, split:].reshape(-1, m, n - 1, 2)
        observers = s[:, self._observers]
        obs_active = active[:, self._observers]
        others = self._others[self._observers]  # (M, N-1)
        if self._landmark_kernel is not None:  # every world's returns in one compiled pass, the single env's loops
            landmarks = self.landmarks[sel]
            z, lm_mask = self._landmark_kernel(observers, landmarks, lm_noise, *self._kernel_sensing, obs_active)
            zr, rel_mask = self._vehicle_kernel(s, others, rel_noise, *self._kernel_vehicle_sensing, active)
        else:
            all_active = bool(active.all())
            z, lm_mask = landmark_returns(
                observers, self.landmarks[sel], lm_noise, *self._sensing, None if all_active else obs_active
            )
            pair_active = None if all_active else obs_active[..., None] & active[:, others]
            zr, rel_mask = vehicle_returns(observers, s[:, others], rel_noise, *self._vehicle_sensing, pair_active)
        obs = self._obs
        fresh = {"state": observers.copy(), "landmarks": z, "landmarks_mask": lm_mask}
        fresh.update({"vehicles": zr, "vehicles_mask": rel_mask})
        for key, value in fresh.items():
            if worlds is None:
                obs[key] = value  # fresh arrays every step: no copy needed
            else:
                obs[key][sel] = value
        if self.record_episodes:
            for i, w in enumerate(rows.tolist()):
                self.recorders[w].record_returns(int(k[i]), z[i], lm_mask[i], zr[i], rel_mask[i])

    # --- what the ego sees ----------------------------------------------------------------

    def ego_observation(self, worlds: np.ndarray | None = None) -> dict[str, np.ndarray] | np.ndarray:
        """The ego observation of ``worlds`` (``None``: every world, in order): a dict of ``(W, …)``
        arrays (the single env's keys and dtypes) or, with ``config["observation"] = "flat"``, one
        ``(W, D)`` float32 array. Fresh arrays."""
        obs = self._obs
        rows = np.arange(self.num_worlds) if worlds is None else np.asarray(worlds)
        sel = slice(None) if worlds is None else rows  # every world: views of the returns (copied or scaled below)
        k = np.minimum(self.k[rows], self.horizon)
        parts = {
            "state": obs["state"][sel, 0],
            "lane_target": self._lane_target_table[rows, k, 0],
            "progress": self._progress[k][:, None],
            "landmarks": obs["landmarks"][sel, 0],
            "landmarks_mask": obs["landmarks_mask"][sel, 0].astype(np.float64),
            "vehicles": obs["vehicles"][sel, 0],
            "vehicles_mask": obs["vehicles_mask"][sel, 0].astype(np.float64),
        }
        if self._norm is not None:
            parts = self._norm.apply(parts)  # new arrays of the scaled keys
        if self._flat:
            return flatten_frame(parts, self._layout)
        if worlds is None and self._norm is None:
            for key in ("state", "landmarks", "vehicles"):
                parts[key] = parts[key].copy()
        return parts

    def episode_log(self, world: int) -> Any:
        """World ``world``'s :class:`~gtpslam_env.log.EpisodeLog` so far (needs ``record_episodes``)."""
        if not self.record_episodes:
            raise EpisodeOverError("episode logs are off: build the vector env with record_episodes=True")
        if not self.started[world]:
            raise EpisodeOverError(f"world {world} has no episode yet: call reset() first")
        return self.recorders[world].log(int(self.k[world]), self.finish_steps[world])
