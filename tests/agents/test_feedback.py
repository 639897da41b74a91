"""Feedback Nash drivers (``opponent="feedback"``): reactive, cached per scenario, never NaN."""

from __future__ import annotations

import re
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import agents
import gtpslam_env
from agents.feedback import FeedbackNash, FeedbackNashError, NashFeedbackAgent, feedback_strategies
from gtpslam_env.config import ConfigError, validate_config
from gtpslam_env.opponents import make_opponent
from gtpslam_env.scenario import make_scenario
from tests.helpers import check_measured, measured

NO_PROCESS_NOISE = {"process_noise_std": [0.0, 0.0, 0.0]}
# 5.5 m gaps instead of the default 10-11 m, so that an ego swerving at a neighbour can touch it
DENSE = {"start_offsets": [20.0, 25.5, 14.5, 0.0]}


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


def drive(ego, opponent: str, seed: int, config: dict | None = None):
    """One episode of ``gym.make("gtpslam_env/Highway-v0")``: ``ego(scenario)`` drives vehicle 0 (called
    with the world states if it asks for them), ``config["opponent"] = opponent`` the others. Returns
    the log, whether the ego collided and the smallest ego–other distance while the ego drove."""
    env = gym.make("gtpslam_env/Highway-v0", config={**(config or {}), "opponent": opponent})
    observation, _ = env.reset(seed=seed)
    world = env.unwrapped
    policy = ego(world.scenario)
    collided, done, k = False, False, 0
    while not done:
        if getattr(policy, "uses_world_state", False):
            action = policy(observation, k, world.states)
        else:
            action = policy(observation, k)
        observation, _, terminated, truncated, info = env.step(action)
        collided |= bool(info["collision"])
        done, k = terminated or truncated, k + 1
    log = world.episode_log
    env.close()
    s = log.states[:, : int(log.finish_steps[0]) + 1, :2]
    min_distance = float(np.hypot(*(s[1:] - s[0]).transpose(2, 0, 1)).min())
    return log, collided, min_distance


@pytest.mark.regression
@pytest.mark.slow
def test_feedback_opponents_follow_the_open_loop_equilibrium_of_the_true_starts():
    """Against an ego replaying its equilibrium share, the opponents (gains made from the NOMINAL starts)
    stay near the open-loop equilibrium of the true, perturbed starts, seeds 0-9: within 0.5 m without
    process noise, and laterally within 0.5 m with it (the process noise's along-track random walk
    cannot be steered away at constant speed). The largest gaps, measured:
    ``feedback.true_start_equilibrium.largest_gap`` (distance, lateral)."""
    largest = []
    for config, key in ((NO_PROCESS_NOISE, "distance"), (None, "lateral")):
        worst = 0.0
        for seed in range(10):
            log, _, _ = drive(PlanReplay, "feedback", seed, config)
            assert log.steps == 166 and not log.ended_early.any()
            eq = agents.solve_equilibrium(make_scenario(validate_config(config), seed).true_game)
            d = log.states[1:, :, :2] - eq.states[1:, :, :2]
            gap = np.hypot(d[..., 0], d[..., 1]) if key == "distance" else np.abs(d[..., 1])
            worst = max(worst, float(gap.max()))
        assert worst < 0.5, (key, worst)
        largest.append(worst)
    check_measured("feedback.true_start_equilibrium.largest_gap", largest)


@pytest.mark.regression
@pytest.mark.slow
def test_opponents_react_to_the_ego_only_in_feedback():
    """Same seed, two egos (lane keeping; swerving at the nearest neighbour), both driving the whole
    stretch: the feedback opponents drive differently (more than 0.05 m apart; measured:
    ``feedback.swerve_response.largest_difference``), the open-loop replay identically (exactly)."""
    a, _, _ = drive(LaneKeeping, "feedback", 3)
    b, _, _ = drive(SwerveAt, "feedback", 3)
    assert a.steps == b.steps == 166 and not (a.ended_early.any() or b.ended_early.any())
    assert np.abs(a.states[0] - b.states[0]).max() > 5.0  # the egos differ
    apart = float(np.abs(a.states[1:] - b.states[1:]).max())
    assert apart > 0.05
    check_measured("feedback.swerve_response.largest_difference", apart, kind="at least")
    c, _, _ = drive(LaneKeeping, "open-loop", 3)
    d, _, _ = drive(SwerveAt, "open-loop", 3)
    np.testing.assert_array_equal(c.states[1:], d.states[1:])


