"""The game's cost terms, the players' objectives and the potential."""

import numpy as np
import pytest

from gtpslam_env import game, sensors
from gtpslam_env.config import validate_config
from gtpslam_env.dynamics import rollout
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns
from gtpslam_env.scenario import make_scenario
from tests.helpers import numerical_jacobian


@pytest.fixture(scope="module")
def scenario():
    return make_scenario(validate_config(), seed=3)


def zero_control_rollout(g):
    controls = np.zeros((g.n_players, g.horizon))
    return rollout(g.initial_states, controls, g.speed, g.dt), controls


def test_dynamics_residual_by_hand():
    """From (1, 2, 0.3) at 30 m/s for 0.2 s with ω = 0.5: the next state is
    (1 + 6 cos 0.3, 2 + 6 sin 0.3, 0.4); the residual is (f − x_next)/σ, θ wrapped."""
    sigma = np.array([0.5, 0.25, 0.1])
    x, u = np.array([1.0, 2.0, 0.3]), 0.5
    exact = np.array([1 + 6 * np.cos(0.3), 2 + 6 * np.sin(0.3), 0.4])
    np.testing.assert_allclose(game.dynamics_residual(x, u, exact, 30.0, 0.2, sigma), 0.0, atol=1e-12)
    off = exact + np.array([1.0, -0.5, 0.2 - 2 * np.pi])  # the heading off by 0.2 − 2π: wraps to −0.2
    np.testing.assert_allclose(game.dynamics_residual(x, u, off, 30.0, 0.2, sigma), [-2.0, 2.0, -2.0], atol=1e-12)


