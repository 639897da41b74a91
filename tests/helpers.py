"""Builders and checks shared by the tests (one module; test modules import from here, never
from each other).

- episodes and their comparison: :func:`run_parallel`, :func:`lane_keeping_drivers`,
  :func:`assert_same`, :func:`logs_equal`, :func:`saved_episode`, :func:`tiny_log`,
  :func:`estimate`; recording opponents :class:`StepRecorder`, :class:`WorldStateRecorder`;
- the solver's inputs: :func:`make_measurements` (drawn with the sensor model's own functions,
  :mod:`gtpslam_env.sensors` and :mod:`gtpslam_env.noise`), :func:`small_game`,
  :func:`random_arrays`, :func:`random_measurements`;
- Jacobians: :func:`numerical_jacobian` (of any function), :func:`numerical_jacobians` and
  :func:`analytic_jacobians` (of a GTSAM factor);
- a small, real online estimator (not a built-in), :class:`DeadReckoningOnline`, registered
  process-locally as :data:`DEAD_RECKONING_ONLINE` by :func:`register_dead_reckoning_online`;
  the fixture :func:`restore_registry` (a module imports it to leave the process registry as
  it found it after every test);
- the example scripts, imported: :func:`load_example`;
- policy factories for :mod:`gtpslam_env.evaluation` that misbehave: :func:`two_entry_policy`,
  :func:`nan_at_step_3_policy`, :func:`interrupted_policy`;
- the measured values of the regression tier: :func:`measured`
  (``tests/regression/values.json``, re-measured by ``tests/regression/remeasure.py``) and
  :func:`check_measured` (a computed value against its measured one, with a margin).

:class:`DeadReckoningOnline`: the observer's state by dead reckoning (the motion model driven
by its odometry, zero yaw rate without odometry), every other vehicle at its last-seen
position (placed from the observer's estimate by the inverse of the inter-vehicle
model) and otherwise predicted by the motion model, each landmark at the mean of the
positions its returns place.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from dataclasses import fields, is_dataclass, replace
from functools import cache
from pathlib import Path
from types import ModuleType, SimpleNamespace
from typing import Any

import gtsam
import numpy as np
import pytest

import agents
import estimators
import gtpslam_env
from agents import LaneKeepingAgent
from estimators.online import OnlineEstimate, OnlineStart, StepReturns
from gtpslam_env import dynamics, sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.config import validate_config
from gtpslam_env.dynamics import rollout
from gtpslam_env.game import Game, Measurements
from gtpslam_env.log import EpisodeLog
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns, empty_relative_returns
from gtpslam_env.noise import SensorNoise, gaussian
from gtpslam_env.scenario import make_scenario

VALUES = Path(__file__).parent / "regression" / "values.json"
REMEASURE = "GTPSLAM_REMEASURE"  # set by tests/regression/remeasure.py: a file to record the values in


@cache
def _values() -> dict[str, dict[str, Any]]:
    return json.loads(VALUES.read_text())


def measured(key: str, actual: Any = None) -> Any:
    """The value measured for ``key`` on fixed seeds (``tests/regression/values.json``), for a test
    that compares ``actual`` (what it computed now) with it.

    In a re-measure run (``tests/regression/remeasure.py`` sets ``GTPSLAM_REMEASURE`` to a file)
    ``actual`` is recorded there and returned, so the comparison passes and the run reports the
    new value. Without ``actual`` (a value the test replays, such as the seeds a scan found) a
    re-measure run returns the scan's new value."""
    record = os.environ.get(REMEASURE)
    if record and actual is not None:
        test = os.environ.get("PYTEST_CURRENT_TEST", "").rsplit(" ", 1)[0]
        with open(record, "a") as fd:
            fd.write(json.dumps({"key": key, "value": np.asarray(actual).tolist(), "test": test}) + "\n")
        return actual
    if record and os.environ.get(REMEASURE + "_SCANS"):
        scans = json.loads(Path(os.environ[REMEASURE + "_SCANS"]).read_text())
        if key in scans:
            return scans[key]
    values = _values()
    if key not in values:
        raise KeyError(f"{key!r} is not in {VALUES}: run python tests/regression/remeasure.py --write")
    return values[key]["value"]


