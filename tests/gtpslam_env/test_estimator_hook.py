"""config["estimator"]: at the episode's last step, info carries the estimator's metrics."""

import numpy as np
import pytest

import agents
import estimators
import gtpslam_env
from gtpslam_env import ConfigError
from tests.helpers import measured


@pytest.mark.regression
@pytest.mark.slow
def test_parallel_env_reports_the_estimator_metrics_at_the_end():
    """Seed 1, σ = 0.2, Nash drivers: all 20 landmarks measured; the RMSEs within 25 % of those measured."""
    env = gtpslam_env.parallel_env(config={"estimator": "potential", "noise_std": 0.2})
    obs, infos = env.reset(seed=1)
    assert all("estimator" not in info for info in infos.values())
    drivers = {a: agents.NashAgent(env.scenario, i) for i, a in enumerate(env.possible_agents)}
    last = None
    while env.agents:
        obs, _, _, _, infos = env.step({a: drivers[a](obs[a]) for a in env.agents})
        if env.agents:
            assert all("estimator" not in info for info in infos.values())
        last = infos
    assert set(last) == set(env.possible_agents)
    metrics = last["vehicle_2"]["estimator"]
    position, landmark = measured("estimator_hook.parallel.potential_rmse", [metrics["position"], metrics["landmark"]])
    assert metrics["position"] < 1.25 * position and metrics["landmark"] < 1.25 * landmark
    assert metrics["landmarks_measured"] == 20
    assert all(info["estimator"] == metrics for info in last.values())


@pytest.mark.regression
@pytest.mark.slow
def test_gymnasium_env_reports_the_estimator_metrics_at_the_end():
    """Seed 0, the ego on its Nash plan, "open-loop" opponents: bundle adjustment's RMSEs within 25 % of
    those measured."""
    import gymnasium as gym

    env = gym.make("gtpslam_env/Highway-v0", config={"estimator": "bundle-adjustment", "opponent": "open-loop"})
    env.reset(seed=0)
    plan = agents.NashPlan(env.unwrapped.scenario.true_game)
    k, done, info = 0, False, {}
    while not done:
        _, _, terminated, truncated, info = env.step(np.array([plan.control(0, k)], dtype=np.float32))
        done, k = terminated or truncated, k + 1
    m = info["estimator"]
    position, landmark = measured("estimator_hook.gymnasium.bundle_adjustment_rmse", [m["position"], m["landmark"]])
    assert m["position"] < 1.25 * position and m["landmark"] < 1.25 * landmark
    env.close()


def test_unknown_estimator_is_refused_up_front():
    with pytest.raises(ConfigError, match="gtp-slamm"):
        env = gtpslam_env.parallel_env(config={"estimator": "gtp-slamm"})
        env.reset(seed=0)


def test_an_oracle_runs_at_the_end_and_says_it_read_the_truth():
    """config["estimator"] = "oracle-objectives": handed the log's oracle problem (estimators.run)."""
    config = {"estimator": "oracle-objectives", "horizon": 8, "driver_lane_offset_std": 0.3}
    env = gtpslam_env.parallel_env(config=config)
    obs, _ = env.reset(seed=1)
    drivers = {a: agents.NashAgent(env.scenario, i) for i, a in enumerate(env.possible_agents)}
    infos = {}
    while env.agents:
        obs, _, _, _, infos = env.step({a: drivers[a](obs[a]) for a in env.agents})
    metrics = infos["vehicle_0"]["estimator"]
    assert metrics["reads_truth"] is True and np.isfinite(metrics["position"])
    from gtpslam_env.metrics import rmse

    by_hand = estimators.make("oracle-objectives").estimate(env.episode_log.oracle_problem())
    assert metrics["position"] == pytest.approx(rmse(by_hand, env.episode_log)["position"], abs=1e-9)


def test_an_ordinary_estimator_does_not_read_the_truth():
    env = gtpslam_env.parallel_env(config={"estimator": "prediction", "horizon": 4})
    env.reset(seed=0)
    infos = {}
    while env.agents:
        _, _, _, _, infos = env.step({a: np.zeros(1, dtype=np.float32) for a in env.agents})
    assert infos["vehicle_0"]["estimator"]["reads_truth"] is False
