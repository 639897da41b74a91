"""Helpers of the solver tests: observations, small random games and arrays.

Observations are drawn with the sensor model's own functions (:mod:`gtpslam_env.sensors`
for the returns and what is in view, :mod:`gtpslam_env.noise` for σ and the noise)."""

from __future__ import annotations

import numpy as np

from gtpslam_env import sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.game import Game, Observations
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns
from gtpslam_env.noise import SensorNoise, gaussian


def make_observations(
    states: np.ndarray,
    landmarks: np.ndarray,
    rng: np.random.Generator,
    sigma: float = 0.1,
    bearing_sigma: float = 1e-3,
    sensing_range: float = 100.0,
    observer: int = 0,
) -> Observations:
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
    return Observations(landmark_returns=lm, relative_returns=rel)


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


def random_observations(game: Game, states, landmarks, rng: np.random.Generator, observer: int = 0):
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
    return Observations(landmark_returns=lm, relative_returns=rel)
