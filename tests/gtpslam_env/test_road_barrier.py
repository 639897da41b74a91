"""The road barrier (``config["road_barrier"]``, :mod:`gtpslam_env.game`): its residual and Jacobian, zero well
inside the road, ``w/e − 1`` nearer the edge and its tangent below ``δ``, the hinge unchanged when it is off, the
same in the world and the told game, validated, kept by the episode log and the problem, seen by the factor graph
and the batched env."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gtpslam_env import game as G
from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.scenario import make_scenario
from gtpslam_env.scenarios import CONTACT, ROAD_BARRIER, ROAD_BARRIER_RELAX
from gtpslam_env.simulation import VEHICLE_LENGTH
from tests.helpers import curved_game, small_game

DELTA = ROAD_BARRIER_RELAX
BARRIER = (1.5, 1.0, 0.05, DELTA)  # (w, inset, σ_rb, δ): scenarios.ROAD_BARRIER's with the suite's inset


def barrier_game(frames: bool = False) -> G.Game:
    """A small game with the road term (limits 1 and 7 m) and the barrier, on a straight or a curved road."""
    game = curved_game(seed=2) if frames else small_game(seed=2)
    n, k1 = game.lane_targets.shape
    w, inset, sigma, relax = BARRIER
    return replace(
        game,
        road_low=np.full((n, k1), 1.0),
        road_high=np.full((n, k1), 7.0),
        sigma_road=0.1,
        road_barrier_width=w,
        road_barrier_inset=inset,
        sigma_road_barrier=sigma,
        road_barrier_relax=relax,
    )


def states_at(y: np.ndarray) -> np.ndarray:
    x = np.zeros(np.shape(y) + (3,))
    x[..., 0] = np.arange(np.size(y)).reshape(np.shape(y))
    x[..., 1] = y
    x[..., 2] = 0.1
    return x


def test_the_suite_constants_follow_from_the_geometry():
    """δ is where the barrier charges what the contact barrier charges two cars touching end to end."""
    w, sigma, relax = ROAD_BARRIER["road_barrier"]
    end_to_end = (CONTACT["contact"][0] / VEHICLE_LENGTH - 1.0) / CONTACT["sigma_contact"]
    assert relax == DELTA and 0.0 < relax < w
    assert (w / relax - 1.0) / sigma == pytest.approx(end_to_end, rel=1e-12)


def test_the_barrier_is_zero_well_inside_the_road_and_its_tangent_past_delta():
    """Limits 1 and 7 m, inset 1 m: the edges at 0 and 8 m. The barrier is exactly zero where the centre is at
    least w = 1.5 m from both edges, ``(w/e − 1)/σ_rb`` nearer (10 at the limits, e = 1 m), and below e = δ the
    tangent there: continuous, as steep as at δ, growing without bound past the edge (13,700 a step on it)."""
    low, high = np.array(1.0), np.array(7.0)
    inside = np.linspace(1.5, 6.5, 41)
    assert np.array_equal(G.road_barrier_residual(inside, low, high, BARRIER), np.zeros(41))
    np.testing.assert_allclose(G.road_barrier_residual(np.array([1.0, 7.0]), low, high, BARRIER), [10.0, 10.0])
    near = np.array([1.2, 0.9, 0.6, DELTA])  # the lower edge at 0
    r = G.road_barrier_residual(near, low, high, BARRIER)
    np.testing.assert_allclose(r, (1.5 / near - 1.0) / 0.05, rtol=1e-12)
    np.testing.assert_allclose(G.road_barrier_residual(8.0 - near, low, high, BARRIER), r, rtol=1e-12)  # upper edge
    slope = 1.5 / (DELTA**2 * 0.05)
    past = np.array([DELTA - 1e-9, 0.3, 0.0, -1.0, -10.0])
    np.testing.assert_allclose(
        G.road_barrier_residual(past, low, high, BARRIER), r[-1] + slope * (DELTA - past), rtol=1e-12
    )
    assert G.road_barrier_residual(np.array(0.0), low, high, BARRIER) ** 2 == pytest.approx(13_689.0, rel=1e-3)
    np.testing.assert_allclose(G.road_barrier_slope(past, low, high, BARRIER), -slope, rtol=1e-12)
    # in the road residual it adds to the hinge, in the one row: hinge 0 inside the limits
    y = np.array([0.5, 1.2, 4.0])
    r = G.road_residual(states_at(y), low, high, 0.1, barrier=BARRIER)[..., 0]
    hinge = np.maximum(0.0, 1.0 - y) / 0.1
    np.testing.assert_allclose(r, hinge + G.road_barrier_residual(y, low, high, BARRIER))
    assert r[0] == pytest.approx(hinge[0] + 40.0) and r[2] == 0.0  # e = 0.5 m: (3 − 1)/0.05


@pytest.mark.parametrize("frames", [False, True])
def test_the_road_residual_jacobian_with_the_barrier_matches_finite_differences(frames):
    game = barrier_game(frames)
    rng = np.random.default_rng(5)
    i = 1
    f = None if game.road_frames is None else game.road_frames[i]
    states = (np.zeros((game.horizon + 1, 3)) if f is None else f.copy()) + rng.normal(0.0, 0.05, (game.horizon + 1, 3))
    # lateral offsets in the barrier's band, in the hinge beyond the lower limit, and well inside
    d = np.resize([0.3, 1.2, 1.9, 4.0, 6.4, 7.3, 2.3, -0.4], game.horizon + 1)
    normal = np.zeros((game.horizon + 1, 2)) if f is None else np.stack([-np.sin(f[:, 2]), np.cos(f[:, 2])], -1)
    if f is None:
        normal[:, 1] = 1.0
    states[:, :2] += normal * (d - G.lateral_offset(states, f))[:, None]
    low, high = game.road_low[i], game.road_high[i]
    args = (low, high, game.sigma_road, f, game.road_barrier_terms)
    jac = G.road_residual_jacobian(states, *args)
    eps = 1e-6
    for c in range(3):
        step = np.zeros(3)
        step[c] = eps
        numeric = (G.road_residual(states + step, *args) - G.road_residual(states - step, *args)) / (2 * eps)
        np.testing.assert_allclose(jac[..., 0, c], numeric[..., 0], rtol=1e-6, atol=1e-6)
    barrier = G.road_barrier_residual(G.lateral_offset(states, f), low, high, game.road_barrier_terms)
    assert (barrier > 0).sum() >= 3 and (barrier == 0).sum() >= 2  # the checks saw both sides of w


def test_off_the_road_term_is_the_old_hinge_bit_for_bit():
    """Without the barrier (``barrier=None``, or a game with ``road_barrier_width = 0``) the road residual, its
    Jacobian and the stage costs are the hinge's, to the bit."""
    game = replace(barrier_game(), road_barrier_width=0.0)
    assert not game.road_barrier and game.road_barrier_terms is None
    rng = np.random.default_rng(0)
    states = rng.normal(0.0, 1.0, (3, game.horizon + 1, 3))
    states[..., 1] = rng.uniform(-1.0, 9.0, states.shape[:2])
    low, high = game.road_low, game.road_high
    y = states[..., 1]
    hinge = (np.maximum(0.0, low - y) + np.maximum(0.0, y - high)) / game.sigma_road
    assert np.array_equal(G.road_residual(states, low, high, game.sigma_road)[..., 0], hinge)
    jac = G.road_residual_jacobian(states, low, high, game.sigma_road)
    side = (np.where(y > high, 1.0, 0.0) - np.where(y < low, 1.0, 0.0)) / game.sigma_road
    assert np.array_equal(jac[..., 0, 1], side) and not jac[..., 0, [0, 2]].any()
    assert len(G.stage_road(game, 2)) == 3  # (low, high, σ_road): no barrier constants
    u = np.zeros(game.n_players)
    k = 2
    want = G.stage_costs_at(
        states[:, k], u, game.lane_targets[:, k], game.sigma_lane, game.sigma_heading, game.sigma_control, None
    ) + (hinge[:, k] ** 2)
    assert np.array_equal(G.stage_costs(states[:, k], u, k, replace(game, interactions=False)), want)
    on = barrier_game()
    assert np.all(G.stage_costs(states[:, k], u, k, replace(on, interactions=False)) >= want)


