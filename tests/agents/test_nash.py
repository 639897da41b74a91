"""Nash agents: the equilibrium they play, through the environment."""

import numpy as np
import pytest

import agents
import gtpslam_env
from gtpslam_env.config import validate_config
from gtpslam_env.scenario import make_scenario
from gtpslam_env.solver import nash_gap

NO_PROCESS_NOISE = {"process_noise_std": [0.0, 0.0, 0.0]}


@pytest.fixture(scope="module")
def default_equilibrium():
    return agents.solve_equilibrium()


@pytest.mark.slow
def test_solve_equilibrium_defaults_to_the_default_scenario(default_equilibrium):
    eq = default_equilibrium
    game = make_scenario(validate_config(), seed=0).true_game
    assert eq.converged and eq.method == "ibr"
    assert eq.states.shape == (4, 167, 3) and eq.controls.shape == (4, 166)
    np.testing.assert_allclose(eq.states[:, 0], game.initial_states)
    assert nash_gap(eq, game).passed


@pytest.mark.slow
def test_both_methods_reach_the_same_equilibrium(default_equilibrium):
    joint = agents.solve_equilibrium(method="potential")
    assert joint.method == "potential" and joint.converged
    assert np.abs(joint.states[..., :2] - default_equilibrium.states[..., :2]).max() < 0.01


@pytest.mark.slow
def test_initial_states_override_and_bad_input():
    game = make_scenario(validate_config(), seed=0).true_game
    shifted = game.initial_states + np.array([0.0, 0.3, 0.0])
    eq = agents.solve_equilibrium(game, initial_states=shifted)
    np.testing.assert_allclose(eq.states[:, 0], shifted)
    with pytest.raises(ValueError, match="initial_states must be finite with shape"):
        agents.solve_equilibrium(game, initial_states=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="method must be one of"):
        agents.solve_equilibrium(method="magic")


@pytest.mark.slow
def test_environment_reproduces_the_plan_without_process_noise(default_equilibrium):
    """Dynamics consistency: the equilibrium controls, simulated, give the solver's states."""
    log = agents.play_episode(config=NO_PROCESS_NOISE, seed=0)
    assert log.steps == 166
    assert np.abs(log.states - default_equilibrium.states).max() < 1e-3
    np.testing.assert_allclose(log.controls, default_equilibrium.controls, atol=1e-6)


@pytest.mark.slow
def test_process_noise_makes_the_world_depart_from_the_plan(default_equilibrium):
    log = agents.play_episode(seed=0)
    departure = np.abs(log.states[..., :2] - default_equilibrium.states[..., :2]).max()
    assert departure > 0.05  # the plan is open loop
    lateral = np.abs(log.states[:, -1, 1] - log.true_game.lane_targets[:, -1])
    assert lateral.max() < 2.0  # yet the vehicles keep their lanes


@pytest.mark.slow
def test_play_episode_is_seeded():
    a, b = agents.play_episode(seed=5), agents.play_episode(seed=5)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.landmark_returns.values, b.landmark_returns.values)
    c = agents.play_episode(seed=6)
    assert not np.allclose(a.states[:, 0], c.states[:, 0])


@pytest.mark.slow
def test_the_vehicles_of_a_scenario_share_one_solve():
    scenario = make_scenario(validate_config(), seed=2)
    drivers = [agents.NashAgent(scenario, i) for i in range(4)]
    assert all(d.plan is drivers[0].plan for d in drivers)
    assert agents.shared_plan(scenario) is drivers[0].plan
    first = drivers[1]({})
    assert first.shape == (1,) and first.dtype == np.float32
    assert first[0] == pytest.approx(drivers[0].plan.solution.controls[1, 0])
    assert drivers[1].step == 1
    with pytest.raises(ValueError, match="agent_index 4"):
        agents.NashAgent(scenario, 4)


