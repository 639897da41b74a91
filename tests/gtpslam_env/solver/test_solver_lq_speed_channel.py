"""The LQ approximation of the speed channel and the coupled Riccati recursion with several controls per player."""

from __future__ import annotations

import numpy as np
import pytest

from gtpslam_env import dynamics
from gtpslam_env.solver import LQGame, feedback_nash_gains, lq_approximation
from gtpslam_env.solver import lq as lq_module
from gtpslam_env.solver.lq import speed_channel_nominal
from tests.gtpslam_env.solver.test_solver_lq import affine_lqr, lqr_gains, random_lq_game
from tests.helpers import speed_controls, speed_game


def random_multi_control_game(n_players: int = 2, n: int = 5, k_max: int = 15, seed: int = 0) -> LQGame:
    """A random LQ game whose players own two control columns each (as the speed channel's)."""
    base = random_lq_game(n_players=2 * n_players, n=n, k_max=k_max, seed=seed)
    rng = np.random.default_rng(seed + 100)
    L = rng.normal(size=(n_players, k_max + 1, n, n))
    Q = L @ np.swapaxes(L, -1, -2) / n
    q = rng.normal(size=(n_players, k_max + 1, n))
    owners = np.repeat(np.arange(n_players), 2)
    return LQGame(A=base.A, B=base.B, Q=Q, R=base.R, states=base.states, controls=base.controls, q=q, r=base.r,
                  control_players=owners)  # fmt: skip


def assert_best_responses(lq: LQGame, P: np.ndarray, alpha: np.ndarray | None, atol: float) -> None:
    """With the others' (affine) feedback fixed, each player's two-column (P, α) is the LQR optimum of its
    closed-loop problem (the notes' check, with a player's controls stacked)."""
    owners = np.asarray(lq.control_players)
    for i in range(lq.n_players):
        mine, others = np.flatnonzero(owners == i), np.flatnonzero(owners != i)
        A_cl = lq.A - np.einsum("knj,kjm->knm", lq.B[:, :, others], P[:, others])
        R = np.stack([np.diag(lq.R[mine, k]) for k in range(lq.horizon)])
        if alpha is None:
            own = lqr_gains(A_cl, lq.B[:, :, mine], lq.Q[i], R)
            np.testing.assert_allclose(own, P[:, mine], atol=atol, rtol=0)
            continue
        c = -np.einsum("knj,kj->kn", lq.B[:, :, others], alpha[:, others])
        K, k = affine_lqr(A_cl, lq.B[:, :, mine], c, lq.Q[i], lq.q[i], R, lq.r[mine].T)
        np.testing.assert_allclose(K, P[:, mine], atol=atol, rtol=0)
        np.testing.assert_allclose(k, alpha[:, mine], atol=atol, rtol=0)


@pytest.mark.parametrize("seed", range(3))
def test_gains_with_two_controls_per_player_are_mutual_best_responses(seed):
    lq = random_multi_control_game(seed=seed)
    gains = feedback_nash_gains(lq)
    assert gains.P.shape == (15, 4, 5) and gains.regularised == ()
    assert_best_responses(lq, gains.P, None, atol=1e-11)
    affine = feedback_nash_gains(lq, affine=True)
    assert np.abs(affine.alpha).max() > 0.1
    np.testing.assert_allclose(affine.P, gains.P, atol=1e-12)
    assert_best_responses(lq, affine.P, affine.alpha, atol=1e-10)


def test_one_control_per_player_through_the_multi_control_path_is_the_recursion():
    """With ``control_players = 0..N−1`` the several-controls recursion is the one-control one."""
    lq = random_lq_game(n_players=3, n=4, k_max=12, seed=5)
    plain = feedback_nash_gains(lq, affine=True)
    multi = feedback_nash_gains(LQGame(**{**vars(lq), "control_players": np.arange(3)}), affine=True)
    for name in ("P", "Z", "alpha", "zeta"):
        np.testing.assert_allclose(getattr(multi, name), getattr(plain, name), rtol=1e-11, atol=1e-11)


def rollout(game, seed: int = 0):
    """A speed-channel trajectory of ``game`` (poses, (ω, v) controls) with a touch of interaction."""
    rng = np.random.default_rng(seed)
    controls = speed_controls(game, rng)
    controls[..., 0] *= 0.1
    states = dynamics.rollout_controls(game.initial_states, controls, game.speed, game.dt, "acceleration")
    return states, controls