def test_the_game_refuses_a_bad_barrier():
    game = barrier_game()
    with pytest.raises(ValueError, match="sigma_road_barrier must be a positive number, got -1"):
        replace(game, sigma_road_barrier=-1.0)
    with pytest.raises(ValueError, match="road_barrier_width must be a positive number, got nan"):
        replace(game, road_barrier_width=float("nan"))
    with pytest.raises(ValueError, match="road_barrier_inset must be a number >= 0, got -0.5"):
        replace(game, road_barrier_inset=-0.5)
    with pytest.raises(ValueError, match=r"road_barrier_relax must be in \(0, road_barrier_width = 1.5\), got 1.5"):
        replace(game, road_barrier_relax=1.5)
    with pytest.raises(ValueError, match="extends the road term"):
        replace(game, road_low=None, road_high=None)


def test_the_config_key_reaches_the_world_and_the_told_game():
    """``road_barrier: [w, σ_rb]`` on a suite scenario: both games (the world's and the one every estimator is
    told) carry it, measured from the edges (the inset is ``road_margin``); off by default, bit for bit."""
    config = validate_config({"scenario": "overtaking", **ROAD_BARRIER})
    scenario = make_scenario(config, seed=3)
    for game in (scenario.true_game, scenario.nominal_game):
        assert game.road_barrier_terms == (1.5, config["road_margin"], 0.05, DELTA)
    plain = make_scenario(validate_config({"scenario": "overtaking"}), seed=3)
    assert not plain.true_game.road_barrier and not plain.nominal_game.road_barrier
    assert validate_config()["road_barrier"] is None


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            {"road_barrier": [1.5, 0.05, 0.4]},
            r"config\['road_barrier'\] = \[1.5, 0.05, 0.4\] extends the road term, which is off",
        ),
        (
            {"scenario": "merge", "road_barrier": [0.3, 0.05, 0.4]},
            r"= \[0.3, 0.05, 0.4\] is invalid: expected None or a list",
        ),
        ({"scenario": "merge", "road_barrier": [1.5, 0.0, 0.4]}, r"= \[1.5, 0.0, 0.4\] is invalid"),
        (
            {"scenario": "merge", "road_barrier": [1.5, 0.05]},
            r"= \[1.5, 0.05\] is invalid: expected None or a list \[w, σ_rb, δ\]",
        ),
        ({"scenario": "merge", "road_barrier": 1.5}, r"config\['road_barrier'\] = 1.5 is invalid"),
    ],
)
def test_bad_barrier_configs_are_named(overrides, message):
    with pytest.raises(ConfigError, match=message):
        validate_config(overrides)