@pytest.mark.slow
def test_nash_opponents_replay_the_equilibrium_in_the_gymnasium_env():
    import gymnasium as gym

    env = gym.make("gtpslam_env/Highway-v0", config={**NO_PROCESS_NOISE, "opponent": "open-loop"})
    env.reset(seed=0)
    plan = agents.NashPlan(env.unwrapped.scenario.true_game)
    for k in range(plan.solution.controls.shape[1]):
        _, _, terminated, truncated, _ = env.step(np.array([plan.control(0, k)], dtype=np.float32))
        if terminated or truncated:
            break
    log = env.unwrapped.episode_log
    assert np.abs(log.states - plan.solution.states).max() < 1e-3
    env.close()


@pytest.mark.slow
def test_nash_feedback_is_the_default_opponent_of_the_gymnasium_env():
    import gymnasium as gym

    from agents.feedback import NashFeedbackAgent

    env = gym.make("gtpslam_env/Highway-v0")
    env.reset(seed=0)
    assert env.unwrapped.env_config["opponent"] == "feedback"
    assert all(isinstance(p, NashFeedbackAgent) for p in env.unwrapped._opponents)
    env.close()


def _receding_episode(ego_keeps_lane: bool):
    config = {**NO_PROCESS_NOISE, "noise_std": 1e-3, "normalize_observation": False}  # the ego's law reads metres
    env = gtpslam_env.parallel_env(config=config)
    obs, _ = env.reset(seed=0)
    scenario = env.scenario
    drivers = {
        a: agents.RecedingHorizonNashAgent(scenario, i, replan_every=40, horizon=None) for i, a in enumerate(env.agents)
    }
    while env.agents:
        actions = {a: drivers[a](obs[a]) for a in env.agents}
        if ego_keeps_lane:  # the ego refuses its lane change at step 40 and holds lane 1
            x = obs["vehicle_0"]["state"]
            actions["vehicle_0"] = np.array([np.clip(-0.1 * (x[1] - 4.0) - 1.0 * x[2], -0.5, 0.5)], dtype=np.float32)
        obs, *_ = env.step(actions)
    return env.episode_log, drivers, agents.solve_equilibrium(scenario.true_game)


def test_receding_horizon_bad_options():
    scenario = make_scenario(validate_config(), seed=0)
    with pytest.raises(ValueError, match="horizon must be None or an integer >= 1"):
        agents.RecedingHorizonNashAgent(scenario, 1, horizon=0)
    with pytest.raises(ValueError, match="horizon 5 must be at least replan_every 10"):
        agents.RecedingHorizonNashAgent(scenario, 1, horizon=5)


@pytest.mark.slow
def test_short_horizon_receding_plans_cover_the_window():
    game = make_scenario(validate_config(NO_PROCESS_NOISE), seed=0).true_game
    planner = agents.RecedingHorizonNash(game, replan_every=10, horizon=30)
    states = game.initial_states.copy()
    planner.controls(0, states)
    assert planner.plan.controls.shape == (4, 30) and planner.plan.converged
    planner.controls(160, planner.plan.states[:, 10])  # near the end the window is cut at the horizon
    assert planner.plan.controls.shape == (4, 6) and planner.plan_start == 160


@pytest.mark.slow
def test_receding_horizon_agents_react_to_the_ego():
    """Opponents that re-solve from what they see: their drive changes when the ego deviates."""
    following, _, open_loop = _receding_episode(ego_keeps_lane=False)
    deviating, drivers, _ = _receding_episode(ego_keeps_lane=True)
    assert drivers["vehicle_1"].planner.solves == 5  # steps 0, 40, 80, 120, 160
    for log in (following, deviating):
        assert log.steps == 166  # nobody collided or left the road
        assert log.states[:, :, 1].min() > -2.0 and log.states[:, :, 1].max() < 10.0
    same = np.abs(following.states[1:, :, :2] - open_loop.states[1:, :, :2]).max()
    reaction = np.abs(deviating.states[1:, :, :2] - open_loop.states[1:, :, :2]).max()
    assert same < 5e-3  # replanning from exact states reproduces the open-loop equilibrium
    assert reaction > 0.01 and reaction > 4 * same