@pytest.mark.regression
@pytest.mark.slow
def test_a_swerving_ego_meets_opponents_that_give_way():
    """An ego steering at its nearest neighbour, 20 seeds of a dense start (5.5 m gaps, so that the swerve
    reaches its neighbours; the default 10-11 m gaps cannot be closed at one common speed): the feedback
    opponents collide less often and keep farther away on average than the open-loop replay. Measured
    (``feedback.swerving_ego.collisions_and_mean_distance``: feedback collisions, mean minimum ego
    distance [m], open-loop collisions, mean distance); the distances differ per seed by centimetres
    (between 6.6 cm closer and 5.7 cm farther when first measured). With 7 m gaps: 2 and 2 collisions,
    6.0970 and 6.0948 m. The feedback opponents give way, but little: in this game swerving is expensive
    (σ_control = 0.03 rad/s, σ_heading = 0.1 rad against σ_b = 0.05 on 1/d), and an open-loop re-solve
    from the same states moves them as little (test_feedback_is_the_equilibrium_response_of_a_re_solve,
    test_close_encounters_are_re_linearised)."""
    results = {}
    for opponent in ("feedback", "open-loop"):
        runs = [drive(SwerveAt, opponent, seed, DENSE) for seed in range(20)]
        results[opponent] = (sum(r[1] for r in runs), np.array([r[2] for r in runs]))
    (fb_hits, fb_dist), (ol_hits, ol_dist) = results["feedback"], results["open-loop"]
    assert fb_hits < ol_hits
    assert fb_dist.mean() > ol_dist.mean()
    key = "feedback.swerving_ego.collisions_and_mean_distance"
    was = check_measured(key, [fb_hits, fb_dist.mean(), ol_hits, ol_dist.mean()], margin=1.2, kind="within")
    assert abs(fb_dist.mean() - was[1]) < 0.01 and abs(ol_dist.mean() - was[3]) < 0.01  # centimetres matter here


@pytest.mark.regression
@pytest.mark.slow
def test_feedback_is_the_equilibrium_response_of_a_re_solve():
    """Displace one vehicle from the nominal (1.5 m, 1 m and 0.05 rad, 0.8 m at steps 20, 60, 100): the
    feedback controls match the first controls of the open-loop equilibrium re-solved from the displaced
    states, every control within 1e-3 rad/s, and the displaced vehicle's change from the nominal
    reproduced to within 5 %. The worst of both, measured: ``feedback.re_solve.worst_control_and_change``."""
    worst = [0.0, 0.0]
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
            worst = np.maximum(worst, [np.abs(u - resolved).max(), abs(u[who] - resolved[who]) / abs(change)])
    check_measured("feedback.re_solve.worst_control_and_change", worst.tolist())


@pytest.mark.regression
@pytest.mark.slow
def test_close_encounters_are_re_linearised():
    """Displace a vehicle to 5-7 m of a neighbour (planned: 11-13 m). The gains made at the nominal
    distances miss most of the neighbour's response (the 1/d curvature grows as 1/d⁴); the re-linearised
    step reproduces the open-loop re-solve: within 2e-3 rad/s for every control, and for the nearest
    neighbour its error is under 25 % of the gains-only error. The worst of both, measured:
    ``feedback.close_encounters.worst_control_and_ratio``."""
    scenario = make_scenario(validate_config(), 0)
    strategies = feedback_strategies(scenario)
    gains_only = FeedbackNash(
        scenario.true_game, scenario.nominal_initial_states, max_yaw_rate=0.5, relinearise_ratio=0
    )
    game = strategies.game
    worst = [0.0, 0.0]
    for k, who, shift in ((30, 0, [-5.0, 2.5, 0.0]), (30, 0, [4.0, -2.5, 0.0]), (100, 2, [-5.0, -2.5, 0.0])):
        states = strategies.solution.states[:, k].copy()
        states[who] += shift
        distance = np.hypot(*(states[:, :2] - states[who, :2]).T)
        distance[who] = np.inf
        neighbour = int(np.argmin(distance))
        assert distance[neighbour] < 8.0
        sub = replace(game, lane_targets=game.lane_targets[:, k:], initial_states=states)
        resolved = agents.solve_equilibrium(sub).controls[:, 0]
        before = strategies.relinearised_steps
        u = strategies.controls(k, states)
        assert strategies.relinearised_steps == before + 1
        linear = gains_only.controls(k, states)
        assert np.abs(u - resolved).max() < 2e-3
        ratio = abs(u[neighbour] - resolved[neighbour]) / abs(linear[neighbour] - resolved[neighbour])
        assert ratio < 0.25
        worst = np.maximum(worst, [np.abs(u - resolved).max(), ratio])
    check_measured("feedback.close_encounters.worst_control_and_ratio", worst.tolist())


@pytest.mark.regression
@pytest.mark.slow
def test_feedback_drivers_do_not_drift_off_the_road():
    """Heading noise 5e-4 rad per step, seeds 0-9: open-loop plans end early (off the road) in 4 episodes
    or more, feedback drivers in none (measured: ``feedback.noisy_heading.episodes_ended_early``, open-loop
    and feedback). Default noise: the seeds of 0-199 on which the
    open-loop drivers end early (measured, ``feedback.open_loop_off_road_seeds``; feedback drivers on
    none of the 200) are checked here."""
    noisy = {"process_noise_std": [0.02, 0.02, 5e-4]}
    early = {
        d: sum(bool(agents.play_episode(noisy, s, drivers=d).ended_early.any()) for s in range(10))
        for d in agents.DRIVERS
    }
    assert early["open-loop"] >= 4 and early["feedback"] == 0
    check_measured("feedback.noisy_heading.episodes_ended_early", [early["open-loop"], early["feedback"]], kind="equal")
    seeds = measured("feedback.open_loop_off_road_seeds")
    assert seeds  # the default world's drift does send some open-loop episodes off the road
    for seed in seeds:
        assert agents.play_episode(seed=seed).ended_early.any()
        log = agents.play_episode(seed=seed, drivers="feedback")
        assert log.steps == 166 and not log.ended_early.any()


