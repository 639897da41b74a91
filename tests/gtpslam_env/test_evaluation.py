"""gtpslam_env.evaluation: closed-loop evaluation of an ego policy on fixed, separate seeds."""

from __future__ import annotations

import numpy as np
import pytest

from gtpslam_env.evaluation import (
    BUILTIN_POLICIES,
    EVALUATION_SEED,
    METRICS,
    EvaluationError,
    evaluate,
    evaluation_seeds,
    load_policy,
    make_env,
    run_episode,
    summary_table,
    write_outputs,
)
from gtpslam_env.scenarios import names

# short episodes among scripted opponents: no equilibrium to solve
FAST = {"opponent": "lane-keeping", "horizon": 25}


def test_builtin_and_factory_policies_load_and_drive():
    lane = evaluate("lane-keeping", episodes=3, config=FAST)
    assert [e.seed for e in lane.episodes] == [EVALUATION_SEED, EVALUATION_SEED + 1, EVALUATION_SEED + 2]
    assert all(e.finished and not e.collision and not e.off_road and e.steps == 25 for e in lane.episodes)
    assert all(0.9 < e.progress < 1.1 and 3.0 < e.smallest_gap < 30.0 for e in lane.episodes)
    # the same class through module:callable drives the same episodes
    factory = evaluate("agents.scripted:LaneKeepingAgent", episodes=3, config=FAST)
    assert factory.episodes == lane.episodes
    random = evaluate("random", episodes=3, config={**FAST, "horizon": 166})
    assert all(not e.finished and e.off_road for e in random.episodes)  # random yaw rates leave the road
    assert np.mean([e.episode_return for e in random.episodes]) < np.mean([e.episode_return for e in lane.episodes])


@pytest.mark.slow
def test_nash_is_the_egos_feedback_equilibrium_share():
    result = evaluate("nash", episodes=2, config={"horizon": 60})
    assert all(e.finished and not e.collision for e in result.episodes)


def test_intervals_contain_the_point_estimate_and_rates_are_shares():
    result = evaluate("random", episodes=6, config={**FAST, "horizon": 60})
    row = result.summary_row()
    assert row["episodes"] == 6 and row["episodes_per_s"] > 0 and row["steps_per_s"] > 0
    for name, attr, _ in METRICS:
        assert row[f"{name}_low"] <= row[name] <= row[f"{name}_high"], name
        values = [float(getattr(e, attr)) for e in result.episodes]
        assert row[name] == pytest.approx(np.mean(values)), name
    assert row["off_road_rate"] == np.mean([e.off_road for e in result.episodes])
    table = summary_table([result])
    assert "| random | highway | 6 |" in table and "finish rate" in table


def test_fixed_seeds_reproduce_and_the_seed_moves_them():
    first = evaluate("random", episodes=3, config=FAST)
    again = evaluate("random", episodes=3, config=FAST)
    assert first.episodes == again.episodes
    other = evaluate("random", episodes=3, seed=7, config=FAST)
    assert [e.seed for e in other.episodes] == [7, 8, 9] and other.episodes != first.episodes
    assert evaluation_seeds(2) == [2**31, 2**31 + 1]
    with pytest.raises(EvaluationError, match="episodes = 0"):
        evaluation_seeds(0)


@pytest.mark.parametrize("scenario", names())
def test_every_scenario_can_be_evaluated(scenario):
    result = evaluate("lane-keeping", scenario=scenario, episodes=1, config={"opponent": "lane-keeping", "horizon": 8})
    assert result.scenario == scenario and result.episodes[0].steps <= 8


def test_estimate_observation_mode_passes_through():
    from tests.helpers import register_dead_reckoning_online

    name = register_dead_reckoning_online()
    config = {**FAST, "ego_observation": "estimate", "online_estimator": name}
    result = evaluate("lane-keeping", episodes=1, config=config)
    assert result.config["ego_observation"] == "estimate" and result.episodes[0].steps >= 1


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("nash-planer", "not a built-in policy \\(random, lane-keeping, nash, nash-planner\\)"),
        ("no_such_module_xyz:policy", "'no_such_module_xyz:policy' does not load: cannot import module"),
        ("tests.helpers:no_such_policy", "has no attribute 'no_such_policy'"),
        ("tests.helpers:NOT_CALLABLE", "is a int, not callable"),
        ("tests.helpers:register_dead_reckoning_online", "factory\\(scenario, agent_index\\)"),
        ("missing/model.zip", "'missing/model.zip' does not load: no such file"),
        ("", "non-empty string"),
    ],
)
def test_a_spec_that_does_not_load_is_named(spec, match):
    with pytest.raises(EvaluationError, match=match):
        load_policy(spec)