MARGINS = ("at most", "at least", "within", "equal")


def check_measured(key: str, actual: Any, *, margin: float = 1.25, kind: str = "at most") -> Any:
    """Assert that ``actual`` (a number or a nested list of them, computed now) keeps to the value
    measured for ``key`` (:func:`measured`), element by element; returns the measured value.

    ``kind``: ``"at most"`` (an error that may not grow): ``actual <= margin · measured``;
    ``"at least"`` (an effect that may not shrink): ``actual >= measured / margin``; ``"within"``
    (a value that may move neither way): ``|actual - measured| <= (margin - 1) · |measured|``;
    ``"equal"`` (counts, seeds, steps): the same.
    The failure names the key and how to re-measure it after a change that moves it on purpose."""
    if kind not in MARGINS:
        raise ValueError(f"kind = {kind!r} is invalid: expected one of {', '.join(MARGINS)}")
    if margin < 1.0:
        raise ValueError(f"margin = {margin!r} is invalid: expected a factor >= 1")
    was = measured(key, actual)
    new, old = np.asarray(actual, dtype=float), np.asarray(was, dtype=float)
    if new.shape != old.shape:
        raise AssertionError(f"{key}: computed shape {new.shape}, measured {old.shape}")
    if kind == "equal":
        ok = bool(np.array_equal(new, old))
    elif kind == "within":
        ok = bool(np.all(np.abs(new - old) <= (margin - 1.0) * np.abs(old)))
    else:
        ok = bool(np.all(new <= margin * old) if kind == "at most" else np.all(new >= old / margin))
    assert ok, (
        f"{key}: computed {new.tolist()}, measured {old.tolist()} ({kind}"
        + ("" if kind == "equal" else f", margin {margin}×")
        + f"); if a change moved it on purpose: python tests/regression/remeasure.py {key}"
    )
    return was


# --- episodes and their comparison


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


def assert_close(a: Any, b: Any, atol: float, path: str = "") -> None:
    """:func:`assert_same` with float arrays and floats equal to ``atol`` (NaNs at the same places)."""
    if is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), path
        for f in fields(a):
            assert_close(getattr(a, f.name), getattr(b, f.name), atol, f"{path}.{f.name}")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{path}: keys {a.keys()} != {b.keys()}"
        for key in a:
            assert_close(a[key], b[key], atol, f"{path}[{key!r}]")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_close(x, y, atol, f"{path}[{i}]")
    elif isinstance(a, np.ndarray) and a.dtype.kind == "f":
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, path
        np.testing.assert_allclose(a, b, rtol=0, atol=atol, err_msg=path)
    elif isinstance(a, float):
        assert isinstance(b, float) and (abs(a - b) <= atol or (np.isnan(a) and np.isnan(b))), f"{path}: {a} != {b}"
    else:
        assert_same(a, b, path)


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


def tiny_log(finish_steps=(3, 3), measured=(0, 2)):
    """Two vehicles, K = 3 steps, three landmarks of which the observer (0) measures ``measured``."""
    config = validate_config(
        {"horizon": 3, "start_lanes": [1, 0], "start_offsets": [10.0, 0.0], "lane_changes": [], "landmarks_count": 3}
    )
    sc = make_scenario(config, seed=0)
    g = sc.true_game
    controls = np.zeros((2, 3))
    states = rollout(g.initial_states, controls, g.speed, g.dt)
    m = len(measured)
    lm = LandmarkReturns(
        np.zeros(m, np.int64), np.zeros(m, np.int64), np.array(measured, np.int64), np.ones((m, 2)), np.ones((m, 2))
    )
    return EpisodeLog.from_episode(
        config=config,
        seed=0,
        states=states,
        controls=controls,
        landmarks=sc.landmarks,
        landmark_kinds=sc.landmark_kinds,
        landmark_returns=lm,
        relative_returns=empty_relative_returns(),
        true_game=sc.true_game,
        nominal_game=sc.nominal_game,
        finish_steps=np.array(finish_steps),
    )


