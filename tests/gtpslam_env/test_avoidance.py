"""The avoidance measure (``gtpslam scenario NAME --aggressive KIND``): its arithmetic, one played
episode, its errors and the command's table."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gtpslam_env import avoidance
from gtpslam_env.avoidance import AggressiveEpisode, AvoidanceResult
from gtpslam_env.cli import main
from gtpslam_env.config import ConfigError


def episodes(opponent: str, collided: list[bool]) -> tuple[AggressiveEpisode, ...]:
    return tuple(AggressiveEpisode(s, opponent, c, c, False, 3.0 if c else 8.0, 1, 50) for s, c in enumerate(collided))


def test_the_fraction_avoided_is_one_minus_the_ratio_of_collisions():
    result = AvoidanceResult(
        "overtaking",
        "cut-in",
        "feedback",
        {
            "feedback": episodes("feedback", [True] + [False] * 9),
            "open-loop": episodes("open-loop", [True] * 5 + [False] * 5),
        },
    )
    assert result.collisions("feedback") == 1 and result.collisions("open-loop") == 5
    assert result.avoided == pytest.approx(0.8)
    row = result.summary()
    assert row["seeds"] == 10 and row["collisions_replay"] == 5 and row["ego_gap_default"] == 8.0
    line = avoidance.format_table([row]).splitlines()[-1].split()
    assert line[:4] == ["overtaking", "cut-in", "10", "10"] and line[-3:] == ["80", "%", "0.00"]  # brake: 0


def test_no_replay_collision_leaves_the_fraction_undefined():
    result = AvoidanceResult(
        "highway",
        "tailgate",
        "feedback",
        {"feedback": episodes("a", [False]), "open-loop": episodes("b", [False])},
    )
    assert math.isnan(result.avoided)
    assert avoidance.format_table([result.summary()]).splitlines()[-1].split()[-2] == "n/a"


def test_a_played_episode_reports_the_egos_target_and_gap():
    """A cheap world: the merge road with lane-keeping opponents, which never give way."""
    ep = avoidance.play_aggressive("merge", "cut-in", "lane-keeping", 0, config={"horizon": 40})
    assert ep.opponent == "lane-keeping" and 0 < ep.steps <= 40
    assert ep.ego_gap > 0.0 and (ep.target is None or 1 <= ep.target < 8)
    assert ep.ego_collided <= ep.collided


def test_the_replay_is_not_given_the_default_opponents_options(monkeypatch):
    """``opponent_options`` configure the default opponents (e.g. the feedback drivers' prediction); the replay
    (``open-loop``), which takes none of them, is played with the rest of the config."""
    played = []

    def fake(scenario, aggressive, opponent, seed, config=None, ego_options=None):
        played.append((opponent, dict(config or {})))
        return AggressiveEpisode(seed, opponent, False, False, False, 8.0, 1, 50)

    monkeypatch.setattr(avoidance, "play_aggressive", fake)
    options = {"relinearise_prediction": "constant-velocity", "relinearise_step": "backtrack"}
    config = {"longitudinal": "acceleration", "opponent_options": options}
    avoidance.measure_avoidance("merge", "cut-in", 1, config=config)
    assert played == [
        ("feedback", config),
        ("open-loop", {"longitudinal": "acceleration"}),
    ]


def test_bad_names_are_config_errors():
    with pytest.raises(ConfigError, match="'swerve'.*'cut-in', 'tailgate'"):
        avoidance.measure_avoidance("merge", "swerve", 1)
    with pytest.raises(ConfigError, match="roundabout"):
        avoidance.measure_avoidance("roundabout", "cut-in", 1)
    with pytest.raises(ConfigError, match="replay itself"):
        avoidance.measure_avoidance("merge", "cut-in", 1, config={"opponent": "open-loop"})


def test_the_command_rejects_options_that_do_not_apply(capsys):
    assert main(["scenario", "merge", "--aggressive", "cut-in", "--drivers", "feedback"]) == 2
    assert "--drivers" in capsys.readouterr().err
    assert main(["scenario", "merge", "--longitudinal", "acceleration"]) == 2
    assert "--longitudinal needs --aggressive" in capsys.readouterr().err
    assert main(["scenario", "merge", "--aggressive", "cut-in", "--known-ego", "--longitudinal", "acceleration"]) == 2
    assert "--longitudinal does not apply with --known-ego" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "longitudinal"), [("overtaking", "constant"), ("merge", "constant"), ("merge", "acceleration")]
)
def test_an_ego_playing_its_equilibrium_share_meets_opponents_that_play_the_equilibrium(name, longitudinal):
    """No start perturbation, no process noise: with the ego on its own feedback share, the default
    opponents drive the nominal equilibrium (the played states equal it while each vehicle drives, to
    float32 actions: measured < 1e-3 m) and that equilibrium passes the unilateral-deviation check."""
    import gymnasium as gym

    from agents.feedback import NashFeedbackAgent
    from agents.nash import SPEED_CHANNEL_LM_ITERATIONS
    from gtpslam_env.scenarios import SCENARIOS
    from gtpslam_env.solver import LMOptions, nash_gap

    quiet = {"initial_state_std": [0.0, 0.0, 0.0], "process_noise_std": [0.0, 0.0, 0.0], "longitudinal": longitudinal}
    env = gym.make(SCENARIOS[name].gym_id, config=quiet)
    observation, _ = env.reset(seed=0)
    world = env.unwrapped
    ego = NashFeedbackAgent(world.scenario, 0)
    done, k = False, 0
    while not done:
        observation, _, terminated, truncated, _ = env.step(ego(observation, k, world.states))
        done, k = terminated or truncated, k + 1
    log = world.episode_log
    env.close()
    assert not log.ended_early.any()
    eq = ego.strategies.solution
    for i, last in enumerate(log.finish_steps):
        gap = np.hypot(*(log.states[i, : last + 1, :2] - eq.states[i, : last + 1, :2]).T)
        assert gap.max() < 0.01, (i, gap.max())
    options = LMOptions(max_iterations=SPEED_CHANNEL_LM_ITERATIONS) if longitudinal == "acceleration" else None
    assert nash_gap(eq, ego.strategies.game, lm_options=options).passed


@pytest.fixture(scope="module")
def overtaking_cut_in():
    """Seeds 0-2 of overtaking with the cut-in ego, against the default opponents and the replay."""
    return avoidance.measure_avoidance("overtaking", "cut-in", 3)


@pytest.mark.slow
def test_the_cut_in_ego_is_aggressive_enough_to_collide_with_the_replay(overtaking_cut_in):
    """The replay is blind to the ego, so every cut-in that lands on a car hits it (measured 5 of 6 seeds)."""
    row = overtaking_cut_in.summary()
    assert row["targeted"] == 3
    assert row["collisions_replay"] >= 2


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="issue #18 item 2 is open: at constant speed (this test's world) the default feedback drivers collide "
    "with the overtaking cut-in on 6 of 6 seeds (the edge-lane car has no room and cannot brake), and so do the "
    "drivers with the opt-in prediction of the ego (opponent_options relinearise_prediction='constant-velocity'). "
    "With the speed channel and the prediction they avoid 79-100 % of the replay's collisions on seeds 0-14, but "
    "by leaving the road: a car is off the road on 14-15 of 15 overtaking seeds, against none with the replay "
    "(docs/environments/scenarios.md#the-speed-channel)",
)
def test_the_default_opponents_avoid_most_of_the_replays_collisions(overtaking_cut_in):
    assert overtaking_cut_in.avoided >= 0.8


def _response(seed: int, longitudinal: str, collided: bool) -> avoidance.KnownEgoResponse:
    return avoidance.KnownEgoResponse(
        seed, longitudinal, collided, collided, 2.5 if collided else 6.0, True, 4, (22.0, 31.5), 2.4
    )


def test_the_known_ego_table_counts_each_models_collisions():
    result = {
        "replay": episodes("open-loop", [True, True, False]),
        "constant": tuple(_response(s, "constant", c) for s, c in enumerate([True, True, False])),
        "acceleration": tuple(_response(s, "acceleration", c) for s, c in enumerate([False, True, False])),
    }
    lines = avoidance.format_known_ego("overtaking", "cut-in", result).splitlines()
    assert len(lines) == 2 + 3 + 1
    assert lines[2].split()[:6] == ["overtaking", "cut-in", "0", "hit", "hit", "2.50"]
    assert lines[2].split()[6:8] == ["-", "6.00"]
    assert lines[-1].split() == ["overtaking", "cut-in", "all", "2", "2", "1"]


@pytest.mark.slow
def test_a_known_ego_response_on_a_short_episode():
    """The merge road cut to 30 steps: the drivers answer the replay's ego without the world's noise."""
    config = {"horizon": 30}
    for longitudinal in ("constant", "acceleration"):
        r = avoidance.known_ego_response("merge", "tailgate", 0, longitudinal, config, max_rounds=3)
        assert r.longitudinal == longitudinal and 1 <= r.rounds <= 3 and r.ego_gap > 0.0
        assert r.speed_range[0] <= r.speed_range[1]
        assert (r.max_braking == 0.0) == (longitudinal == "constant")
    with pytest.raises(ConfigError, match="longitudinal 'brake' is unknown"):
        avoidance.known_ego_response("merge", "tailgate", 0, "brake", config)


def test_known_ego_needs_an_aggressive_ego(capsys):
    assert main(["scenario", "merge", "--known-ego"]) == 2
    assert "--known-ego needs --aggressive" in capsys.readouterr().err


@pytest.mark.slow
def test_with_the_speed_channel_the_game_answers_a_known_cut_in():
    """Overtaking seed 1: the replay's cut-in ego, held fixed and known, is still hit at constant speeds
    and not with the speed channel (docs/environments/scenarios.md, the speed channel)."""
    played = avoidance._play_log("overtaking", "cut-in", avoidance.REPLAY, 1, None)
    constant = avoidance.known_ego_response("overtaking", "cut-in", 1, "constant", replay=played)
    channel = avoidance.known_ego_response("overtaking", "cut-in", 1, "acceleration", replay=played)
    assert constant.converged and constant.ego_collided
    assert channel.converged and not channel.collided and channel.ego_gap > 6.0
    assert 0.0 < channel.max_braking < 3.5  # within comfortable braking


@pytest.mark.slow
def test_with_the_road_barrier_the_predicting_drivers_stay_on_the_road_and_iterated_they_let_the_cut_in_by():
    """Overtaking cut-in seed 4, speed channel, the ego's prediction and the road barrier
    (docs/environments/scenarios.md, "The road barrier"): the one-step window keeps every car on the road but the
    edge-lane car brakes into the ego; iterating the window (3 iterations) lets it pass, no car off the road. Before
    the barrier was relaxed below δ, six cars left the road on seed 1 of this episode's kind."""
    from gtpslam_env.scenarios import ROAD_BARRIER

    prediction = {"relinearise_prediction": "constant-velocity"}
    config = {"longitudinal": "acceleration", **ROAD_BARRIER, "opponent_options": prediction}
    one_step = avoidance.play_aggressive("overtaking", "cut-in", "feedback", 4, config)
    assert one_step.target == 3 and one_step.collided and not one_step.off_road
    iterated = {**config, "opponent_options": {**prediction, "relinearise_iterations": 3}}
    passed = avoidance.play_aggressive("overtaking", "cut-in", "feedback", 4, iterated)
    assert not passed.collided and not passed.off_road and passed.ego_gap > 3.0