@pytest.mark.regression
@pytest.mark.slow
def test_without_world_states_the_agent_reads_its_observation():
    """Called ``agent(observation, step)`` (no world states), the driver reconstructs the states from its
    own state and the noisy inter-vehicle returns: within 1e-3 rad/s of the world-state action over the
    first 20 steps of seed 0 (σ = 0.1 m returns; measured: ``feedback.from_observation.worst_action_gap``)."""
    env = gtpslam_env.parallel_env()
    observations, _ = env.reset(seed=0)
    with_states = NashFeedbackAgent(env.scenario, 1)
    from_observation = NashFeedbackAgent(env.scenario, 1)
    worst = 0.0
    for k in range(20):
        a = with_states(observations["vehicle_1"], k, env.state())
        b = from_observation(observations["vehicle_1"], k)
        worst = max(worst, abs(float(a[0] - b[0])))
        observations, *_ = env.step({agent: np.zeros(1, dtype=np.float32) for agent in env.agents})
    env.close()
    assert 0.0 < worst < 1e-3
    check_measured("feedback.from_observation.worst_action_gap", worst)


@pytest.mark.slow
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


@pytest.mark.slow
def test_the_policy_protocol_and_bad_input():
    scenario = make_scenario(validate_config(), 4)
    agent = make_opponent("feedback", scenario, 2)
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
    with pytest.raises(ConfigError, match="opponent_options.*relinearise_ratio must be a number in"):
        NashFeedbackAgent(scenario, 1, relinearise_ratio=2.0)
    env = gym.make("gtpslam_env/Highway-v0", config={"opponent_options": {"max_round": 3}})
    with pytest.raises(ConfigError, match="'max_round'"):
        env.reset(seed=0)
    env.close()
    with pytest.raises(ConfigError, match="method must be one of"):
        NashFeedbackAgent(scenario, 1, method="magic")
    assert agent(None, 166, scenario.initial_states)[0] == 0.0  # past the horizon
    with pytest.raises(ValueError, match="drivers must be one of"):
        agents.play_episode(drivers="closed-loop")


def test_batched_controls_are_each_worlds_controls():
    """``batch_controls`` over many worlds (several re-linearised together, some with a vehicle gone, one past
    the horizon) gives exactly what ``controls`` gives world by world; the batched opponent (the vector env's)
    returns those as float32 actions."""
    scenario = make_scenario(validate_config(), 0)
    strategies = feedback_strategies(scenario)
    rng = np.random.default_rng(3)
    steps = np.array([30, 30, 31, 100, 100, 50, 7, strategies.horizon])
    states = np.stack([strategies.solution.states[:, min(k, strategies.horizon)] for k in steps])
    states[:5, 0] += [-5.0, 2.5, 0.0]  # close encounters: re-linearised
    states[:5, 2] += rng.normal(0.0, 0.3, (5, 3)) * [1.0, 1.0, 0.01]
    states[5:] += rng.normal(0.0, 0.5, (3, 4, 3)) * [1.0, 1.0, 0.01]
    active = np.ones((8, 4), dtype=bool)
    active[1, 3] = active[4, 1] = False  # a vehicle that left the game
    before = strategies.relinearised_steps
    batched = strategies.batch_controls(steps, states, active)
    assert strategies.relinearised_steps - before >= 5
    for w in range(8):
        strategies._last_call = None
        np.testing.assert_array_equal(batched[w], strategies.controls(int(steps[w]), states[w], active[w]))
    assert np.all(batched[-1] == 0.0)  # past the horizon
    opponents = agents.feedback.NashFeedbackBatch(validate_config(), 8)
    for w in range(8):
        opponents.start(w, scenario)
    actions = opponents.actions(steps, states, active)
    assert actions.dtype == np.float32
    np.testing.assert_array_equal(actions, batched.astype(np.float32))


