"""The contact barrier ``max(0, 1/c − 1)/σ_c`` of the suite's games (:mod:`gtpslam_env.game`): its
residual and Jacobian, exactly zero outside the contact ellipse, unbounded as the cars overlap, the
one residual every user takes (stage costs, potential and player costs, the GTSAM factor, the LQ
rows), its config keys and the suite's constants derived from the vehicles' size."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from gtpslam_env import game as G
from gtpslam_env.batch import VEHICLE_LENGTH, VEHICLE_WIDTH
from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.dynamics import rollout
from gtpslam_env.log import EpisodeLog
from gtpslam_env.measurements import empty_landmark_returns, empty_relative_returns
from gtpslam_env.scenario import make_scenario
from gtpslam_env.scenarios import CONTACT, CONTACT_DODGE_COST, CONTACT_MARGIN, SCENARIOS
from gtpslam_env.solver.factors import ContactTerm, build_problem
from gtpslam_env.solver.lq import lq_approximation
from tests.helpers import analytic_jacobians, numerical_jacobians, random_arrays, small_game

A, B, SIGMA = 7.425, 3.182, 0.01


def _pairs(rng: np.random.Generator, m: int = 200, spread: float = 9.0) -> tuple[np.ndarray, np.ndarray]:
    xi = np.column_stack([rng.uniform(-spread, spread, m), rng.uniform(-4, 4, m), rng.normal(0, 0.1, m)])
    xj = np.column_stack([rng.uniform(-spread, spread, m), rng.uniform(-4, 4, m), rng.normal(0, 0.1, m)])
    return xi, xj


@pytest.mark.parametrize("angle", [None, 0.7])
def test_contact_jacobians_match_finite_differences(angle):
    rng = np.random.default_rng(3)
    xi, xj = _pairs(rng)
    turn = None if angle is None else np.full(len(xi), angle)
    r = G.contact_residual(xi, xj, A, B, SIGMA, turn)
    inside = r[:, 0] > 0
    assert inside.sum() > 20 and (~inside).sum() > 20  # both sides of the envelope are exercised
    hi, hj = G.contact_residual_jacobians(xi, xj, A, B, SIGMA, turn)
    eps = 1e-6
    for d in range(3):
        step = np.zeros(3)
        step[d] = eps
        fd_i = (
            G.contact_residual(xi + step, xj, A, B, SIGMA, turn) - G.contact_residual(xi - step, xj, A, B, SIGMA, turn)
        ) / (2 * eps)
        fd_j = (
            G.contact_residual(xi, xj + step, A, B, SIGMA, turn) - G.contact_residual(xi, xj - step, A, B, SIGMA, turn)
        ) / (2 * eps)
        np.testing.assert_allclose(hi[:, 0, d], fd_i[:, 0], rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(hj[:, 0, d], fd_j[:, 0], rtol=1e-5, atol=1e-4)


def test_contact_is_exactly_zero_outside_the_ellipse_and_unbounded_at_overlap():
    rng = np.random.default_rng(0)
    xi, xj = _pairs(rng, 2000, 20.0)
    c = np.hypot((xi[:, 0] - xj[:, 0]) / A, (xi[:, 1] - xj[:, 1]) / B)
    r = G.contact_residual(xi, xj, A, B, SIGMA)[:, 0]
    hi, _ = G.contact_residual_jacobians(xi, xj, A, B, SIGMA)
    outside = c >= 1.0
    assert outside.sum() > 100
    assert np.all(r[outside] == 0.0) and np.all(hi[outside] == 0.0)  # exactly, not nearly
    assert np.all(r[~outside] > 0.0)
    np.testing.assert_allclose(r[~outside], (1.0 / c[~outside] - 1.0) / SIGMA, rtol=1e-12)
    # along the road, straight at the other car: no ceiling, the residual grows as 1/c
    gaps = np.array([7.0, 5.0, 2.0, 0.5, 0.05, 1e-3])
    ahead = np.column_stack([gaps, np.zeros_like(gaps), np.zeros_like(gaps)])
    values = G.contact_residual(ahead, np.zeros_like(ahead), A, B, SIGMA)[:, 0]
    assert np.all(np.diff(values) > 0.0) and values[-1] > 1e5
    # two coincident centres: finite (floored), so no solver meets an infinity
    assert np.isfinite(G.contact_residual(np.zeros((1, 3)), np.zeros((1, 3)), A, B, SIGMA)).all()


def test_the_contact_cost_beats_the_proximity_hinge_where_the_cars_touch():
    """Where the hinge is bounded (at most 1/σ_p² = 400 a step), the barrier charges thousands when the
    bodies touch end to end or side by side, and more as they overlap."""
    touching = np.array([[VEHICLE_LENGTH, 0.0, 0.0], [0.0, VEHICLE_WIDTH, 0.0]])
    other = np.zeros_like(touching)
    prox = G.proximity_residual(touching, other, 10.0, 4.0, 0.05)[:, 0] ** 2
    contact = G.contact_residual(touching, other, *CONTACT["contact"], CONTACT["sigma_contact"])[:, 0] ** 2
    assert np.all(prox <= 400.0) and np.all(contact > CONTACT_DODGE_COST)


def test_the_suites_contact_constants_follow_from_the_vehicles_size():
    a, b = CONTACT["contact"]
    assert a == pytest.approx(math.sqrt(2) * (VEHICLE_LENGTH + CONTACT_MARGIN), abs=1e-3)
    assert b == pytest.approx(math.sqrt(2) * (VEHICLE_WIDTH + CONTACT_MARGIN), abs=1e-3)
    # the ellipse holds the touching rectangle's corners grown by the margin, and the next lane (4 m) is outside
    corner = math.hypot((VEHICLE_LENGTH + CONTACT_MARGIN) / a, (VEHICLE_WIDTH + CONTACT_MARGIN) / b)
    assert corner == pytest.approx(1.0, abs=1e-3)
    assert 4.0 / b > 1.2
    # σ_c: touching end to end costs more a step than a whole dodge (σ_c at most the derived bound)
    bound = (a / VEHICLE_LENGTH - 1.0) / math.sqrt(CONTACT_DODGE_COST)
    assert CONTACT["sigma_contact"] <= bound


def test_the_contact_term_is_on_in_the_suite_and_off_on_the_papers_highway():
    assert not make_scenario(validate_config({}), 0).true_game.contact
    for name in SCENARIOS:
        if name == "highway":
            continue
        scenario = make_scenario(validate_config({"scenario": name}), 0)
        for game in (scenario.true_game, scenario.nominal_game):  # the world's drivers and the told game
            assert game.contact
            assert (game.contact_length, game.contact_width) == tuple(CONTACT["contact"])
            assert game.sigma_contact == CONTACT["sigma_contact"]
        assert not scenario.true_game.without_interactions().contact
    off = make_scenario(validate_config({"scenario": "merge", "contact": None}), 0).true_game
    assert not off.contact and G.stage_proximity(off) == (10.0, 4.0, 0.05)


@pytest.mark.parametrize(
    "key, value",
    [("contact", [7.0]), ("contact", [7.0, -1.0]), ("contact", "big"), ("sigma_contact", 0.0), ("sigma_contact", "a")],
)
def test_bad_contact_config_is_a_config_error_naming_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        validate_config({"scenario": "merge", key: value})


def contact_game(seed: int, proximity: bool = True) -> G.Game:
    game = small_game(seed=seed)
    prox = {"proximity_length": 14.0, "proximity_width": 6.0, "sigma_proximity": 0.2} if proximity else {}
    return replace(game, contact_length=12.0, contact_width=5.0, sigma_contact=0.3, **prox)


def _close_states(game, rng):
    states, controls, _ = random_arrays(game, rng)
    states[..., 0] = rng.uniform(0.0, 8.0, states.shape[:2])  # every pair within the contact ellipse at times
    states[..., 1] = rng.uniform(0.0, 5.0, states.shape[:2])
    return states, controls


def test_one_contact_residual_in_the_objectives_the_stage_costs_and_the_factors():
    game = contact_game(0)
    rng = np.random.default_rng(0)
    states, controls = _close_states(game, rng)
    pieces = [
        G.contact_residual(states[i], states[j], 12.0, 5.0, 0.3) for i, j in zip(*np.triu_indices(3, 1), strict=True)
    ]
    contact = sum(float(np.sum(p**2)) for p in pieces)
    assert contact > 1.0
    no_contact = replace(game, contact_length=0.0)
    # the potential and the fast potential hold it once per pair, each player its own pairs
    p_on, p_off = G.potential(states, controls, game), G.potential(states, controls, no_contact)
    assert p_on - p_off == pytest.approx(contact, rel=1e-9)
    assert G.potential_value(states, controls, game) == pytest.approx(p_on, rel=1e-12)
    for i in range(3):
        assert G.player_cost_value(i, states, controls, game) == pytest.approx(G.player_cost(i, states, controls, game))
    # the stage costs: every player's row holds its pairs' contact cost
    k = 3
    stage = G.stage_costs(states[:, k], controls[:, k - 1], k, game) - G.stage_costs(
        states[:, k], controls[:, k - 1], k, no_contact
    )
    rows = np.zeros(3)
    for (i, j), p in zip(zip(*np.triu_indices(3, 1), strict=True), pieces, strict=True):
        rows[[i, j]] += p[k, 0] ** 2
    np.testing.assert_allclose(stage, rows, rtol=1e-9, atol=1e-12)
    # the factor graph: the contact factors' Jacobians are the residual's, the graph error the potential
    problem = build_problem(game, None, states, controls, compress_pairs=False)  # the separate terms
    terms = [t for t in problem.terms if isinstance(t, ContactTerm)]
    assert len(terms) == 1
    moved = (states + rng.normal(size=states.shape) * [0.3, 0.3, 0.02], controls, None)
    values = problem.layout.to_values(*moved)
    for factor in terms[0].factors:
        for a, n in zip(analytic_jacobians(factor, values), numerical_jacobians(factor, values), strict=True):
            np.testing.assert_allclose(a, n, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(n).max()))
    offsets = []
    for _ in range(2):
        trial = (moved[0] + rng.normal(size=states.shape) * 0.2, moved[1], None)
        v = problem.layout.to_values(*trial)
        offsets.append(problem.cost(*problem.arrays(v)) - 2.0 * problem.graph.error(v))
    assert offsets[0] == pytest.approx(offsets[1], rel=1e-9, abs=1e-7)


@pytest.mark.parametrize("proximity", [True, False])
def test_the_lq_approximation_adds_the_contact_rows(proximity):
    game = contact_game(1, proximity)
    rng = np.random.default_rng(1)
    states, controls = _close_states(game, rng)
    without = replace(game, contact_length=0.0)
    extra = lq_approximation(game, states, controls).Q - lq_approximation(without, states, controls).Q
    grad = lq_approximation(game, states, controls).q - lq_approximation(without, states, controls).q
    expected_q, expected_grad = np.zeros_like(extra), np.zeros_like(grad)
    for i, j in zip(*np.triu_indices(3, 1), strict=True):
        hi, hj = G.contact_residual_jacobians(states[i], states[j], 12.0, 5.0, 0.3)
        jac = np.zeros((states.shape[1], 1, 9))
        jac[..., 3 * i : 3 * i + 3], jac[..., 3 * j : 3 * j + 3] = hi, hj
        r = G.contact_residual(states[i], states[j], 12.0, 5.0, 0.3)
        for p in (i, j):
            expected_q[p] += np.einsum("kdc,kde->kce", jac, jac)
            expected_grad[p] += np.einsum("kdc,kd->kc", jac, r)
    assert np.abs(expected_q).max() > 1.0
    np.testing.assert_allclose(extra, expected_q, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(grad, expected_grad, rtol=1e-9, atol=1e-9)


def test_close_range_terms_stack_the_hinge_and_the_barrier():
    rng = np.random.default_rng(2)
    xi, xj = _pairs(rng, 50, 6.0)
    both = G.close_range_residual(xi, xj, (10.0, 4.0, 0.05, A, B, SIGMA))
    np.testing.assert_array_equal(both[:, :1], G.proximity_residual(xi, xj, 10.0, 4.0, 0.05))
    np.testing.assert_array_equal(both[:, 1:], G.contact_residual(xi, xj, A, B, SIGMA))
    np.testing.assert_array_equal(
        G.close_range_residual(xi, xj, (0.0, 0.0, 1.0, A, B, SIGMA)), G.contact_residual(xi, xj, A, B, SIGMA)
    )
    hi, hj = G.close_range_residual_jacobians(xi, xj, (10.0, 4.0, 0.05, A, B, SIGMA))
    assert hi.shape == (50, 2, 3) and np.array_equal(hj, -hi)


def test_an_episode_log_keeps_the_contact_terms(tmp_path):
    config = validate_config(
        {
            "horizon": 3,
            "start_lanes": [1, 0],
            "start_offsets": [10.0, 0.0],
            "lane_changes": [],
            "landmarks_count": 3,
            "contact": [7.0, 3.0],
            "sigma_contact": 0.02,
        }
    )
    sc = make_scenario(config, seed=0)
    g = sc.true_game
    assert g.contact and (g.contact_length, g.contact_width, g.sigma_contact) == (7.0, 3.0, 0.02)
    controls = np.zeros((2, 3))
    log = EpisodeLog.from_episode(
        config=config,
        seed=0,
        states=rollout(g.initial_states, controls, g.speed, g.dt),
        controls=controls,
        landmarks=sc.landmarks,
        landmark_kinds=sc.landmark_kinds,
        landmark_returns=empty_landmark_returns(),
        relative_returns=empty_relative_returns(),
        true_game=g,
        nominal_game=sc.nominal_game,
        finish_steps=np.array([3, 3]),
    )
    loaded = EpisodeLog.load(log.save(tmp_path / "ep.npz"))
    for game in (loaded.true_game, loaded.nominal_game):
        assert (game.contact_length, game.contact_width, game.sigma_contact) == (7.0, 3.0, 0.02)
