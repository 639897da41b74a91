"""Feedback Nash drivers (``opponent="nash-feedback"``): reactive, cached per scenario, never NaN."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import agents
import gtpslam_env
from agents.feedback import FeedbackNash, FeedbackNashError, NashFeedbackAgent, feedback_strategies
from gtpslam_env.config import validate_config
from gtpslam_env.opponents import make_opponent
from gtpslam_env.scenario import make_scenario

NO_PROCESS_NOISE = {"process_noise_std": [0.0, 0.0, 0.0]}
# 7 m gaps instead of the default 10-11 m, so that an ego swerving at a neighbour can touch it
DENSE = {"start_offsets": [20.0, 27.0, 13.0, 0.0]}


class SwerveAt:
    """Steers at the nearest other vehicle's lateral position (the lane-keeping PD law, its target swapped)."""

    uses_world_state = True

    def __init__(self, scenario, agent_index=0):
        self.m = scenario.config["max_yaw_rate"]

    def __call__(self, observation, step, world_states):
        x, y, theta = world_states[0]
        d = np.hypot(*(world_states[1:, :2] - world_states[0, :2]).T)
        target = world_states[1 + int(np.argmin(d)), 1]
        return np.array([np.clip(0.06 * (target - y) - 2.7 * theta, -self.m, self.m)], dtype=np.float32)


class PlanReplay:
    """The ego's share of the open-loop equilibrium of its true (perturbed) starts."""

    def __init__(self, scenario, agent_index=0):
        self.agent = agents.NashAgent(scenario, 0)

    def __call__(self, observation, step):
        return self.agent(observation, step)


class LaneKeeping:
    def __init__(self, scenario, agent_index=0, **gains):
        self.agent = agents.LaneKeepingAgent(scenario, 0, **gains)

    def __call__(self, observation, step):
        return self.agent(observation, step)


def _act(policy, observation, step, states):
    if getattr(policy, "uses_world_state", False):
        return policy(observation, step, states)
    return policy(observation, step)


def drive(ego, opponent: str, seed: int, config: dict | None = None):
    """One episode: ``ego(scenario)`` drives vehicle 0, ``opponent`` the others. Returns the log,
    whether the ego collided and the smallest ego–other distance while the ego drove."""
    env = gtpslam_env.parallel_env(config=config)
    observations, _ = env.reset(seed=seed)
    scenario = env.scenario
    ego_policy = ego(scenario)
    others = {a: make_opponent(opponent, scenario, i) for i, a in enumerate(env.possible_agents) if i > 0}
    collided, k = False, 0
    while "vehicle_0" in env.agents:
        states = env.state()
        actions = {"vehicle_0": _act(ego_policy, observations["vehicle_0"], k, states)}
        actions.update({a: _act(others[a], observations[a], k, states) for a in env.agents if a != "vehicle_0"})
        observations, _, _, _, infos = env.step(actions)
        collided |= bool(infos["vehicle_0"]["collision"])
        k += 1
    log = env.episode_log
    env.close()
    s = log.states[:, : int(log.finish_steps[0]) + 1, :2]
    min_distance = float(np.hypot(*(s[1:] - s[0]).transpose(2, 0, 1)).min())
    return log, collided, min_distance


def test_feedback_opponents_follow_the_open_loop_equilibrium_of_the_true_starts():
    """Against an ego replaying its equilibrium share, the opponents (gains made from the NOMINAL starts)
    stay near the open-loop equilibrium of the true, perturbed starts. Seeds 0-9, measured: without
    process noise at most 0.10 m (asserted 0.5 m); with it, laterally at most 0.30 m (asserted 0.5 m;
    the process noise's along-track random walk cannot be steered away at constant speed)."""
    for config, key in ((NO_PROCESS_NOISE, "distance"), (None, "lateral")):
        worst = 0.0
        for seed in range(10):
            log, _, _ = drive(PlanReplay, "nash-feedback", seed, config)
            assert log.steps == 166 and not log.ended_early.any()
            eq = agents.solve_equilibrium(make_scenario(validate_config(config), seed).true_game)
            d = log.states[1:, :, :2] - eq.states[1:, :, :2]
            gap = np.hypot(d[..., 0], d[..., 1]) if key == "distance" else np.abs(d[..., 1])
            worst = max(worst, float(gap.max()))
        assert worst < 0.5, (key, worst)


def test_opponents_react_to_the_ego_only_in_feedback():
    """Same seed, two egos (lane keeping; swerving at the nearest neighbour), both driving the whole
    stretch: the feedback opponents drive differently (measured up to 0.15 m apart; asserted > 0.05 m),
    the open-loop replay identically (exactly)."""
    a, _, _ = drive(LaneKeeping, "nash-feedback", 3)
    b, _, _ = drive(SwerveAt, "nash-feedback", 3)
    assert a.steps == b.steps == 166 and not (a.ended_early.any() or b.ended_early.any())
    assert np.abs(a.states[0] - b.states[0]).max() > 5.0  # the egos differ
    assert np.abs(a.states[1:] - b.states[1:]).max() > 0.05
    c, _, _ = drive(LaneKeeping, "nash", 3)
    d, _, _ = drive(SwerveAt, "nash", 3)
    np.testing.assert_array_equal(c.states[1:], d.states[1:])