@pytest.mark.parametrize("law", ["numpy", "loop", "compiled"])
def test_the_one_world_law_is_the_batched_law_of_one_world(law, monkeypatch):
    """``world_controls``/``world_actions`` (the Gymnasium env's path) give the batched law's row for
    each world (re-linearised, a vehicle gone, past the horizon), with either ``active`` rule, and refuse
    non-finite states: exactly on the NumPy path, to round-off (1e-12; one float32 step for the float32
    actions) with the law's loop (``agents.feedback.world_controls_loop``, as plain Python and compiled:
    ``WORLD_CONTROLS_KERNEL``, the ``fast`` extra)."""
    if law == "compiled" and agents.feedback.WORLD_CONTROLS_KERNEL is None:
        pytest.skip("numba (the fast extra) is not installed or GTPSLAM_JIT=0")
    compiled = law != "numpy"
    if law != "compiled":  # the NumPy law, or the kernel's loop run as plain Python
        monkeypatch.setattr(
            agents.feedback, "WORLD_CONTROLS_KERNEL", None if law == "numpy" else agents.feedback.world_controls_loop
        )
    if law == "numpy":  # the batched law on the NumPy path too (law_controls), not its compiled batch loop
        monkeypatch.setattr(agents.feedback, "WORLD_CONTROLS_BATCH_KERNEL", None)

    def same(a, b):
        if not compiled:
            np.testing.assert_array_equal(a, b)
        else:
            atol = 1e-12 if a.dtype == np.float64 else float(np.spacing(np.float32(np.max(np.abs(b)))))
            np.testing.assert_allclose(a, b, rtol=0, atol=atol)

    scenario = make_scenario(validate_config(), 0)
    strategies = feedback_strategies(scenario)
    rng = np.random.default_rng(4)
    steps = np.array([30, 31, 100, 50, 7, strategies.horizon])
    states = np.stack([strategies.solution.states[:, min(k, strategies.horizon)] for k in steps])
    states[:3, 0] += [-5.0, 2.5, 0.0]  # close encounters: re-linearised
    states += rng.normal(0.0, 0.3, states.shape) * [1.0, 1.0, 0.01]
    active = np.ones((6, 4), dtype=bool)
    active[1, 3] = active[3, 2] = False
    batched = strategies.batch_controls(steps, states, active)
    before = strategies.relinearised_steps
    for w in range(6):
        same(strategies.world_controls(int(steps[w]), states[w], active[w]), batched[w])
    assert strategies.relinearised_steps - before >= 2
    for limited in ({}, {"vehicle_sensing_range": 20.0}):
        config = validate_config(limited)
        opponents = agents.feedback.NashFeedbackBatch(config, 1)
        opponents.start(0, scenario)
        for w in range(6):
            one = opponents.world_actions(int(steps[w]), states[w], active[w])
            assert one.dtype == np.float32
            rows = slice(w, w + 1)
            same(one, opponents.actions(steps[rows], states[rows], active[rows])[0])
    bad = states[0].copy()
    bad[2, 1] = np.nan
    with pytest.raises(FeedbackNashError, match="not finite"):
        opponents.world_actions(30, bad, np.ones(4, dtype=bool))


def test_batched_opponents_share_one_lookup_across_seeds_without_driver_variation():
    """Without hidden driver variation every seed of a config has the same game: the batched opponents reuse
    the first world's strategies (the object :func:`feedback_strategies` gives for each seed) without looking
    them up again, and every world then plays the same object."""
    config = validate_config()
    opponents = agents.feedback.NashFeedbackBatch(config, 3)
    scenarios = [make_scenario(config, seed) for seed in (0, 1, 2)]
    for w, scenario in enumerate(scenarios):
        opponents.start(w, scenario)
    assert all(fb is feedback_strategies(sc) for fb, sc in zip(opponents.strategies, scenarios, strict=True))
    assert opponents._shared and opponents.seeds == [0, 1, 2]


@pytest.mark.slow
def test_batched_opponents_look_up_each_seed_with_driver_variation():
    """With hidden driver variation each seed's game differs: each world gets its own seed's strategies."""
    config = validate_config({"driver_lane_offset_std": 0.3})
    opponents = agents.feedback.NashFeedbackBatch(config, 2)
    scenarios = [make_scenario(config, seed) for seed in (0, 1)]
    for w, scenario in enumerate(scenarios):
        opponents.start(w, scenario)
    first, second = opponents.strategies
    assert first is not second and not opponents._shared
    assert first is feedback_strategies(scenarios[0]) and second is feedback_strategies(scenarios[1])


@pytest.mark.slow
def test_iterated_re_linearisation_converges_towards_the_re_solve():
    """``relinearise_iterations``: more iLQGames iterations per re-linearised step settle (3 and 5 agree
    to 2e-4 rad/s) and, for a vehicle displaced to 4 m of a neighbour, bring every action closer to the
    open-loop re-solve from the displaced states than the single step does (measured: 4.1e-3 rad/s
    with one iteration, 8.9e-4 with three). One iteration is the default law."""
    scenario = make_scenario(validate_config(), 0)
    default = feedback_strategies(scenario)
    one, three, five = (
        FeedbackNash(scenario.true_game, scenario.nominal_initial_states, max_yaw_rate=0.5, relinearise_iterations=n)
        for n in (1, 3, 5)
    )
    k, states = 30, default.solution.states[:, 30].copy()
    states[0] += [-7.0, 3.0, 0.0]
    game = default.game
    sub = replace(game, lane_targets=game.lane_targets[:, k:], initial_states=states)
    resolved = agents.solve_equilibrium(sub).controls[:, 0]
    np.testing.assert_array_equal(one.controls(k, states), default.controls(k, states))
    error = {n: np.abs(fb.controls(k, states) - resolved).max() for n, fb in ((1, one), (3, three), (5, five))}
    assert error[3] < 0.5 * error[1]
    assert np.abs(three.controls(k, states) - five.controls(k, states)).max() < 2e-4
    with pytest.raises(ValueError, match="relinearise_iterations must be an integer >= 1, got 0"):
        FeedbackNash(scenario.true_game, scenario.nominal_initial_states, max_yaw_rate=0.5, relinearise_iterations=0)


