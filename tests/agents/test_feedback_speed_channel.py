"""Feedback Nash drivers with the speed channel: the law on 4-states (x, y, θ, v) with controls (ω, a)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.feedback import FeedbackNash
from gtpslam_env import dynamics
from tests.helpers import speed_game


@pytest.fixture(scope="module")
def strategies():
    game = speed_game()
    return FeedbackNash(game, game.initial_states, max_yaw_rate=0.5, max_acceleration=8.0, speed_bounds=(0.0, 40.0))


def test_the_law_at_the_nominal_plays_the_nominal_equilibrium(strategies):
    """At the nominal 4-states the law plays the equilibrium's own yaw rates and the accelerations between its
    speeds, at every step; the re-linearised step there changes nothing."""
    fb = strategies
    sol, game = fb.solution, fb.game
    assert fb.solution.converged and fb.gains.P.shape == (game.horizon, 2 * game.n_players, 4 * game.n_players)
    v_prev = np.concatenate([game.initial_speed[:, None], sol.controls[:, :-1, 1]], axis=1)
    for k in range(game.horizon):
        x = np.concatenate([sol.states[:, k], v_prev[:, k, None]], axis=1)
        u = fb.controls(k, x)
        assert u.shape == (game.n_players, 2)
        np.testing.assert_allclose(u[:, 0], sol.controls[:, k, 0], atol=1e-12)
        np.testing.assert_allclose(
            dynamics.speed_after(v_prev[:, k], u[:, 1], game.dt), sol.controls[:, k, 1], atol=1e-9
        )
        active = np.ones((1, game.n_players), dtype=bool)
        forced = fb.law_controls(np.array([k]), x[None], active, relinearise=np.array([True]))[0]
        np.testing.assert_allclose(forced, u, atol=1e-8)
    assert fb.controls(game.horizon, x).shape == (game.n_players, 2)  # past the horizon: zeros
    assert not fb.controls(game.horizon, x).any()


def test_a_driver_faster_than_planned_slows_back(strategies):
    """A driver 2 m/s above its planned speed brakes towards it (and the others barely move)."""
    fb = strategies
    sol, game = fb.solution, fb.game
    x = np.concatenate([sol.states[:, 0], game.initial_speed[:, None]], axis=1)
    nominal = fb.controls(0, x)
    x[1, 3] += 2.0
    u = fb.controls(0, x)
    assert u[1, 1] < nominal[1, 1] - 1.0
    assert np.abs(u[[0, 2], 1] - nominal[[0, 2], 1]).max() < abs(u[1, 1] - nominal[1, 1])


def test_the_clip_bounds_the_yaw_rate_the_acceleration_and_the_speed(strategies):
    fb = strategies
    states = np.zeros((3, 4))
    states[:, 3] = [20.0, 39.5, 0.5]
    u = fb.clip(np.array([[1.0, 20.0], [-1.0, 20.0], [0.0, -20.0]]), states)
    np.testing.assert_allclose(u[:, 0], [0.5, -0.5, 0.0])
    # ±8 m/s², then within [0, 40] m/s after the step of dt
    np.testing.assert_allclose(u[:, 1], [8.0, 0.5 / fb.game.dt, -0.5 / fb.game.dt])


def test_speed_channel_inputs_are_checked(strategies):
    fb = strategies
    with pytest.raises(Exception, match=r"expected \(3, 4\)"):
        fb.controls(0, np.zeros((3, 3)))
    game = speed_game()
    with pytest.raises(ValueError, match="belong to the speed channel"):
        FeedbackNash(
            speed_game().__class__(**{**vars(game), "longitudinal": "constant", "initial_speed": None}),
            game.initial_states,
            max_yaw_rate=0.5,
            max_acceleration=8.0,
        )