def test_the_episode_log_and_the_problem_keep_the_barrier(tmp_path):
    """A log of a game with the barrier round-trips it (schema 5), the problem tells it to the estimator and a
    problem file keeps it; a log without it writes no barrier field (read as off)."""
    import gymnasium as gym

    from gtpslam_env.datasets.problem_io import read_problem, write_problem
    from gtpslam_env.log import EpisodeLog

    for barrier in (ROAD_BARRIER["road_barrier"], None):
        config = {"scenario": "merge", "opponent": "lane-keeping", "horizon": 8, "road_barrier": barrier}
        env = gym.make("gtpslam_env/Merge-v0", config=config)
        env.reset(seed=4)
        for _ in range(8):
            env.step(np.zeros(1, dtype=np.float32))
        log = env.unwrapped.episode_log
        env.close()
        path = log.save(tmp_path / f"episode-{barrier is None}.npz")
        with np.load(path) as data:
            assert ("true_game/road_barrier_width" in data.files) == (barrier is not None)
        loaded = EpisodeLog.load(path)
        for prefix in ("true_game", "nominal_game"):
            got, want = getattr(loaded, prefix), getattr(log, prefix)
            assert got.road_barrier_terms == want.road_barrier_terms
            np.testing.assert_array_equal(got.road_low, want.road_low)
        problem = loaded.problem()
        assert problem.game.road_barrier_terms == (None if barrier is None else (1.5, 1.0, 0.05, DELTA))
        file = write_problem(problem, tmp_path / f"problem-{barrier is None}.npz")
        assert read_problem(file).game.road_barrier_terms == problem.game.road_barrier_terms


def test_the_factor_graph_charges_the_barrier():
    """The estimators' road factor is game.py's road residual with the barrier: the graph's error is half the
    squared residual, and its Jacobian matches numerical derivatives."""
    from gtpslam_env.solver.factors import RoadTerm, build_problem
    from tests.helpers import analytic_jacobians, numerical_jacobians, random_arrays

    game = barrier_game()
    rng = np.random.default_rng(1)
    states, controls, _ = random_arrays(game, rng)
    states[..., 1] = rng.uniform(0.2, 2.5, states.shape[:2])  # in the barrier's band, some beyond the limit
    problem = build_problem(game, 1, states, controls)
    values = problem.layout.to_values(states, controls, None)
    terms = [t for t in problem.terms if isinstance(t, RoadTerm)]
    assert terms
    for term in terms:
        i = term.i
        want = G.road_residual(
            states[i, term.steps],
            game.road_low[i, term.steps],
            game.road_high[i, term.steps],
            game.sigma_road,
            None,
            game.road_barrier_terms,
        )[..., 0]
        assert np.abs(want).max() > 1.0  # the barrier acts
        got = np.array([factor.error(values) for factor in term.factors])
        np.testing.assert_allclose(got, 0.5 * want**2, rtol=1e-12)
        for factor in term.factors[:4]:
            for a, n in zip(analytic_jacobians(factor, values), numerical_jacobians(factor, values), strict=True):
                np.testing.assert_allclose(a, n, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(n).max()))


def test_the_batched_env_makes_the_single_envs_transitions_with_the_barrier():
    """The batched worlds' road tuple carries the barrier: the same stage costs, rewards and ends as the single
    env to 1e-9 (the wild worlds run into the barrier and off the road)."""
    from tests.gtpslam_env.envs.test_vector_env import run_against_single_envs

    config = {"opponent": "lane-keeping", "road_margin": 1.0, **ROAD_BARRIER, "horizon": 40}
    assert run_against_single_envs(config, 3, 60) >= 2