EXTERNAL = np.array([True, False, False, False])  # the Gymnasium env's ego
PREDICTING = {"relinearise_prediction": "constant-velocity"}  # the opt-in prediction of an external player


def _predicting(**options) -> FeedbackNash:
    """The default scenario's feedback drivers with the ego's prediction switched on."""
    scenario = make_scenario(validate_config(), 0)
    return FeedbackNash(
        scenario.true_game, scenario.nominal_initial_states, max_yaw_rate=0.5, **{**PREDICTING, **options}
    )


def test_an_external_player_on_its_plan_leaves_the_law_unchanged():
    """The ego (external) on its plan, pose and last control (the others off theirs, one close encounter
    re-linearised): the law with the ego's held-deviation prediction is the law without it (1e-12)."""
    fb = _predicting()
    rng = np.random.default_rng(5)
    steps = np.array([1, 30, 31, 100])
    states = np.stack([fb.solution.states[:, k] for k in steps])
    states[:, 1:] += rng.normal(0.0, 0.3, (4, 3, 3)) * [1.0, 1.0, 0.01]
    states[1, 2] = states[1, 0] + [5.0, -2.5, 0.0]  # close to the ego: re-linearised
    active = np.ones((4, 4), dtype=bool)
    applied = fb.solution.controls[:, steps - 1].T.copy()
    applied[:, 1:] += 0.05  # the others' applied controls are not predicted from
    held = fb.held_deviations(steps, applied, EXTERNAL)
    assert np.abs(held).max() < 1e-15
    before = (fb.relinearised_steps, fb.predicted_steps)
    plain = fb.batch_controls(steps, states, active)
    told = fb.batch_controls(steps, states, active, external=EXTERNAL, applied=applied)
    assert fb.relinearised_steps - before[0] == 2 and fb.predicted_steps == before[1]
    np.testing.assert_allclose(told, plain, rtol=0.0, atol=1e-12)
    one = fb.world_controls(30, states[1], active[1], external=EXTERNAL, applied=applied[1])
    np.testing.assert_allclose(one, plain[1], rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("prediction", ["constant-velocity", "turn-rate"])
def test_an_external_player_steering_into_a_lane_triggers_the_window_early(prediction):
    """The ego 7.5 m behind a car in the next lane (8.3 m apart now: the current-distance trigger does not
    fire), heading into that lane (0.12 rad, yaw rate 0.05 rad/s off its plan): its held-deviation rollout
    comes within the trigger's threshold, so the step is re-linearised around the prediction, and the car
    ahead answers it (its control moves), where the law without the prediction leaves it as the gains say."""
    scenario = make_scenario(validate_config(), 0)
    fb = FeedbackNash(
        scenario.true_game, scenario.nominal_initial_states, max_yaw_rate=0.5, relinearise_prediction=prediction
    )
    k = 30
    states = fb.solution.states[:, k].copy()
    dx, dy = (states[1:, :2] - states[0, :2]).T
    j = 1 + int(np.argmin(np.where((np.abs(dy) > 2.0) & (dx > 0.0), dx, np.inf)))  # the nearest car ahead, next lane
    side = np.sign(states[j, 1] - states[0, 1])
    states[0, 0] = states[j, 0] - 7.5
    states[0, 2] = 0.12 * side
    active = np.ones((1, 4), dtype=bool)
    applied = fb.solution.controls[:, k - 1].copy()[None]
    applied[0, 0] += 0.05 * side
    held = fb.held_deviations(np.array([k]), applied, EXTERNAL)
    assert not fb.closer_than_planned(np.array([k]), states[None], active)[0]
    assert fb.predicted_closer(np.array([k]), states[None], active, EXTERNAL, held)[0]
    before = fb.predicted_steps
    told = fb.batch_controls(np.array([k]), states[None], active, external=EXTERNAL, applied=applied)[0]
    plain = fb.batch_controls(np.array([k]), states[None], active)[0]
    assert fb.predicted_steps == before + 1
    assert abs(told[j] - plain[j]) > 1e-3
    quiet = FeedbackNash(
        scenario.true_game,
        scenario.nominal_initial_states,
        max_yaw_rate=0.5,
        relinearise_prediction=prediction,
        relinearise_predict=False,
    )
    np.testing.assert_array_equal(
        quiet.batch_controls(np.array([k]), states[None], active, external=EXTERNAL, applied=applied)[0], plain
    )


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("relinearise_predict", 1, "relinearise_predict must be True or False, got 1"),
        ("relinearise_tolerance", -1.0, "relinearise_tolerance must be a finite number >= 0, got -1.0"),
        ("relinearise_tolerance", "small", "relinearise_tolerance must be a number >= 0, got 'small'"),
        (
            "relinearise_prediction",
            "constant",
            "relinearise_prediction must be one of ('strategy', 'constant-velocity', 'turn-rate')",
        ),
    ],
)
def test_bad_prediction_options_are_errors(option, value, message):
    import re

    scenario = make_scenario(validate_config(), 0)
    with pytest.raises(ValueError, match=re.escape(message)):
        FeedbackNash(scenario.true_game, scenario.nominal_initial_states, max_yaw_rate=0.5, **{option: value})
    with pytest.raises(ConfigError, match=f"opponent_options.*{option}"):
        NashFeedbackAgent(scenario, 1, **{option: value})


