"""The LQ approximation of the game and its feedback Nash gains (coupled Riccati recursion)."""

from __future__ import annotations

import numpy as np
import pytest

from gtpslam_env import dynamics
from gtpslam_env import game as game_terms
from gtpslam_env.solver import (
    LQGame,
    SingularRiccatiError,
    feedback_nash_gains,
    lq_approximation,
)
from gtpslam_env.solver import lq as lq_module


def lqr_gains(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Single-agent finite-horizon LQR, written independently: K_k = (R + BᵀZB)⁻¹BᵀZA, Z ← Q + AᵀZ(A − BK)."""
    k_max = A.shape[0]
    Z = Q[k_max]
    gains = np.empty((k_max, B.shape[2], A.shape[1]))
    for k in range(k_max - 1, -1, -1):
        a, b = A[k], B[k]
        gain = np.linalg.solve(R[k] + b.T @ Z @ b, b.T @ Z @ a)
        Z = Q[k] + a.T @ Z @ (a - b @ gain)
        Z = 0.5 * (Z + Z.T)
        gains[k] = gain
    return gains


def affine_lqr(A, B, c, Q, q, R, r):
    """Single-agent LQR with affine dynamics x' = Ax + Bu + c and linear cost terms, written independently:
    u = −Kx − k, V = ½xᵀZx + ζᵀx."""
    k_max = A.shape[0]
    Z, zeta = Q[k_max], q[k_max]
    K_all = np.empty((k_max, B.shape[2], A.shape[1]))
    k_all = np.empty((k_max, B.shape[2]))
    for t in range(k_max - 1, -1, -1):
        a, b = A[t], B[t]
        H = R[t] + b.T @ Z @ b
        K = np.linalg.solve(H, b.T @ Z @ a)
        kk = np.linalg.solve(H, b.T @ (zeta + Z @ c[t]) + r[t])
        zeta = q[t] + K.T @ R[t] @ kk - K.T @ r[t] + (a - b @ K).T @ (Z @ (c[t] - b @ kk) + zeta)
        Z = Q[t] + a.T @ Z @ (a - b @ K)
        Z = 0.5 * (Z + Z.T)
        K_all[t], k_all[t] = K, kk
    return K_all, k_all


def assert_each_gain_is_a_best_response(lq: LQGame, P: np.ndarray, atol: float) -> None:
    """With the others' feedback fixed, each player's gain is the LQR gain of its closed-loop problem."""
    n_players = lq.n_players
    for i in range(n_players):
        others = [j for j in range(n_players) if j != i]
        A_cl = lq.A - np.einsum("knj,kjm->knm", lq.B[:, :, others], P[:, others])
        own = lqr_gains(A_cl, lq.B[:, :, [i]], lq.Q[i], lq.R[i][:, None, None])
        np.testing.assert_allclose(own[:, 0], P[:, i], atol=atol, rtol=0)


def random_lq_game(n_players: int = 2, n: int = 3, k_max: int = 20, seed: int = 0) -> LQGame:
    rng = np.random.default_rng(seed)
    A = np.eye(n) + 0.1 * rng.normal(size=(k_max, n, n))
    B = rng.normal(size=(k_max, n, n_players))
    L = rng.normal(size=(n_players, k_max + 1, n, n))
    Q = L @ np.swapaxes(L, -1, -2) / n
    R = rng.uniform(0.5, 2.0, size=(n_players, k_max))
    q = rng.normal(size=(n_players, k_max + 1, n))
    r = rng.normal(size=(n_players, k_max))
    zeros = (np.zeros((n_players, k_max + 1, 3)), np.zeros((n_players, k_max)))
    return LQGame(A=A, B=B, Q=Q, R=R, states=zeros[0], controls=zeros[1], q=q, r=r)


def test_gains_of_a_random_game_are_mutual_best_responses():
    """The notes' check (2 players, 3 states, 20 steps): measured agreement 6e-16; asserted 1e-12."""
    for seed in range(3):
        lq = random_lq_game(seed=seed)
        gains = feedback_nash_gains(lq)
        assert gains.P.shape == (20, 2, 3) and gains.regularised == ()
        assert_each_gain_is_a_best_response(lq, gains.P, atol=1e-12)


@pytest.mark.slow
def test_affine_terms_are_mutual_best_responses():
    """Affine terms (one iLQGames step): with the others' affine policies fixed, each player's (P, α) is the
    affine-LQR optimum of its problem. Measured agreement 1e-15; asserted 1e-11."""
    for seed in range(3):
        lq = random_lq_game(n_players=3, n=4, k_max=15, seed=seed)
        gains = feedback_nash_gains(lq, affine=True)
        assert np.abs(gains.alpha).max() > 0.1  # the gradients move the controls
        np.testing.assert_allclose(feedback_nash_gains(lq).P, gains.P, atol=1e-13)  # same gains as homogeneous
        for i in range(3):
            others = [j for j in range(3) if j != i]
            A_cl = lq.A - np.einsum("knj,kjm->knm", lq.B[:, :, others], gains.P[:, others])
            c = -np.einsum("knj,kj->kn", lq.B[:, :, others], gains.alpha[:, others])
            K, k = affine_lqr(A_cl, lq.B[:, :, [i]], c, lq.Q[i], lq.q[i], lq.R[i][:, None, None], lq.r[i][:, None])
            np.testing.assert_allclose(K[:, 0], gains.P[:, i], atol=1e-11, rtol=0)
            np.testing.assert_allclose(k[:, 0], gains.alpha[:, i], atol=1e-11, rtol=0)


@pytest.fixture(scope="module")
def highway_lq(scenario, ibr_solution):
    return lq_approximation(scenario.true_game, ibr_solution.states, ibr_solution.controls)


@pytest.mark.slow
def test_gains_of_the_highway_game_are_mutual_best_responses(highway_lq):
    """The default scenario's LQ game (4 players, 12 states, 166 steps); gains are O(1), measured agreement
    9e-16; asserted 1e-12."""
    gains = feedback_nash_gains(highway_lq)
    assert gains.P.shape == (166, 4, 12) and gains.regularised == () and np.all(np.isfinite(gains.P))
    assert_each_gain_is_a_best_response(highway_lq, gains.P, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(gains.Z) > -1e-9)  # each value Hessian is PSD


def test_lq_dynamics_and_hessians_match_the_game(scenario, ibr_solution, highway_lq):
    """A, B predict the Dubins step; Q^i, q^i are JᵀJ, Jᵀr of player i's stage residuals (numerical J); R^i = 1/σ_u²."""
    game, lq = scenario.true_game, highway_lq
    x, u = ibr_solution.states, ibr_solution.controls
    rng = np.random.default_rng(0)
    k, eps = 60, 1e-6
    dx = rng.normal(size=(4, 3)) * eps
    du = rng.normal(size=4) * eps
    base = dynamics.step(x[:, k], u[:, k], game.speed, game.dt).reshape(-1)
    predicted = base + lq.A[k] @ dx.reshape(-1) + lq.B[k] @ du
    stepped = dynamics.step(x[:, k] + dx, u[:, k] + du, game.speed, game.dt)
    np.testing.assert_allclose(stepped.reshape(-1), predicted, atol=1e-11)

    def stage_residuals(i: int, states_k: np.ndarray) -> np.ndarray:
        parts = [
            game_terms.lane_residual(states_k[i], game.lane_targets[i, k], game.sigma_lane[i]),
            game_terms.heading_residual(states_k[i], game.sigma_heading[i]),
        ]
        parts += [
            game_terms.interaction_residual(states_k[i], states_k[j], game.sigma_interaction)
            for j in range(4)
            if j != i
        ]
        return np.concatenate(parts)

    h = 1e-6
    for i in range(4):
        J = np.empty((5, 12))
        for c in range(12):
            e = np.zeros(12)
            e[c] = h
            J[:, c] = (
                stage_residuals(i, x[:, k] + e.reshape(4, 3)) - stage_residuals(i, x[:, k] - e.reshape(4, 3))
            ) / (2 * h)
        np.testing.assert_allclose(lq.Q[i, k], J.T @ J, atol=1e-6 * np.abs(J.T @ J).max())
        g = J.T @ stage_residuals(i, x[:, k])
        np.testing.assert_allclose(lq.q[i, k], g, atol=1e-6 * np.abs(g).max())
        assert np.linalg.eigvalsh(lq.Q[i, k]).min() > -1e-12
    np.testing.assert_allclose(lq.R, np.broadcast_to((1.0 / game.sigma_control**2)[:, None], lq.R.shape), rtol=1e-9)
    np.testing.assert_allclose(lq.r, u / game.sigma_control[:, None] ** 2, rtol=1e-9, atol=1e-12)


def test_an_ill_conditioned_step_is_regularised_and_reported():
    lq = random_lq_game(seed=1)
    B = lq.B.copy()
    B[7, :, 1] = B[7, :, 0]  # at step 7 both players' controls act identically ...
    R = lq.R.copy()
    R[:, 7] = 0.0  # ... and are free: the coupled system is singular there
    gains = feedback_nash_gains(LQGame(lq.A, B, lq.Q, R, lq.states, lq.controls))
    assert 7 in gains.regularised and all(mu > 0 for mu in gains.mu)
    assert np.all(np.isfinite(gains.P))


def test_a_singular_step_names_the_step():
    lq = random_lq_game(seed=2)
    Q = np.zeros_like(lq.Q)
    R = lq.R.copy()
    R[:, 12] = 0.0  # no cost at all on the future and none on the controls at step 12: S = 0
    Q[:, 13:] = 0.0
    with pytest.raises(SingularRiccatiError, match="step 12: .*singular"):
        feedback_nash_gains(LQGame(lq.A, lq.B, Q, R, lq.states, lq.controls))


def test_bad_nominal_is_rejected(scenario, ibr_solution):
    with pytest.raises(ValueError, match="expected"):
        lq_approximation(scenario.true_game, ibr_solution.states[:, :-1], ibr_solution.controls)
    bad = ibr_solution.states.copy()
    bad[1, 5, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        lq_approximation(scenario.true_game, bad, ibr_solution.controls)


def test_batched_gains_are_each_games_gains(highway_lq):
    """``feedback_nash_gains_batch`` over stacked LQ games equals ``feedback_nash_gains`` of each, exactly."""
    lq = highway_lq
    from gtpslam_env.solver.lq import feedback_nash_gains_batch

    games = [lq, LQGame(**{**vars(lq), "Q": lq.Q * 2.0, "q": lq.q * 0.5}), LQGame(**{**vars(lq), "R": lq.R * 3.0})]
    stacked = LQGame(**{f: np.stack([getattr(g, f) for g in games]) for f in vars(lq) if getattr(lq, f) is not None})
    for affine in (False, True):
        batch = feedback_nash_gains_batch(stacked, affine=affine)
        for m, game in enumerate(games):
            single = feedback_nash_gains(game, affine=affine)
            np.testing.assert_array_equal(batch.P[m], single.P)
            np.testing.assert_array_equal(batch.Z[m], single.Z)
            np.testing.assert_array_equal(batch.alpha[m], single.alpha)
            assert batch.regularised[m] == single.regularised


def test_first_stage_only_gains_are_the_same_numbers(highway_lq):
    """``every_stage=False`` (the re-linearised drivers' path) keeps only the first stage of ``P``, ``Z`` and
    ``zeta`` and the whole ``alpha``, each exactly what the full recursion stores."""
    from gtpslam_env.solver.lq import feedback_nash_gains_batch

    lq = highway_lq
    stacked = LQGame(**{f: np.stack([getattr(lq, f), getattr(lq, f)]) for f in vars(lq) if getattr(lq, f) is not None})
    stacked = LQGame(**{**vars(stacked), "Q": stacked.Q * np.array([1.0, 2.0])[:, None, None, None, None]})
    for affine in (False, True):
        for exact in (True, False):
            full = feedback_nash_gains_batch(stacked, affine=affine, exact_condition=exact)
            first = feedback_nash_gains_batch(stacked, affine=affine, exact_condition=exact, every_stage=False)
            k_max = stacked.R.shape[-1]
            assert first.P.shape == (2, 1, *full.P.shape[2:])
            assert first.Z.shape[2] == 1 and first.zeta.shape[2] == 1
            assert full.P.shape[1] == k_max and full.Z.shape[2] == k_max + 1
            np.testing.assert_array_equal(first.P[:, 0], full.P[:, 0])
            np.testing.assert_array_equal(first.Z[:, :, 0], full.Z[:, :, 0])
            np.testing.assert_array_equal(first.zeta[:, :, 0], full.zeta[:, :, 0])
            np.testing.assert_array_equal(first.alpha, full.alpha)
            assert first.regularised == full.regularised


# --- the compiled Riccati recursion (gtpslam_env.jit; the NumPy path stays the reference) ---

needs_kernel = pytest.mark.skipif(lq_module._riccati_kernel is None, reason="numba not installed or GTPSLAM_JIT=0")


def numpy_gains(monkeypatch, lq: LQGame, **options):
    """:func:`feedback_nash_gains_batch` on its NumPy path (the kernel switched off for this call)."""
    with monkeypatch.context() as patch:
        patch.setattr(lq_module, "_riccati_kernel", None)
        return lq_module.feedback_nash_gains_batch(lq, **options)


def assert_same_gains(a, b, rtol: float = 1e-12) -> None:
    """Every field of two :class:`FeedbackGains` equal to ``rtol`` of each array's largest entry."""
    for field in ("P", "Z", "alpha", "zeta", "max_condition"):
        x, y = getattr(a, field), getattr(b, field)
        assert x.shape == y.shape, field
        scale = np.abs(y[np.isfinite(y)]).max(initial=1e-300)  # max_condition is inf at a singular step
        np.testing.assert_allclose(x, y, rtol=0, atol=rtol * scale, err_msg=field)
    assert a.regularised == b.regularised and a.mu == b.mu


def stacked(*games: LQGame) -> LQGame:
    fields = [f for f in vars(games[0]) if getattr(games[0], f) is not None]  # control_players: None
    return LQGame(**{f: np.stack([getattr(g, f) for g in games]) for f in fields})


@needs_kernel
def test_compiled_recursion_is_the_numpy_recursion(monkeypatch, highway_lq):
    """The kernel (``exact_condition=False``, the re-linearised drivers' path) gives the NumPy path's gains,
    value Hessians, affine terms and condition bounds to 1e-12 of each array's scale (measured 2e-15), on the
    default scenario's LQ game (three variants stacked) and random games, whole and first stage only."""
    lq = highway_lq
    highway = stacked(
        lq, LQGame(**{**vars(lq), "Q": lq.Q * 2.0, "q": lq.q * 0.5}), LQGame(**{**vars(lq), "R": lq.R * 3.0})
    )
    rand = stacked(*(random_lq_game(n_players=3, n=4, k_max=15, seed=s) for s in range(3)))
    for games in (highway, rand):
        for affine in (False, True):
            for every_stage in (True, False):
                options = {"affine": affine, "exact_condition": False, "every_stage": every_stage}
                compiled = lq_module.feedback_nash_gains_batch(games, **options)
                assert_same_gains(compiled, numpy_gains(monkeypatch, games, **options))
    terminal = (highway.Q[:, :, 5] * 1.5, highway.q[:, :, 5])  # a terminal value function, as the windows use
    options = {"affine": True, "exact_condition": False, "terminal": terminal}
    compiled = lq_module.feedback_nash_gains_batch(highway, **options)
    assert_same_gains(compiled, numpy_gains(monkeypatch, highway, **options))


def test_riccati_loops_are_the_numpy_recursion(monkeypatch):
    """The kernel's source run as plain Python (what numba compiles; also where numba is missing) on a small
    random game equals the NumPy path to 1e-12."""
    games = stacked(*(random_lq_game(n_players=2, n=3, k_max=4, seed=s) for s in range(2)))
    monkeypatch.setattr(lq_module, "_riccati_kernel", lq_module._riccati_loops)
    plain_helpers(monkeypatch)
    plain = lq_module.feedback_nash_gains_batch(games, affine=True, exact_condition=False)
    assert_same_gains(plain, numpy_gains(monkeypatch, games, affine=True, exact_condition=False))


@needs_kernel
def test_compiled_recursion_leaves_ill_conditioned_and_singular_steps_to_numpy(monkeypatch):
    """A game whose coupled system needs regularising (or is singular) sends the whole batch to the NumPy
    path: the same regularised steps and μ's, and the same error naming the step and the world."""
    well = random_lq_game(seed=0)
    lq = random_lq_game(seed=1)
    B = lq.B.copy()
    B[7, :, 1] = B[7, :, 0]
    R = lq.R.copy()
    R[:, 7] = 0.0
    ill = LQGame(lq.A, B, lq.Q, R, lq.states, lq.controls, lq.q, lq.r)
    games = stacked(well, ill)
    options = {"affine": True, "exact_condition": False}
    compiled = lq_module.feedback_nash_gains_batch(games, **options)
    assert 7 in compiled.regularised[1] and compiled.regularised[0] == ()
    assert_same_gains(compiled, numpy_gains(monkeypatch, games, **options), rtol=0.0)
    singular = random_lq_game(seed=2)
    Q = np.zeros_like(singular.Q)
    R = singular.R.copy()
    R[:, 12] = 0.0
    Q[:, 13:] = 0.0
    games = stacked(
        well, LQGame(singular.A, singular.B, Q, R, singular.states, singular.controls, singular.q, singular.r)
    )
    with pytest.raises(SingularRiccatiError, match="step 12: .*singular") as caught:
        lq_module.feedback_nash_gains_batch(games, **options)
    assert caught.value.world == 1


def plain_helpers(patch) -> None:
    """The compiled kernels' helpers as plain Python (what numba compiles; also where numba is missing)."""
    for name, plain in (
        ("_lq_stage_one", lq_module._lq_stage_loops),
        ("_riccati_step_one", lq_module._riccati_step_loops),
        ("_store_stage_one", lq_module._store_stage),
        ("_riccati_scratch_one", lq_module._riccati_scratch),
        ("_wrap_one", lq_module._wrap),
    ):
        patch.setattr(lq_module, name, plain)


def all_kernels_off(patch) -> None:
    for name in ("_riccati_kernel", "_lq_terms_kernel", "_window_gains_kernel"):
        patch.setattr(lq_module, name, None)


def lq_terms(monkeypatch, game, states, controls, kernel, plain=False):
    """:func:`lq_approximation` of ``game`` with the LQ terms' kernel ``kernel`` (``None``: the NumPy path)."""
    with monkeypatch.context() as patch:
        patch.setattr(lq_module, "_lq_terms_kernel", kernel)
        if plain:
            plain_helpers(patch)
        return lq_approximation(game, states, controls)


def traffic_game(which: str):
    """A game with every term of ``which`` on, and a trajectory off its plan where they all act: the default
    game off its equilibrium; a curved road's with the proximity hinge and the road term; the same with the
    contact barrier too, its cars close enough that it is active; the curved road's with the road barrier, the
    cars' edge distances ``e`` on both sides of its reach ``w``."""
    from dataclasses import replace

    from gtpslam_env.config import validate_config
    from gtpslam_env.scenario import make_scenario
    from gtpslam_env.solver import solve_ibr
    from tests.helpers import curved_game

    rng = np.random.default_rng(3)
    if which == "default":
        game = make_scenario(validate_config(), seed=0).true_game
        solution = solve_ibr(game)
        states, controls = solution.states.copy(), solution.controls
        states[..., :2] += rng.normal(0.0, 2.0, states[..., :2].shape)  # closer than planned, in places
        return game, states, controls
    game = curved_game(seed=1)
    if which == "contact":
        game = replace(game, contact_length=9.0, contact_width=4.0, sigma_contact=0.3)
    if which == "barrier":  # e = d − 1 + 2 = d + 1 of the lateral offsets d ~ N(0, 0.3): 0.1 to 1.9 m, about w and δ
        game = replace(
            game, road_barrier_width=1.5, road_barrier_inset=2.0, sigma_road_barrier=0.05, road_barrier_relax=0.44
        )
    states = game.road_frames + rng.normal(0.0, 0.3, game.road_frames.shape)
    if which == "contact":  # the second car within the first's contact ellipse at every step
        states[1, :, :2] = states[0, :, :2] + rng.normal(0.0, 1.5, states[0, :, :2].shape)
    controls = rng.normal(0.0, 0.1, game.control_ref.shape)
    return game, states, controls


@pytest.mark.parametrize("which", ["default", "curved", "contact", "barrier"])
def test_compiled_lq_terms_are_the_numpy_lq_terms(monkeypatch, which):
    """The compiled LQ approximation (its loops compiled, and as plain Python) equals the NumPy path built from
    :mod:`gtpslam_env.game`'s residuals and Jacobians to 1e-12 of each array's largest entry (measured 4e-13; the
    NumPy path's central differences of the affine terms account for it): the dynamics Jacobians, the lane,
    heading, effort and road terms (the road barrier too), the interaction, the proximity hinge and the contact
    barrier, on the straight road and in curved road frames."""
    game, states, controls = traffic_game(which)
    reference = lq_terms(monkeypatch, game, states, controls, None)
    if which == "contact":  # every close-range term acts somewhere
        angle = game_terms.pair_angle(game.road_frames[0], game.road_frames[1])
        close = game_terms.close_range_residual(states[0], states[1], game_terms.stage_proximity(game), angle)
        assert close.shape[-1] == 2 and (close[:, 0] > 0).any() and (close[:, 1] > 0).any()
    if which != "default":
        low = game_terms.lateral_offset(states, game.road_frames) < game.road_low
        assert low.any()  # the road hinge acts
    if which == "barrier":  # the barrier acts at some steps and is zero at others
        y = game_terms.lateral_offset(states, game.road_frames)
        barrier = game_terms.road_barrier_residual(y, game.road_low, game.road_high, game.road_barrier_terms)
        e = y - game.road_low + 2.0
        assert (barrier > 0).any() and (barrier == 0).any() and (e < 0.44).any()  # zero, 1/e and the tangent
    variants = [(lq_module._lq_terms_loops, True)]
    if lq_module._lq_terms_kernel is not None:
        variants.append((lq_module._lq_terms_kernel, False))
    for kernel, plain in variants:
        got = lq_terms(monkeypatch, game, states, controls, kernel, plain)
        for field in ("A", "B", "Q", "R", "q", "r"):
            want = getattr(reference, field)
            assert getattr(got, field).shape == want.shape
            np.testing.assert_allclose(getattr(got, field), want, rtol=0, atol=1e-12 * np.abs(want).max())
    assert np.abs(reference.Q[0, :, :3, 3:]).max() > 0  # the pairwise terms couple the players


def window_arguments(game, states, controls):
    """:func:`lq_module.window_gains_batch`'s arguments for two windows of ``game`` (the trajectory and a
    perturbed copy) and a terminal value function."""
    x = np.stack([states, states + 0.1])
    u = np.stack([controls, controls * 0.5])
    m = x.shape[0]

    def rep(a):
        return None if a is None else np.broadcast_to(np.asarray(a, dtype=float), (m, *np.shape(a)))

    args = (
        x,
        u,
        rep(game.lane_targets),
        rep(game.sigma_lane),
        rep(game.sigma_heading),
        rep(game.sigma_control),
        game.speed,
        game.dt,
        game.sigma_interaction if game.interactions else None,
    )
    options = {
        "road": game_terms.road_tuple(game, rep(game.road_low), rep(game.road_high)) if game.road else None,
        "proximity": game_terms.stage_proximity(game),
        "frames": rep(game.road_frames),
        "control_ref": rep(game.control_ref),
    }
    lq = lq_module.lq_approximation_batch(*args, **options)
    terminal = (lq.Q[:, :, -1] * 1.5, lq.q[:, :, -1])
    return args, options, terminal


@pytest.mark.parametrize("which", ["default", "contact", "barrier"])
def test_fused_window_is_the_lq_approximation_and_its_riccati_step(monkeypatch, which):
    """:func:`window_gains_batch` (the windows' approximation and affine Riccati step in one compiled pass, and
    as plain Python) gives the gains, affine terms, value Hessians and condition bounds of the composition on
    the NumPy path to 1e-12 of each array's scale (measured 1e-12 on the env's windows), whole and first stage
    only."""
    game, states, controls = traffic_game(which)
    args, options, terminal = window_arguments(game, states, controls)
    for every_stage in (True, False):
        with monkeypatch.context() as patch:
            all_kernels_off(patch)
            lq = lq_module.lq_approximation_batch(*args, **options)
            want = lq_module.feedback_nash_gains_batch(
                lq, affine=True, terminal=terminal, exact_condition=False, every_stage=every_stage
            )
            reference = lq_module.window_gains_batch(*args, terminal=terminal, every_stage=every_stage, **options)
        assert_same_gains(reference, want, rtol=0.0)  # without kernels: the composition itself
        variants = [(lq_module._window_gains_loops, True)]
        if lq_module._window_gains_kernel is not None:
            variants.append((lq_module._window_gains_kernel, False))
        for kernel, plain in variants:
            with monkeypatch.context() as patch:
                patch.setattr(lq_module, "_window_gains_kernel", kernel)
                if plain:
                    plain_helpers(patch)
                got = lq_module.window_gains_batch(*args, terminal=terminal, every_stage=every_stage, **options)
            assert_same_gains(got, want)
            assert np.abs(got.alpha).max() > 0.0


def test_fused_window_leaves_steps_to_regularise_to_numpy(monkeypatch):
    """A window whose coupled system needs the exact condition number (``max_condition`` just below the worst
    step's) runs the composition, whole: the same numbers, regularised steps and μ's as without the fused kernel."""
    game, states, controls = traffic_game("default")
    args, options, terminal = window_arguments(game, states, controls)
    lq = lq_module.lq_approximation_batch(*args, **options)
    exact = lq_module.feedback_nash_gains_batch(lq, affine=True, terminal=terminal).max_condition
    limit = float(exact.max()) * (1.0 - 1e-10)
    got = lq_module.window_gains_batch(*args, terminal=terminal, max_condition=limit, **options)
    with monkeypatch.context() as patch:
        patch.setattr(lq_module, "_window_gains_kernel", None)  # the composition (the LQ kernel still on)
        want = lq_module.window_gains_batch(*args, terminal=terminal, max_condition=limit, **options)
    assert any(got.regularised) and got.regularised == want.regularised
    assert_same_gains(got, want, rtol=0.0)


def test_fused_window_rejects_a_terminal_of_another_shape():
    game, states, controls = traffic_game("curved")
    args, options, (z, zeta) = window_arguments(game, states, controls)
    with pytest.raises(ValueError, match=r"terminal value function \(2, 3, 8, 8\).*expected \(2, 3, 9, 9\)"):
        lq_module.window_gains_batch(*args, terminal=(z[..., 1:, 1:], zeta), **options)


@needs_kernel
def test_compile_kernels_warms_the_drivers_signatures():
    """``compile_kernels`` compiles (or loads) each kernel for the one argument signature the re-linearised
    drivers use, so that their first window does not pay it."""
    lq_module.compile_kernels()
    kernels = (lq_module._riccati_kernel, lq_module._lq_terms_kernel, lq_module._window_gains_kernel)
    for kernel in kernels:
        assert kernel.signatures
    before = [len(k.signatures) for k in kernels]
    assert lq_module.compile_kernels() < 1.0  # compiled already: a quick call
    assert [len(k.signatures) for k in kernels] == before