def estimate(states, landmarks):
    """A stand-in estimate: only ``states`` and ``landmarks``, what the metrics read."""
    return SimpleNamespace(states=states, landmarks=landmarks)


def saved_episode(tmp: Path, horizon: int = 40) -> tuple[EpisodeLog, Path]:
    """A short seeded episode saved to ``tmp/ep.npz``, with vehicle 2 cut short at step 25 (as if it crashed)."""
    log = agents.play_episode(config={"noise_std": 0.3, "horizon": horizon}, seed=4)
    log = replace(log, finish_steps=np.array([horizon, horizon, 25, horizon]))
    return log, log.save(tmp / "ep.npz")


# --- the solver's inputs


def make_measurements(
    states: np.ndarray,
    landmarks: np.ndarray,
    rng: np.random.Generator,
    sigma: float = 0.1,
    bearing_sigma: float = 1e-3,
    sensing_range: float = 100.0,
    observer: int = 0,
) -> Measurements:
    """Noisy returns of the landmarks and of the other vehicles, seen by ``observer`` along ``states``."""
    n, k1, _ = states.shape
    noise = SensorNoise(range_std=sigma, bearing_std=bearing_sigma, relative_std=sigma)
    rb = sensors.range_bearing(states[observer][:, None, :], landmarks[None])  # (K+1, L, 2)
    steps, idx = np.nonzero(sensors.in_view(rb[..., 0], rb[..., 1], sensing_range, None))
    std = np.tile(noise.range_bearing_std, (len(steps), 1))
    values = rb[steps, idx] + gaussian(rng, noise.range_bearing_std, (len(steps),))
    values[:, 1] = wrap_angle(values[:, 1])
    lm = LandmarkReturns(steps, np.full_like(steps, observer), idx, values, std)
    others = np.array([j for j in range(n) if j != observer])
    rs, rt = np.meshgrid(np.arange(k1), others, indexing="ij")
    rs, rt = rs.ravel(), rt.ravel()
    z = sensors.relative_position(states[observer, rs], states[rt, rs])
    keep = sensors.in_view(np.hypot(z[:, 0], z[:, 1]), np.arctan2(z[:, 1], z[:, 0]), sensing_range, None)
    rs, rt, z = rs[keep], rt[keep], z[keep]
    rstd = np.tile(noise.relative_position_std, (len(rs), 1))
    values = z + gaussian(rng, noise.relative_position_std, (len(rs),))
    rel = RelativeReturns(rs, np.full_like(rs, observer), rt, values, rstd)
    return Measurements(landmark_returns=lm, relative_returns=rel)


def small_game(n: int = 3, horizon: int = 6, free_initial=(False, True, True), seed: int = 0) -> Game:
    """A short random game for exact checks (dynamics σ large enough for finite differences)."""
    rng = np.random.default_rng(seed)
    initial = np.stack([10.0 * np.arange(n), rng.choice([0.0, 4.0, 8.0], n), rng.uniform(-0.2, 0.2, n)], axis=1)
    std = np.where(np.asarray(free_initial)[:, None], np.array([1.0, 0.2, 0.01]), 0.0)
    return Game(
        speed=30.0,
        dt=0.2,
        lane_targets=rng.choice([0.0, 4.0, 8.0], (n, horizon + 1)),
        sigma_lane=rng.uniform(0.5, 2.0, n),
        sigma_heading=rng.uniform(0.05, 0.2, n),
        sigma_control=rng.uniform(0.02, 0.05, n),
        sigma_dynamics=np.array([0.03, 0.04, 0.005]),
        sigma_interaction=0.05,
        initial_states=initial,
        initial_std=std,
    )