def test_held_deviations_refuse_bad_shapes():
    fb = _predicting()
    with pytest.raises(ValueError, match=r"applied controls have shape \(1, 3\): expected \(1, 4\)"):
        fb.held_deviations(np.array([3]), np.zeros((1, 3)), EXTERNAL)
    with pytest.raises(ValueError, match=r"external must be a bool array of shape \(4,\)"):
        fb.held_deviations(np.array([3]), np.zeros((1, 4)), EXTERNAL[:2])
    assert fb.held_deviations(np.array([3]), None, EXTERNAL) is None
    assert not fb.held_deviations(np.array([0]), np.ones((1, 4)), EXTERNAL).any()  # step 0: nothing to hold


def test_the_gymnasium_env_tells_its_feedback_drivers_the_egos_controls():
    """A swerving ego in the Gymnasium env: with the prediction switched on the drivers re-linearise around
    it; by default (``"strategy"``) nothing is predicted."""
    default = feedback_strategies(make_scenario(validate_config(), 0))
    assert default.relinearise_prediction == "strategy"
    assert default.held_deviations(np.array([3]), np.ones((1, 4)), EXTERNAL) is None
    env = gym.make("gtpslam_env/Highway-v0", config={"horizon": 40, **DENSE, "opponent_options": PREDICTING})
    observation, _ = env.reset(seed=3)
    world = env.unwrapped
    ego = SwerveAt(world.scenario)
    fb = world._batch_opponents.strategies[0]
    before = fb.predicted_steps
    for k in range(40):
        observation, _, terminated, truncated, _ = env.step(ego(observation, k, world.states))
        if terminated or truncated:
            break
    env.close()
    assert fb.predicted_steps > before


