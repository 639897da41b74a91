"""The compressed pair term (:class:`gtpslam_env.solver.factors.PairTerm`): the interaction,
proximity and contact terms of a joint problem in one factor a step with ``2S + 1`` rows. It must
linearise to the same Gaussian as the separate terms (the reference), primed and unprimed, carry
their cost as its error, give the LM the same minimiser, and be used only where it has fewer rows."""

from __future__ import annotations

from dataclasses import replace

import gtsam
import numpy as np
import pytest

from gtpslam_env import game as G
from gtpslam_env.solver import lm
from gtpslam_env.solver.factors import (
    ContactTerm,
    InteractionTerm,
    PairTerm,
    ProximityTerm,
    build_problem,
)
from tests.helpers import random_arrays, small_game


def crowded_game(seed: int, curved: bool = True) -> G.Game:
    """Five players (two with a known ``x_0``) with every pair term, on a curved road or a straight one."""
    game = small_game(n=5, free_initial=(False, True, True, False, True), seed=seed)
    terms = dict(
        proximity_length=14.0,
        proximity_width=6.0,
        sigma_proximity=0.2,
        contact_length=12.0,
        contact_width=5.0,
        sigma_contact=0.3,
    )
    if curved:
        rng = np.random.default_rng(200 + seed)
        n, k1 = game.lane_targets.shape
        frames = np.stack(
            [
                10.0 * np.arange(n)[:, None] + 6.0 * np.arange(k1)[None] + rng.normal(size=(n, k1)),
                rng.normal(size=(n, k1)),
                rng.uniform(-0.5, 0.5, (n, k1)),
            ],
            axis=-1,
        )
        terms |= dict(road_frames=frames, control_ref=rng.uniform(-0.1, 0.1, (n, k1 - 1)))
    return replace(game, **terms)


def close_arrays(game: G.Game, rng: np.random.Generator):
    """States packed closely enough that some pairs are inside each hinge's reach and some are not."""
    states, controls, _ = random_arrays(game, rng)
    states[..., 0] = 3.0 * np.arange(game.n_players)[:, None] + rng.uniform(0.0, 12.0, states.shape[:2])
    states[..., 1] = rng.uniform(0.0, 6.0, states.shape[:2])
    return states, controls


def _pair_terms(problem) -> list[type]:
    return [type(t) for t in problem.terms if isinstance(t, InteractionTerm)]


def _gaussian(linear: gtsam.GaussianFactorGraph) -> tuple[np.ndarray, np.ndarray]:
    info, eta = linear.hessian()  # JᵀJ and −Jᵀr over the sorted keys
    return info, eta


@pytest.mark.parametrize(("seed", "curved"), [(0, True), (1, False), (2, True)])
def test_the_compressed_pair_term_linearises_to_the_separate_terms_gaussian(seed, curved):
    game = crowded_game(seed, curved)
    rng = np.random.default_rng(seed)
    states, controls = close_arrays(game, rng)
    separate = build_problem(game, None, states, controls, compress_pairs=False)
    compressed = build_problem(game, None, states, controls)
    assert _pair_terms(separate) == [InteractionTerm, ProximityTerm, ContactTerm]
    assert _pair_terms(compressed) == [PairTerm]
    pair = next(t for t in compressed.terms if isinstance(t, PairTerm))
    a, b = (states.transpose(1, 0, 2)[:, pair.a], states.transpose(1, 0, 2)[:, pair.b])
    assert np.count_nonzero(G.proximity_residual(a, b, 14.0, 6.0, 0.2)) > 0  # some hinges active ...
    assert np.count_nonzero(G.contact_residual(a, b, 12.0, 5.0, 0.3) == 0.0) > 0  # ... and some exactly zero
    for _ in range(2):
        moved = (states + rng.normal(size=states.shape) * [0.5, 0.5, 0.05], controls, None)
        v_sep, v_cmp = separate.layout.to_values(*moved), compressed.layout.to_values(*moved)
        primed = [lm.linearize(p, v, p.arrays(v)) for p, v in ((separate, v_sep), (compressed, v_cmp))]
        unprimed = compressed.graph.linearize(v_cmp)  # each factor from its own Values (GTSAM's optimizers)
        (info0, eta0), (info1, eta1), (info2, eta2) = (_gaussian(g) for g in (*primed, unprimed))
        for info, eta in ((info1, eta1), (info2, eta2)):
            np.testing.assert_allclose(info, info0, rtol=0, atol=1e-12 * np.abs(info0).max())
            np.testing.assert_allclose(eta, eta0, rtol=0, atol=1e-12 * np.abs(eta0).max())
        # the linear error at any δ (so ‖r‖² too), and the nonlinear error: the terms' cost
        delta = gtsam.VectorValues()
        for key, dim in separate.layout.keys_with_dims():
            delta.insert(key, rng.normal(size=dim) * 0.1)
        e0 = primed[0].error(delta)
        assert primed[1].error(delta) == pytest.approx(e0, rel=1e-12)
        assert unprimed.error(delta) == pytest.approx(e0, rel=1e-12)
        assert compressed.graph.error(v_cmp) == pytest.approx(separate.graph.error(v_sep), rel=1e-12)