def random_arrays(game: Game, rng: np.random.Generator, n_landmarks: int = 4):
    """Random states (spread out, headings in ±1.2 rad), controls and landmarks for ``game``."""
    n, k = game.n_players, game.horizon
    states = np.empty((n, k + 1, 3))
    states[..., 0] = 10.0 * np.arange(n)[:, None] + 6.0 * np.arange(k + 1)[None] + rng.normal(size=(n, k + 1))
    states[..., 1] = 4.0 * np.arange(n)[:, None] + rng.normal(size=(n, k + 1))
    states[..., 2] = rng.uniform(-1.2, 1.2, (n, k + 1))
    controls = rng.normal(size=(n, k)) * 0.3
    landmarks = np.stack([rng.uniform(0, 6.0 * k, n_landmarks), rng.choice([-6.0, 14.0], n_landmarks)], axis=1)
    return states, controls, landmarks


def random_measurements(game: Game, states, landmarks, rng: np.random.Generator, observer: int = 0):
    """Random returns (including step 0) around the true values, observer ``observer``."""
    n, k = game.n_players, game.horizon
    m = 3 * k
    steps = rng.integers(0, k + 1, m)
    steps[0] = 0
    lidx = rng.integers(0, len(landmarks), m)
    std = rng.uniform(0.05, 0.5, (m, 2))
    std[:, 1] *= 0.02
    values = sensors.range_bearing(states[observer, steps], landmarks[lidx]) + rng.normal(size=(m, 2)) * std
    lm = LandmarkReturns(steps, np.full(m, observer), lidx, values, std)
    targets = rng.choice([j for j in range(n) if j != observer], m)
    rsteps = rng.integers(0, k + 1, m)
    rsteps[:2] = 0
    rstd = rng.uniform(0.05, 0.5, (m, 2))
    z = sensors.relative_position(states[observer, rsteps], states[targets, rsteps]) + rng.normal(size=(m, 2)) * rstd
    rel = RelativeReturns(rsteps, np.full(m, observer), targets, z, rstd)
    return Measurements(landmark_returns=lm, relative_returns=rel)


# --- Jacobians


def numerical_jacobian(fn, x, eps=1e-6):
    """Central differences of ``fn`` at ``x``: shape ``fn(x).shape + x.shape``."""
    x = np.asarray(x, dtype=float)
    f0 = np.asarray(fn(x))
    jac = np.zeros(f0.shape + x.shape)
    for idx in np.ndindex(x.shape):
        dx = np.zeros_like(x)
        dx[idx] = eps
        diff = np.asarray(fn(x + dx)) - np.asarray(fn(x - dx))
        jac[(...,) + idx] = diff / (2 * eps)
    return jac


def sub_values(values: gtsam.Values, keys) -> gtsam.Values:
    """The entries of ``keys`` alone (``x`` keys are Pose2, the rest vectors)."""
    sub = gtsam.Values()
    for key in keys:
        if gtsam.Symbol(key).chr() == ord("x"):
            sub.insert(key, values.atPose2(key))
        else:
            sub.insert(key, values.atVector(key))
    return sub


def numerical_jacobians(factor, values: gtsam.Values, h: float = 1e-6) -> list[np.ndarray]:
    """Central differences of the whitened error w.r.t. each key's tangent (via Values.retract)."""
    keys = list(factor.keys())
    sub = sub_values(values, keys)
    dims = {key: sub.zeroVectors().at(key).size for key in keys}
    out = []
    for key in keys:
        cols = []
        for d in range(dims[key]):
            errs = []
            for sign in (1.0, -1.0):
                delta = gtsam.VectorValues()
                for k2 in keys:
                    e = np.zeros(dims[k2])
                    if k2 == key:
                        e[d] = sign * h
                    delta.insert(k2, e)
                errs.append(factor.whitenedError(sub.retract(delta)))
            cols.append((errs[0] - errs[1]) / (2 * h))
        out.append(np.stack(cols, axis=1))
    return out


def analytic_jacobians(factor, values: gtsam.Values) -> list[np.ndarray]:
    """The whitened Jacobian blocks of ``factor`` linearised at ``values``, one per key."""
    a, _ = gtsam.JacobianFactor(factor.linearize(values)).jacobian()
    out, col = [], 0
    for key in factor.keys():
        d = values.zeroVectors().at(key).size
        out.append(a[:, col : col + d])
        col += d
    return out