def test_dynamics_residual_jacobians_match_numerical():
    rng = np.random.default_rng(0)
    sigma = np.array([3e-4, 3e-4, 3e-5])
    x, u, xn = rng.normal(size=3), rng.normal(), rng.normal(size=3)
    ja, jb, jc = game.dynamics_residual_jacobians(x, u, 30.0, 0.2, sigma)

    def r(a, b, c):
        return game.dynamics_residual(a, b, c, 30.0, 0.2, sigma)

    np.testing.assert_allclose(ja, numerical_jacobian(lambda s: r(s, u, xn), x), rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(jb, numerical_jacobian(lambda v: r(x, v[0], xn), np.array([u])), rtol=1e-5)
    np.testing.assert_allclose(jc, numerical_jacobian(lambda s: r(x, u, s), xn), rtol=1e-5)


def test_interaction_is_symmetric_with_correct_jacobians():
    rng = np.random.default_rng(1)
    xi, xj = rng.normal(size=3) * 5, rng.normal(size=3) * 5
    assert game.interaction_residual(xi, xj, 0.05) == pytest.approx(game.interaction_residual(xj, xi, 0.05))
    hi, hj = game.interaction_residual_jacobians(xi, xj, 0.05)
    np.testing.assert_allclose(hi, numerical_jacobian(lambda s: game.interaction_residual(s, xj, 0.05), xi), rtol=1e-5)
    np.testing.assert_allclose(hj, numerical_jacobian(lambda s: game.interaction_residual(xi, s, 0.05), xj), rtol=1e-5)


def test_control_effort_by_hand():
    np.testing.assert_allclose(game.control_residual(np.array([0.06, -0.015, 0.0]), 0.03)[:, 0], [2.0, -0.5, 0.0])


def test_lane_and_heading_residuals():
    s = np.array([[10.0, 5.0, 0.2]])
    assert game.lane_residual(s, np.array([4.0]), 0.5)[0, 0] == pytest.approx(2.0)
    assert game.heading_residual(s, 0.1)[0, 0] == pytest.approx(2.0)
    assert game.heading_residual(np.array([[0, 0, 2 * np.pi + 0.1]]), 0.1)[0, 0] == pytest.approx(1.0)


def test_potential_differs_from_each_objective_by_terms_of_others(scenario):
    """The potential-game identity: p − L^i does not depend on player i's variables."""
    g = scenario.true_game
    states, controls = zero_control_rollout(g)
    rng = np.random.default_rng(2)
    for i in range(g.n_players):
        s2, u2 = states.copy(), controls.copy()
        s2[i, 1:, :2] += rng.normal(scale=0.5, size=(g.horizon, 2))
        u2[i] += rng.normal(scale=0.01, size=g.horizon)
        d_potential = game.potential(s2, u2, g) - game.potential(states, controls, g)
        d_player = game.player_cost(i, s2, u2, g) - game.player_cost(i, states, controls, g)
        assert d_potential == pytest.approx(d_player, rel=1e-9)


def test_potential_identity_holds_with_measurements(scenario):
    g = scenario.nominal_game
    states, controls = zero_control_rollout(g)
    lms = scenario.landmarks
    steps = np.arange(0, g.horizon + 1, 10)
    z_lm = sensors.range_bearing(states[0, steps][:, None, :], lms[:3])
    lm = LandmarkReturns(
        np.repeat(steps, 3),
        np.zeros(3 * len(steps), dtype=np.int64),
        np.tile(np.arange(3), len(steps)),
        z_lm.reshape(-1, 2) + 0.1,
        np.full((3 * len(steps), 2), 0.1),
    )
    z_rel = sensors.relative_position(states[0, steps], states[2, steps])
    rel = RelativeReturns(
        steps, np.zeros_like(steps), np.full_like(steps, 2), z_rel + 0.2, np.full((len(steps), 2), 0.1)
    )
    obs = game.Measurements(lm, rel)
    kw = dict(landmarks=lms, measurements=obs)
    base_p = game.potential(states, controls, g, **kw)
    for i in (0, 2):
        s2 = states.copy()
        s2[i, 1:, 1] += 0.3
        d_potential = game.potential(s2, controls, g, **kw) - base_p
        d_player = game.player_cost(i, s2, controls, g, **kw) - game.player_cost(i, states, controls, g, **kw)
        assert d_potential == pytest.approx(d_player, rel=1e-9)
    # the ego's objective holds its landmark returns, the others' do not
    assert len(game.player_residuals(0, states, controls, g, **kw)) > len(game.player_residuals(0, states, controls, g))
    assert len(game.player_residuals(1, states, controls, g, **kw)) == len(
        game.player_residuals(1, states, controls, g)
    )


def test_initial_prior_only_for_unknown_initial_states(scenario):
    g = scenario.nominal_game
    states, controls = zero_control_rollout(g)
    assert g.fixed_initial(0) and not g.fixed_initial(1)
    n0 = len(game.player_residuals(0, states, controls, g))
    n1 = len(game.player_residuals(1, states, controls, g))
    assert n1 == n0 + 3


def test_stage_costs_match_terms(scenario):
    g = scenario.true_game
    states, controls = zero_control_rollout(g)
    k = 10
    cost = game.stage_costs(states[:, k], controls[:, k - 1], k, g)
    i = 1
    expected = (
        game.lane_residual(states[i, k], g.lane_targets[i, k], g.sigma_lane[i])[0] ** 2
        + game.heading_residual(states[i, k], g.sigma_heading[i])[0] ** 2
        + sum(
            game.interaction_residual(states[i, k], states[j, k], g.sigma_interaction)[0] ** 2
            for j in range(4)
            if j != i
        )
    )
    assert cost[i] == pytest.approx(expected)
    # with non-zero controls the effort term (u/σ_control)² adds on, by hand
    u = np.array([0.0, 0.06, -0.03, 0.01])
    with_effort = game.stage_costs(states[:, k], u, k, g)
    np.testing.assert_allclose(g.sigma_control, 0.03)
    np.testing.assert_allclose(with_effort - cost, [0.0, 4.0, 1.0, 1.0 / 9.0], rtol=1e-12)
    no_int = game.stage_costs(states[:, k], controls[:, k - 1], k, g.without_interactions())
    assert np.all(no_int < cost)


def test_the_old_names_of_the_measurements_still_work_with_a_warning():
    import agents
    from gtpslam_env import game

    with pytest.warns(DeprecationWarning, match="Measurements"):
        assert game.Observations is game.Measurements
    problem = agents.play_episode(config={"horizon": 5}, seed=0).problem()
    with pytest.warns(DeprecationWarning, match="Problem.measurements"):
        assert problem.observations is problem.measurements
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        game.Nope  # noqa: B018


def _measurements_of_every_observer(g, states, landmarks, rng):
    """Returns of every player (landmarks, others, odometry) concatenated, as an estimation game has."""
    from gtpslam_env.measurements import OdometryReturns
    from tests.helpers import random_measurements

    parts = [random_measurements(g, states, landmarks, rng, observer=o) for o in range(g.n_players)]

    def cat(cls, items, names):
        return cls(*(np.concatenate([getattr(it, n) for it in items]) for n in names))

    lm = cat(LandmarkReturns, [p.landmark_returns for p in parts], ("step", "observer", "landmark", "values", "std"))
    rel = cat(RelativeReturns, [p.relative_returns for p in parts], ("step", "observer", "target", "values", "std"))
    steps = np.arange(g.horizon)
    odo = OdometryReturns(steps, np.zeros_like(steps), rng.normal(size=g.horizon) * 0.1, np.full(g.horizon, 0.05))
    return game.Measurements(lm, rel, odo)


@pytest.mark.parametrize("world", ["curved", "scenario"])
def test_vectorised_objectives_equal_the_loops(world, scenario):
    """``potential_value``/``player_cost_value`` (the solvers' objectives, pair terms in one call) equal
    ``potential``/``player_cost`` with and without measurements, on a curved road with every term."""
    from tests.helpers import curved_game, random_arrays

    rng = np.random.default_rng(5)
    g = curved_game() if world == "curved" else scenario.nominal_game
    states, controls, landmarks = random_arrays(g, rng)
    if world == "scenario":  # close pairs, so the proximity hinge is active
        states[..., 0] = states[0, :, 0][None] + rng.normal(scale=3.0, size=states.shape[:2])
    meas = _measurements_of_every_observer(g, states, landmarks, rng)
    for kw in ({}, {"landmarks": landmarks, "measurements": meas}):
        p = game.potential(states, controls, g, **kw)
        assert game.potential_value(states, controls, g, **kw) == pytest.approx(p, rel=1e-12)
        for i in range(g.n_players):
            c = game.player_cost(i, states, controls, g, **kw)
            assert game.player_cost_value(i, states, controls, g, **kw) == pytest.approx(c, rel=1e-12)
    assert game.potential(states, controls, g, landmarks=landmarks, measurements=meas) > game.potential(
        states, controls, g
    )