def test_a_swerving_ego_meets_opponents_that_give_way():
    """An ego steering at its nearest neighbour, 20 seeds of a dense start (7 m gaps). Measured: feedback
    opponents 2 collisions, mean minimum ego distance 6.0970 m; open-loop replay 2 collisions, 6.0948 m
    (per seed between 2.3 cm closer and 1.6 cm farther).
    The feedback opponents give way, but little: in this game swerving is expensive (σ_control =
    0.03 rad/s, σ_heading = 0.1 rad against σ_b = 0.05 on 1/d), and an open-loop re-solve from the same
    states moves them as little (see test_feedback_is_the_equilibrium_response_of_a_re_solve)."""
    results = {}
    for opponent in ("nash-feedback", "nash"):
        runs = [drive(SwerveAt, opponent, seed, DENSE) for seed in range(20)]
        results[opponent] = (sum(r[1] for r in runs), np.array([r[2] for r in runs]))
    (fb_hits, fb_dist), (ol_hits, ol_dist) = results["nash-feedback"], results["nash"]
    assert ol_hits >= 1  # the swerve does reach its neighbours
    assert fb_hits <= ol_hits
    assert fb_dist.mean() > ol_dist.mean()
    assert np.all(fb_dist >= ol_dist - 0.03)


def test_feedback_is_the_equilibrium_response_of_a_re_solve():
    """Displace one vehicle from the nominal (1.5 m, 1 m and 0.05 rad, 0.8 m at steps 20, 60, 100): the
    feedback controls match the first controls of the open-loop equilibrium re-solved from the displaced
    states. Measured: every control within 6e-4 rad/s (asserted 1e-3); the displaced vehicle's change from
    the nominal reproduced to within 1.8 % (asserted 5 %)."""
    strategies = feedback_strategies(make_scenario(validate_config(), 0))
    game = strategies.game
    for k, shift in ((20, [0.0, 1.5, 0.0]), (60, [0.0, -1.0, 0.05]), (100, [0.0, 0.8, 0.0])):
        for who in (0, 2):
            states = strategies.solution.states[:, k].copy()
            states[who] += shift
            sub = replace(game, lane_targets=game.lane_targets[:, k:], initial_states=states)
            resolved = agents.solve_equilibrium(sub).controls[:, 0]
            u = strategies.controls(k, states)
            assert np.abs(u - resolved).max() < 1e-3
            change = resolved[who] - strategies.solution.controls[who, k]
            assert abs(u[who] - resolved[who]) < 0.05 * abs(change)


def test_feedback_drivers_do_not_drift_off_the_road():
    """Heading noise 5e-4 rad per step, seeds 0-9: open-loop plans end early (off the road) in 6 episodes,
    feedback drivers in none (asserted >= 4 and 0). Default noise, 200 seeds: open-loop 5 (seeds 55, 56,
    165, 194, 196), feedback 0; those five are checked here."""
    noisy = {"process_noise_std": [0.02, 0.02, 5e-4]}
    early = {
        d: sum(bool(agents.play_episode(noisy, s, drivers=d).ended_early.any()) for s in range(10))
        for d in agents.DRIVERS
    }
    assert early["open-loop"] >= 4 and early["feedback"] == 0
    for seed in (55, 56, 165, 194, 196):
        assert agents.play_episode(seed=seed).ended_early.any()
        log = agents.play_episode(seed=seed, drivers="feedback")
        assert log.steps == 166 and not log.ended_early.any()


def test_one_solve_per_scenario_content():
    agents.feedback.clear_cache()
    a, b = make_scenario(validate_config(), 1), make_scenario(validate_config(), 2)
    assert not np.allclose(a.initial_states, b.initial_states)
    assert feedback_strategies(a) is feedback_strategies(b)  # starts differ, the game does not
    drivers = [NashFeedbackAgent(a, i) for i in range(1, 4)]
    assert all(d.strategies is drivers[0].strategies for d in drivers)
    varied = validate_config({"driver_lane_offset_std": 0.3})
    c, d = make_scenario(varied, 1), make_scenario(varied, 2)
    assert feedback_strategies(c) is not feedback_strategies(d)  # hidden driver variation: a solve per seed
    np.testing.assert_allclose(feedback_strategies(a).solution.states[:, 0], a.nominal_initial_states)


def test_the_policy_protocol_and_bad_input():
    scenario = make_scenario(validate_config(), 4)
    agent = make_opponent("nash-feedback", scenario, 2)
    assert isinstance(agent, NashFeedbackAgent) and agent.uses_world_state
    action = agent(None, 0, scenario.initial_states)
    assert action.shape == (1,) and action.dtype == np.float32
    far = scenario.initial_states.copy()
    far[2, 1] += 30.0  # far off the road: the action saturates, it is never NaN
    far_action = agent(None, 1, far)
    assert np.isfinite(far_action).all() and abs(far_action[0]) == pytest.approx(0.5)
    bad = scenario.initial_states.copy()
    bad[1, 0] = np.nan
    with pytest.raises(FeedbackNashError, match="seed 4, step 7: world_states must be finite"):
        agent(None, 7, bad)
    with pytest.raises(FeedbackNashError, match="seed 4, step 0: .*off the road"):
        FeedbackNash(scenario.true_game, scenario.nominal_initial_states + [0.0, 20.0, 0.0],
                     max_yaw_rate=0.5, road_edges=scenario.road_edges, seed=4)  # fmt: skip
    with pytest.raises(ValueError, match="relinearise_ratio must be a number in"):
        NashFeedbackAgent(scenario, 1, relinearise_ratio=2.0)
    assert agent(None, 166, scenario.initial_states)[0] == 0.0  # past the horizon