def test_the_compressed_graph_is_the_objective():
    game = crowded_game(3)
    rng = np.random.default_rng(3)
    states, controls = close_arrays(game, rng)
    problem = build_problem(game, None, states, controls)
    offsets = []
    for _ in range(2):
        trial = (states + rng.normal(size=states.shape) * 0.3, controls + rng.normal(size=controls.shape) * 0.1, None)
        v = problem.layout.to_values(*trial)
        offsets.append(problem.cost(*problem.arrays(v)) - 2.0 * problem.graph.error(v))
    assert offsets[0] == pytest.approx(offsets[1], rel=1e-9, abs=1e-7)


def test_the_lm_finds_the_same_minimiser_with_the_compressed_term():
    game = crowded_game(4)
    rng = np.random.default_rng(4)
    states, controls = close_arrays(game, rng)
    results = [
        lm.levenberg_marquardt(build_problem(game, None, states, controls, compress_pairs=c), lm.LMOptions())
        for c in (False, True)
    ]
    assert results[0].converged and results[1].converged
    assert results[1].cost == pytest.approx(results[0].cost, rel=1e-9)
    np.testing.assert_allclose(results[1].arrays[0], results[0].arrays[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(results[1].arrays[1], results[0].arrays[1], rtol=0, atol=1e-6)


def test_far_apart_pairs_leave_only_the_interaction_in_the_gram():
    game = crowded_game(5, curved=False)
    rng = np.random.default_rng(5)
    states, controls, _ = random_arrays(game, rng)
    states[..., 0] = 200.0 * np.arange(game.n_players)[:, None] + 6.0 * np.arange(game.horizon + 1)[None]
    separate = build_problem(game, None, states, controls, compress_pairs=False)
    compressed = build_problem(game, None, states, controls)
    v = compressed.initial_values()
    (info0, eta0), (info1, eta1) = (_gaussian(lm.linearize(p, v, p.arrays(v))) for p in (separate, compressed))
    np.testing.assert_allclose(info1, info0, rtol=0, atol=1e-12 * np.abs(info0).max())
    np.testing.assert_allclose(eta1, eta0, rtol=0, atol=1e-12 * np.abs(eta0).max())


def test_the_separate_terms_stay_where_compression_does_not_pay():
    rng = np.random.default_rng(6)
    # the paper's game (interaction only, 3 players): 3 rows a step against 2·3 + 1
    paper = small_game()
    states, controls, _ = random_arrays(paper, rng)
    assert _pair_terms(build_problem(paper, None, states, controls)) == [InteractionTerm]
    # a best response (one variable player): a chain either way
    game = crowded_game(6)
    states, controls = close_arrays(game, rng)
    assert _pair_terms(build_problem(game, 1, states, controls)) == [InteractionTerm, ProximityTerm, ContactTerm]
    assert _pair_terms(build_problem(game, None, states, controls, compress_pairs=False)) == [
        InteractionTerm,
        ProximityTerm,
        ContactTerm,
    ]


def test_auto_extension_takes_the_line_search_where_a_pair_term_is():
    rng = np.random.default_rng(7)
    game = crowded_game(7)
    states, controls = close_arrays(game, rng)
    compressed = build_problem(game, None, states, controls)
    assert lm.extend_rule_for(compressed) == "parabola"
    assert lm.extend_rule_for(build_problem(game, None, states, controls, compress_pairs=False)) == "double"
    assert lm.extend_rule_for(build_problem(game, 1, states, controls)) == "double"  # a best response
    paper = small_game()
    s, u, _ = random_arrays(paper, rng)
    assert lm.extend_rule_for(build_problem(paper, None, s, u)) == "double"
    # the line search and doubling stop at the same minimiser, to the LM's tolerance: both within
    # 1 mm of it (its flattest direction is where a relative cost tolerance of 1e-8 stops them)
    tight = lm.LMOptions(relative_tol=1e-15, absolute_tol=0.0, step_tol=1e-12, max_iterations=500)
    minimum = lm.levenberg_marquardt(compressed, tight)
    assert minimum.converged
    for rule in ("double", "auto"):
        result = lm.levenberg_marquardt(compressed, lm.LMOptions(extend_steps=True, extend_rule=rule))
        assert result.converged
        assert result.cost == pytest.approx(minimum.cost, rel=1e-8)
        np.testing.assert_allclose(result.arrays[0], minimum.arrays[0], rtol=0, atol=1e-3)