def test_speed_channel_lq_dynamics_and_terms():
    """``A``, ``B`` are the Jacobians of :func:`dynamics.step_with_speed` (central differences); the pose terms
    are the constant-speed approximation at each step's speed; the speed tracking is a state term of the next
    state's ``v`` and the acceleration a control term ``1/σ_a²`` of ``a_k``."""
    game = speed_game()
    states, controls = rollout(game)
    lq = lq_approximation(game, states, controls)
    x4, u2 = speed_channel_nominal(states, controls, game.initial_speed, game.dt)
    n_players, k_max = game.n_players, game.horizon
    n = 4 * n_players
    assert lq.A.shape == (k_max, n, n) and lq.B.shape == (k_max, n, 2 * n_players)
    assert lq.Q.shape == (n_players, k_max + 1, n, n) and lq.R.shape == (2 * n_players, k_max)
    np.testing.assert_array_equal(lq.control_players, [0, 0, 1, 1, 2, 2])
    # the nominal is a trajectory of step_with_speed
    for k in range(k_max):
        np.testing.assert_allclose(dynamics.step_with_speed(x4[:, k], u2[:, k, 0], u2[:, k, 1], game.dt), x4[:, k + 1],
                                   atol=1e-9)  # fmt: skip

    def f(z, w):
        return dynamics.step_with_speed(z.reshape(n_players, 4), w[0::2], w[1::2], game.dt).reshape(-1)

    h = 1e-6
    for k in (0, 3):
        z, w = x4[:, k].reshape(-1), u2[:, k].reshape(-1)
        num_a = np.stack([(f(z + h * e, w) - f(z - h * e, w)) / (2 * h) for e in np.eye(n)], axis=1)
        num_b = np.stack([(f(z, w + h * e) - f(z, w - h * e)) / (2 * h) for e in np.eye(2 * n_players)], axis=1)
        np.testing.assert_allclose(lq.A[k], num_a, atol=1e-7)
        np.testing.assert_allclose(lq.B[k], num_b, atol=1e-7)
    np.testing.assert_allclose(lq.R[0::2], 1.0 / game.sigma_control[:, None] ** 2 * np.ones(k_max), rtol=1e-8)
    np.testing.assert_allclose(lq.R[1::2], np.full((n_players, k_max), 1.0 / game.sigma_accel**2), rtol=1e-8)
    np.testing.assert_allclose(lq.r[1::2], u2[..., 1] / game.sigma_accel**2, rtol=1e-8, atol=1e-10)
    for i in range(n_players):
        v = 4 * i + 3
        assert lq.Q[i, 0, v, v] == 0.0  # v_{−1} is the known initial speed: not charged
        np.testing.assert_allclose(lq.Q[i, 1:, v, v], 1.0 / game.sigma_speed**2, rtol=1e-8)
        np.testing.assert_allclose(lq.q[i, 1:, v], (controls[i, :, 1] - game.speed[i]) / game.sigma_speed**2,
                                   rtol=1e-8, atol=1e-10)  # fmt: skip
    pose = lq_module.lq_approximation_batch(
        states[None], controls[None, ..., 0], game.lane_targets[None], game.sigma_lane[None],
        game.sigma_heading[None], game.sigma_control[None], controls[None, ..., 1], game.dt, game.sigma_interaction,
    )  # fmt: skip
    cols = (4 * np.arange(n_players)[:, None] + np.arange(3)).reshape(-1)
    np.testing.assert_allclose(lq.Q[..., cols[:, None], cols], pose.Q[0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(lq.A[:, cols[:, None], cols], pose.A[0], rtol=1e-12, atol=1e-12)


def test_speed_channel_gains_are_mutual_best_responses():
    game = speed_game()
    states, controls = rollout(game, seed=1)
    lq = lq_approximation(game, states, controls)
    gains = feedback_nash_gains(lq, affine=True)
    assert gains.P.shape == (game.horizon, 2 * game.n_players, 4 * game.n_players)
    assert_best_responses(lq, gains.P, gains.alpha, atol=1e-9)


def test_speed_channel_lq_rejects_constant_shaped_controls():
    game = speed_game()
    states, controls = rollout(game)
    with pytest.raises(ValueError, match=r"\(ω_k, v_k\)"):
        lq_approximation(game, states, controls[..., 0])