def test_a_file_that_is_not_a_model_is_named(tmp_path):
    path = tmp_path / "model.zip"
    path.write_text("not a zip")
    with pytest.raises(EvaluationError, match="model.zip' does not load: not a Stable-Baselines3 model file"):
        load_policy(str(path))


def test_bad_actions_name_the_policy_and_the_step():
    with pytest.raises(EvaluationError, match=r"two_entry_policy' returned an action of shape \(2,\) at step 0"):
        evaluate("tests.helpers:two_entry_policy", episodes=1, config=FAST)
    with pytest.raises(EvaluationError, match=rf"nan_at_step_3_policy' returned \[nan\] at step 3 .*seed {2**31}"):
        evaluate("tests.helpers:nan_at_step_3_policy", episodes=1, config=FAST)


def test_outputs_are_written_whole_and_an_interrupted_evaluation_writes_nothing(tmp_path):
    result = evaluate("lane-keeping", episodes=2, config=FAST)
    paths = write_outputs(result, tmp_path / "out", command="gtpslam evaluate lane-keeping")
    assert [p.name for p in paths] == ["episodes.csv", "summary.csv", "summary.md"]
    lines = (tmp_path / "out" / "episodes.csv").read_text().splitlines()
    assert lines[0].startswith("seed,steps,finished") and len(lines) == 3
    summary = (tmp_path / "out" / "summary.md").read_text()
    assert "gtpslam evaluate lane-keeping" in summary and "episodes/s" in summary
    before = {p.name: p.read_bytes() for p in paths}
    from gtpslam_env.cli import main

    # the second episode (odd seed) is interrupted: nothing of this run is written
    with pytest.raises(KeyboardInterrupt):
        main(["evaluate", "tests.helpers:interrupted_policy", "--episodes", "3", "--seed", "0",
              "--config", '{"opponent": "lane-keeping", "horizon": 25}', "--out", str(tmp_path / "out")])  # fmt: skip
    assert {p.name: p.read_bytes() for p in paths} == before
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(before)  # no temporary files left


def test_cli_prints_the_table_and_the_speed_and_names_bad_specs(tmp_path, capsys):
    from gtpslam_env.cli import main

    config = '{"opponent": "lane-keeping", "horizon": 25}'
    code = main(["evaluate", "lane-keeping", "--episodes", "2", "--config", config, "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0 and "episodes/s" in out and "| lane-keeping | highway | 2 | 100% [100%, 100%]" in out
    assert (tmp_path / "summary.csv").read_text().startswith("policy,scenario,episodes,finish_rate")
    assert main(["evaluate", "nash-planer", "--episodes", "1", "--out", str(tmp_path / "x")]) == 2
    assert "random, lane-keeping, nash, nash-planner" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    assert set(BUILTIN_POLICIES) == {"random", "lane-keeping", "nash", "nash-planner"}


def test_cli_evaluates_a_task_on_its_scenario_and_names_a_contradiction(tmp_path, capsys):
    from gtpslam_env.cli import main

    code = main(["evaluate", "lane-keeping", "--task", "merge-in", "--episodes", "2", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0 and "| lane-keeping | merge (task merge-in) | 2 | 0% [0%, 0%] | 100% [100%, 100%]" in out
    args = ["evaluate", "lane-keeping", "--task", "merge-in", "--scenario", "overtaking", "--episodes", "1"]
    assert main([*args, "--out", str(tmp_path / "x")]) == 2
    assert "'merge-in' is a task of scenario 'merge'" in capsys.readouterr().err


def test_progress_is_measured_along_the_ring():
    # regression: progress was x_end − x_0, about 0.06 for a finished lap of the ring
    policy = load_policy("lane-keeping")
    env = make_env(policy, "ring", {"horizon": 40, "opponent": "lane-keeping"})
    result = run_episode(env, policy, 5)
    assert result.finished and 0.95 < result.progress < 1.1