# --- a small online estimator


DEAD_RECKONING_ONLINE = "test-dead-reckoning"


class DeadReckoningOnline:
    """See the module docstring. ``fail_steps``: steps whose update reports no convergence
    and keeps the last estimate, extended by the prediction (the contract's failure path)."""

    def __init__(self, fail_steps: tuple[int, ...] | list[int] = ()) -> None:
        self.options = {"fail_steps": list(fail_steps)}
        self._fail = set(int(k) for k in fail_steps)

    def start(self, start: OnlineStart) -> None:
        self.game, self.observer = start.game, start.observer
        self.states: list[np.ndarray] = []
        self.controls: list[np.ndarray] = []
        self.landmark_sums: dict[int, np.ndarray] = {}
        self.landmark_counts: dict[int, int] = {}
        self.last: OnlineEstimate | None = None

    def _predict(self, odometry) -> tuple[np.ndarray, np.ndarray]:
        u = np.zeros(self.game.n_players)
        if len(odometry):
            u[self.observer] = float(odometry.values[0])
        return dynamics.step(self.states[-1], u, self.game.speed, self.game.dt), u

    def update(self, returns: StepReturns) -> OnlineEstimate:
        k = returns.step
        if k == 0:
            x = np.array(self.game.initial_states, dtype=float)
        else:
            x, u = self._predict(returns.odometry)
            self.controls.append(u)
        converged = k not in self._fail
        ego = x[self.observer]
        if converged and len(returns.vehicles):  # a failed update keeps the prediction
            x[returns.vehicles.target, :2] = sensors.position_from_relative(ego, returns.vehicles.values)
        placed = sensors.landmark_from_range_bearing(ego, returns.landmarks.values)  # every landmark returned so far
        for lm, p in zip(returns.landmarks.landmark.tolist(), placed, strict=True):
            self.landmark_sums[lm] = self.landmark_sums.get(lm, np.zeros(2)) + p
            self.landmark_counts[lm] = self.landmark_counts.get(lm, 0) + 1
        self.states.append(x)
        ids = np.array(sorted(self.landmark_sums), dtype=np.int64)
        landmarks = np.array([self.landmark_sums[i] / self.landmark_counts[i] for i in ids.tolist()]).reshape(-1, 2)
        n = self.game.n_players
        self.last = OnlineEstimate(
            step=k,
            states=np.stack(self.states, axis=1),
            controls=np.array(self.controls, dtype=float).T.reshape(n, k),
            landmark_ids=ids,
            landmarks=landmarks,
            converged=converged,
            extra={"returns": len(returns.landmarks) + len(returns.vehicles)},
        )
        return self.last

    def current(self) -> OnlineEstimate:
        return self.last


def register_dead_reckoning_online() -> str:
    """Register :class:`DeadReckoningOnline` in this process (once) and return its name."""
    if DEAD_RECKONING_ONLINE not in estimators.names(kind="online"):
        estimators.register(DEAD_RECKONING_ONLINE, DeadReckoningOnline, kind="online")
    return DEAD_RECKONING_ONLINE


@pytest.fixture(autouse=True)
def restore_registry():
    """Every test leaves the process registry of estimators as it found it (autouse where imported)."""
    from estimators import registry

    before = dict(registry._registered)
    yield
    registry._registered.clear()
    registry._registered.update(before)