@pytest.mark.parametrize("prediction", ["constant-velocity", "turn-rate"])
def test_the_compiled_prediction_is_the_numpy_prediction(prediction, monkeypatch):
    """The window's rollout with the ego held at its prediction: compiled (``WINDOW_ROLLOUT_KERNEL``, the
    ``fast`` extra) or as plain Python (``window_rollout_loop``), the NumPy loop's numbers (1e-12)."""
    from agents import feedback

    scenario = make_scenario(validate_config(), 0)
    fb = FeedbackNash(
        scenario.true_game, scenario.nominal_initial_states, max_yaw_rate=0.5, relinearise_prediction=prediction
    )
    steps = np.array([30, 31])
    states = np.stack([fb.solution.states[:, k] for k in steps])
    states[:, 0, 2] += [0.1, -0.08]
    held = np.zeros((2, 4))
    held[:, 0] = [0.05, -0.2]
    idx = np.arange(4)
    runs = []
    for kernel in (feedback.WINDOW_ROLLOUT_KERNEL, feedback.window_rollout_loop, None):
        monkeypatch.setattr(feedback, "WINDOW_ROLLOUT_KERNEL", kernel)
        runs.append(fb._window_rollout(steps, states, idx, EXTERNAL, held)[:2])
    for x, u in runs[:2]:
        np.testing.assert_allclose(x, runs[2][0], rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(u, runs[2][1], rtol=0.0, atol=1e-12)
    assert np.abs(runs[2][0][:, 0] - fb._window_rollout(steps, states, idx)[0][:, 0]).max() > 0.1  # predicted apart


def _window(fb: FeedbackNash, k: int, states: np.ndarray):
    """A window of the external-player prediction from ``states`` at step ``k``: its rollout ``(x, u)``, the
    players, its steps and which players the window's game keeps (the ego is external)."""
    idx = np.arange(fb.game.n_players)
    x, u, _, _, _, t = fb._window_rollout(np.array([k]), states[None], idx, EXTERNAL, None, hold_plan=False)
    return x, u, idx, t, ~EXTERNAL


def _feedforward(fb: FeedbackNash, x: np.ndarray, player: int, yaw: float):
    """Window gains with no feedback and a feedforward that turns ``player`` by ``yaw`` [rad/s] at every step
    (``u_k − α_k``; the window's game keeps players 1…3)."""
    from gtpslam_env.solver.lq import FeedbackGains

    steps = x.shape[2] - 1
    alpha = np.zeros((1, steps, 3))
    alpha[:, :, player - 1] = -yaw
    return FeedbackGains(
        P=np.zeros((1, steps, 3, 9)),
        Z=None,
        alpha=alpha,
        zeta=None,
        regularised=(),
        mu=(),
        max_condition=1.0,
        wall_time=0.0,
    )


def _backtracking_law():
    """The default scenario's feedback law with the ego's prediction and the step-size rule on."""
    scenario = make_scenario(validate_config(), 0)
    law = FeedbackNash(
        scenario.true_game,
        scenario.nominal_initial_states,
        max_yaw_rate=0.5,
        road=scenario.road,
        relinearise_step="backtrack",
        **PREDICTING,
    )
    return scenario, law


def test_the_step_size_rule_keeps_a_dodging_car_on_the_road_and_never_raises_the_window_cost():
    """``relinearise_step="backtrack"`` on constructed windows. A feedforward that turns a car 0.6 m from the
    road's edge towards it takes it off the road in the window: the rule halves it until the car stays on, and
    the step twice as long would not. One that turns a car hard away from its lane raises the window's cost: the
    rule cuts it to where it does not, and no further than needed. One that changes nothing is taken whole."""
    scenario, fb = _backtracking_law()
    k = 30

    def check(states, yaw):
        """The rule's step size for a feedforward turning vehicle 1 by ``yaw``; its window meets both tests and,
        cut, the step twice as long fails one."""
        x, u, idx, t, keep = _window(fb, k, states)
        gains = _feedforward(fb, x, 1, yaw)
        eps = fb._step_sizes(x, u, gains, keep, idx, t, True)[0]
        base_cost = fb.window_costs(x, u, idx, t)[0, keep].sum()
        base_off = fb.off_road_steps(x)[0, keep]

        def passes(e):
            xs, us = fb._stepped_rollout(x, u, gains.P, e * gains.alpha, keep, idx)
            cost = fb.window_costs(xs, us, idx, t)[0, keep].sum()
            return cost <= base_cost * (1.0 + 1e-12) and np.all(fb.off_road_steps(xs)[0, keep] <= base_off)

        assert passes(eps)
        if 0.0 < eps < 1.0:
            assert not passes(2.0 * eps)
        return eps, passes(1.0), fb.off_road_steps(fb._stepped_rollout(x, u, gains.P, gains.alpha, keep, idx)[0])

    states = fb.solution.states[:, k].copy()
    states[1, 1] = scenario.road_edges[0] + 0.6  # vehicle 1 in the edge lane, 0.6 m from the edge
    before = fb.backtracked_steps
    eps, whole, off = check(states, -0.05)
    assert off[0, 1] > 0 and not whole  # the whole step leaves the road
    assert eps < 1.0 and fb.backtracked_steps == before + 1
    states[1, 1] = 0.0  # on its lane
    eps, whole, _ = check(states, 0.3)
    assert eps < 1.0 and not whole  # turning hard away from its lane costs more than it saves
    assert check(states, 0.0)[0] == 1.0


def test_the_step_size_rule_changes_nothing_when_nobody_deviates_and_one_world_is_the_batch():
    """With ``relinearise_step="backtrack"`` the law at the nominal is the nominal's controls, and one world's law
    (the env's path) is the batched law of that world; the default rule is ``"full"``."""
    import inspect

    assert inspect.signature(FeedbackNash).parameters["relinearise_step"].default == "full"
    _, fb = _backtracking_law()
    steps = np.array([5, 30])
    states = np.stack([fb.solution.states[:, k] for k in steps])
    active = np.ones((2, 4), dtype=bool)
    applied = fb.solution.controls[:, steps - 1].T.copy()
    np.testing.assert_allclose(
        fb.batch_controls(steps, states, active, external=EXTERNAL, applied=applied),
        fb.solution.controls[:, steps].T,
        rtol=0.0,
        atol=1e-12,
    )
    states[1, 0] = states[1, 1] + [-4.0, 2.0, -0.1]  # the ego cutting at vehicle 1: the window fires
    applied[1, 0] -= 0.1
    batch = fb.batch_controls(steps, states, active, external=EXTERNAL, applied=applied)
    one = fb.world_controls(30, states[1], active[1], external=EXTERNAL, applied=applied[1])
    np.testing.assert_allclose(one, batch[1], rtol=0.0, atol=1e-12)


def test_a_bad_step_size_rule_is_named():
    scenario = make_scenario(validate_config(), 0)
    message = "relinearise_step must be one of ('full', 'backtrack'), got 'half'"
    with pytest.raises(ValueError, match=re.escape(message)):
        FeedbackNash(scenario.true_game, scenario.nominal_initial_states, max_yaw_rate=0.5, relinearise_step="half")
    with pytest.raises(ConfigError, match="opponent_options.*relinearise_step"):
        NashFeedbackAgent(scenario, 1, relinearise_step="half")


def test_the_window_cost_is_the_games_stage_cost_summed_over_the_window():
    """:meth:`FeedbackNash.window_costs` of the nominal window from step 30 is each player's
    :func:`gtpslam_env.game.stage_costs` of its states and controls, summed over the window's steps."""
    from gtpslam_env.game import stage_costs

    scenario = make_scenario(validate_config(), 0)
    fb = FeedbackNash(scenario.true_game, scenario.nominal_initial_states, max_yaw_rate=0.5)
    k = 30
    x, u, idx, t, _ = _window(fb, k, fb.solution.states[:, k].copy())
    expected = sum(stage_costs(x[0, :, j + 1], u[0, :, j], int(t[0, j + 1]), fb.game) for j in range(u.shape[2]))
    np.testing.assert_allclose(fb.window_costs(x, u, idx, t)[0], expected, rtol=1e-12)


def test_a_batch_of_re_linearised_worlds_is_corrected_per_world_and_a_non_finite_one_is_named(monkeypatch):
    """Several worlds' windows in one group: each world's controls move by its own correction (what it gets
    re-linearised alone), and a non-finite correction raises naming that world's seed and step."""
    strategies = feedback_strategies(make_scenario(validate_config(), 0))
    k = np.array([30, 30, 30])
    states = np.repeat(strategies.solution.states[:, 30][None], 3, axis=0)
    states[0, 0] += [-5.0, 2.5, 0.0]
    states[2, 0] += [4.0, -2.5, 0.0]
    active = np.ones((3, strategies.game.n_players), dtype=bool)
    together = np.zeros((3, strategies.game.n_players))
    strategies._relinearise(together, np.arange(3), k, states, active, [10, 11, 12])
    for w in range(3):
        alone = np.zeros((1, strategies.game.n_players))
        strategies._relinearise(alone, np.array([0]), k[[w]], states[[w]], active[[w]], [10 + w])
        np.testing.assert_allclose(together[w], alone[0], rtol=0, atol=1e-12)
    assert np.abs(together[0]).max() > 1e-3 and np.abs(together[2]).max() > 1e-3
    window_alphas = strategies._window_alphas

    def poisoned(steps, *args, **kwargs):
        alpha = window_alphas(steps, *args, **kwargs)
        if args[0] is not None:  # the fresh windows, not the nominal ones
            alpha[1, 0] = np.nan
        return alpha

    monkeypatch.setattr(strategies, "_window_alphas", poisoned)
    with pytest.raises(FeedbackNashError, match="seed 11, step 30: the re-linearised step gave a non-finite"):
        strategies._relinearise(np.zeros((3, strategies.game.n_players)), np.arange(3), k, states, active, [10, 11, 12])


@pytest.mark.parametrize("overrides", [{}, {"driver_lane_offset_std": 0.3}], ids=["seed-free", "driver-variation"])
def test_starting_many_worlds_from_a_draw_is_starting_each(overrides, monkeypatch):
    """``start_worlds(worlds, factory.draw(seeds))`` leaves the batched opponents as ``start(w, scenario)`` of each
    world in turn does (the same strategies objects, seeds, counts and sharing), and looks strategies up only where
    ``start`` would (without driver variation: once; with it: every seed's own scenario)."""
    from gtpslam_env.scenario import ScenarioFactory

    config = validate_config(overrides)
    looked_up = []

    class Strategies:  # what _lookup returns: the reuse guard reads its game (solved from the nominal starts)
        def __init__(self, scenario):
            self.game = replace(scenario.true_game, initial_states=scenario.nominal_initial_states)
            self.scenario = scenario
            looked_up.append(self)

    monkeypatch.setattr(agents.feedback.NashFeedbackBatch, "_lookup", lambda self, sc: Strategies(sc))
    monkeypatch.setattr(agents.feedback.NashFeedbackBatch, "_warm_kernels", lambda self, fb, sc: None)
    factory = ScenarioFactory(config)
    seeds = list(range(40, 52))
    worlds = [3, 0, 5, 1, 2, 4, 7, 6, 9, 8, 11, 10]
    one, many = (agents.feedback.NashFeedbackBatch(config, 12) for _ in range(2))
    for w, seed in zip(worlds, seeds, strict=True):
        one.start(w, make_scenario(config, seed))
    by_one = list(looked_up)
    looked_up.clear()
    many.start_worlds(worlds, factory.draw(seeds))
    assert len(looked_up) == len(by_one) == (1 if not overrides else len(seeds))
    for a, b in zip(looked_up, by_one, strict=True):
        assert a.scenario.seed == b.scenario.seed
        np.testing.assert_array_equal(a.game.lane_targets, b.game.lane_targets)
    assert many.seeds == one.seeds and many._shared == one._shared == (not overrides)
    assert sorted(many._counts.values()) == sorted(one._counts.values())
    index = {id(fb): i for i, fb in enumerate(looked_up)}
    assert [index[id(fb)] for fb in many.strategies] == [
        {id(fb): i for i, fb in enumerate(by_one)}[id(fb)] for fb in one.strategies
    ]
    many.start_worlds(worlds[:2], factory.draw(seeds[:2]))  # a second reset of some worlds: the counts follow
    assert sum(many._counts.values()) == 12
    with pytest.raises(ValueError, match="one seed per world"):
        many.start_worlds([0, 1], factory.draw(seeds[:3]))
