"""``examples/rllib_ppo.py``: RLlib multi-agent PPO with one shared policy through ``ParallelPettingZooEnv``.

The training run needs the ``rllib`` extra (it is skipped without it); the argument checks and the
self-play evaluation need only the package.
"""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from gtpslam_env.config import horizon, validate_config
from gtpslam_env.evaluation import EVALUATION_SEED
from tests.helpers import load_example

FLAT = {"observation": "flat"}


@pytest.mark.slow
def test_one_tiny_iteration_trains_evaluates_and_writes_the_tables(tmp_path, capsys):
    pytest.importorskip("ray.rllib")
    rllib_ppo = load_example("rllib_ppo")
    out = tmp_path / "rllib"
    argv = ["--iterations", "1", "--workers", "1", "--train-batch-size", "200", "--minibatch-size", "100"]
    argv += ["--epochs", "1", "--eval-episodes", "1", "--out", str(out)]
    result = rllib_ppo.main(argv)

    (it,) = result["iterations"]
    assert it.iteration == 1 and it.env_steps >= 200 and it.agent_steps > it.env_steps  # four vehicles per env step
    assert it.env_steps_per_s > 0 and math.isfinite(it.episode_return_mean)
    assert it.agent_return_mean == pytest.approx(it.episode_return_mean / 4)
    printed = capsys.readouterr().out
    assert "iteration   1: env steps" in printed and "env steps/s" in printed and "self-play evaluation" in printed

    # self-play: every vehicle of the evaluation episode (the protocol's first seed) driven by the policy
    assert [(r.seed, r.agent) for r in result["self_play"]] == [(EVALUATION_SEED, f"vehicle_{i}") for i in range(4)]
    steps = horizon(validate_config(FLAT))
    assert all(1 <= r.steps <= steps for r in result["self_play"])
    assert all(r.finished == (r.steps == steps and not (r.collision or r.off_road)) for r in result["self_play"])
    assert 0.0 <= result["summary"]["finish_rate"][0] <= 1.0
    ego, lane_keeping = result["ego"]
    assert ego.seeds == lane_keeping.seeds == (EVALUATION_SEED,)
    assert lane_keeping.episodes[0].finished  # the reference drives the same episode to the end

    with open(out / "training.csv", newline="") as fh:
        (row,) = list(csv.DictReader(fh))
    assert int(row["env_steps"]) == it.env_steps
    with open(out / "evaluation.csv", newline="") as fh:
        assert [r["agent"] for r in csv.DictReader(fh)] == [f"vehicle_{i}" for i in range(4)]
    text = (out / "results.md").read_text()
    assert "python examples/rllib_ppo.py --iterations 1 --workers 1" in text
    assert "| rllib-ppo (shared) | highway | 1 |" in text and "| lane-keeping | highway | 1 |" in text


@pytest.mark.slow
def test_the_greedy_policy_is_deterministic_and_inside_the_bound():
    pytest.importorskip("ray.rllib")
    import gtpslam_env

    rllib_ppo = load_example("rllib_ppo")
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    env = gtpslam_env.parallel_env(config=FLAT)
    observations, _ = env.reset(seed=0)
    space = env.action_space("vehicle_0")
    spec = RLModuleSpec(
        module_class=DefaultPPOTorchRLModule, observation_space=env.observation_space("vehicle_0"), action_space=space
    )
    act = rllib_ppo.greedy_policy(spec.build(), space)
    actions = [act(observations[agent]) for agent in env.possible_agents]
    assert all(a.shape == (1,) and a.dtype == np.float32 and space.contains(a) for a in actions)
    np.testing.assert_array_equal(act(observations["vehicle_0"]), actions[0])


def test_self_play_evaluation_counts_each_vehicle_ending():
    import gtpslam_env
    from agents import LaneKeepingAgent

    rllib_ppo = load_example("rllib_ppo")
    env = gtpslam_env.parallel_env(config=FLAT)
    env.reset(seed=0)
    lane_keeping = LaneKeepingAgent(env.scenario, 0)  # reads its lane target off each vehicle's own observation
    seeds = [EVALUATION_SEED, EVALUATION_SEED + 1]
    steps = horizon(validate_config(FLAT))
    kept = rllib_ppo.evaluate_self_play(lambda observation: lane_keeping(observation, 0), FLAT, seeds)
    assert [(r.seed, r.agent) for r in kept] == [(s, f"vehicle_{i}") for s in seeds for i in range(4)]
    assert all(r.finished and r.steps == steps and not (r.collision or r.off_road) for r in kept)
    swerve = rllib_ppo.evaluate_self_play(lambda observation: np.full(1, 0.5, np.float32), FLAT, seeds[:1])
    assert all(not r.finished and r.off_road and r.steps < steps for r in swerve)
    assert all(r.episode_return < k.episode_return for r, k in zip(swerve, kept, strict=False))
    summary = rllib_ppo.self_play_summary(kept[4:] + swerve)  # two episodes (seeds differ)
    assert summary["finish_rate"][0] == pytest.approx(0.5)  # one episode of each: the mean over episodes
    assert summary["finish_rate"][1] <= 0.5 <= summary["finish_rate"][2]
    assert summary["off_road_rate"][0] == pytest.approx(0.5) and summary["collision_rate"][0] == 0.0


@pytest.mark.parametrize(
    "argv",
    [
        ["--iterations", "0"],
        ["--workers", "-1"],
        ["--train-batch-size", "0"],
        ["--eval-episodes", "0"],
        ["--lr", "nan"],
        ["--gamma", "1.5"],
        ["--scenario", "autobahn"],
    ],
)
def test_bad_arguments_are_named(argv, capsys):
    rllib_ppo = load_example("rllib_ppo")
    with pytest.raises(SystemExit):
        rllib_ppo.parse_args(argv)
    err = capsys.readouterr().err
    assert argv[0] in err and argv[1] in err  # the option and the value