# --- the example scripts

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load_example(name: str) -> ModuleType:
    """``examples/<name>.py`` imported as the module ``name`` (registered in ``sys.modules``: the
    script's dataclasses look their module up)."""
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def curved_game(seed: int = 0, horizon: int = 6) -> Game:
    """:func:`small_game` with the traffic terms on and random road frames (headings in ±1.2 rad,
    origins near the random states of :func:`random_arrays`) and lane-keeping yaw rates: every
    term of a curved road's game, for exact checks."""
    from dataclasses import replace

    game = small_game(seed=seed, horizon=horizon)
    rng = np.random.default_rng(100 + seed)
    n, k1 = game.lane_targets.shape
    frames = np.empty((n, k1, 3))
    frames[..., 0] = 10.0 * np.arange(n)[:, None] + 6.0 * np.arange(k1)[None] + rng.normal(size=(n, k1))
    frames[..., 1] = rng.normal(size=(n, k1))
    frames[..., 2] = rng.uniform(-1.2, 1.2, (n, k1))
    return replace(
        game,
        speed=np.array([30.0, 27.0, 33.0]),
        proximity_length=14.0,
        proximity_width=6.0,
        sigma_proximity=0.2,
        road_low=np.full((n, k1), 1.0),
        road_high=np.full((n, k1), 7.0),
        sigma_road=0.5,
        road_frames=frames,
        control_ref=rng.uniform(0.1, 0.3, (n, k1 - 1)),
    )


# --- policy factories for gtpslam_env.evaluation (specs "tests.helpers:NAME") ------------------


def two_entry_policy(scenario, agent_index):
    """A policy whose action has the wrong shape ``(2,)``."""
    return lambda observation, step=None: np.zeros(2, dtype=np.float32)


def nan_at_step_3_policy(scenario, agent_index):
    """Zero yaw rates, then NaN at step 3."""
    return lambda observation, step=None: np.array([np.nan if step == 3 else 0.0], dtype=np.float32)


def interrupted_policy(scenario, agent_index):
    """Zero yaw rates; a ``KeyboardInterrupt`` at step 2 of the episode with the seed's second value."""

    def act(observation, step=None):
        if scenario.seed % 2 == 1 and step == 2:
            raise KeyboardInterrupt
        return np.zeros(1, dtype=np.float32)

    return act


NOT_CALLABLE = 42


# --- the speed channel (longitudinal="acceleration")


def speed_game(seed: int = 0, **kwargs) -> Game:
    """:func:`tests.helpers.small_game` with the speed channel, each driver at another current speed."""
    game = small_game(seed=seed)
    return replace(
        game,
        longitudinal="acceleration",
        sigma_speed=0.8,
        sigma_accel=1.5,
        initial_speed=np.array([29.0, 31.0, 30.5]),
        **kwargs,
    )


def speed_controls(game: Game, rng: np.random.Generator) -> np.ndarray:
    """Random speed-channel controls ``(N, K, 2)``: yaw rates of σ 0.3 rad/s, speeds about 30 m/s."""
    yaw = rng.normal(size=(game.n_players, game.horizon)) * 0.3
    return np.stack([yaw, 30.0 + rng.normal(size=yaw.shape)], axis=-1)


FOLLOW_HORIZON = 30


def follow_game(longitudinal: str = "acceleration") -> Game:
    """Two drivers in one lane they cannot leave (a hard road term), the one behind 5 m/s faster and 20 m
    back, with the suite's proximity and contact terms: at constant speed it runs into the one ahead
    within the 6 s horizon; with the speed channel it can brake."""
    k = FOLLOW_HORIZON
    extra = {"longitudinal": longitudinal} if longitudinal != "constant" else {}
    return Game(
        speed=np.array([30.0, 25.0]),
        dt=0.2,
        lane_targets=np.zeros((2, k + 1)),
        sigma_lane=np.ones(2),
        sigma_heading=np.full(2, 0.1),
        sigma_control=np.full(2, 0.03),
        sigma_dynamics=np.array([3e-4, 3e-4, 3e-5]),
        sigma_interaction=0.05,
        initial_states=np.array([[0.0, -0.2, 0.0], [20.0, 0.2, 0.0]]),
        initial_std=np.zeros((2, 3)),
        proximity_length=10.0,
        proximity_width=4.0,
        sigma_proximity=0.05,
        contact_length=7.425,
        contact_width=3.182,
        sigma_contact=0.01,
        road_low=np.full((2, k + 1), -0.5),
        road_high=np.full((2, k + 1), 0.5),
        sigma_road=0.01,
        **extra,
    )
