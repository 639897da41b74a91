"""The natively batched env: ``gym.make_vec(..., vectorization_mode="vector_entry_point")`` steps B worlds that
make exactly the single env's transitions, with Gymnasium 1.x autoreset."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode, VectorEnv

import gtpslam_env  # noqa: F401  (registers the ids)
from gtpslam_env.config import ConfigError
from gtpslam_env.envs.vector import HighwayVectorEnv
from gtpslam_env.errors import ActionError, EpisodeOverError
from gtpslam_env.observation import physical
from gtpslam_env.scenarios import SCENARIOS, TASKS

ENV_ID = "gtpslam_env/Highway-v0"


def make_vec(num_envs: int, config: dict | None = None, **kwargs) -> HighwayVectorEnv:
    return gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", config=config, **kwargs)


def row(observations, i: int):
    return {k: v[i] for k, v in observations.items()} if isinstance(observations, dict) else observations[i]


def assert_close(a, b, what: str) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), what
        for key in a:
            assert_close(a[key], b[key], f"{what}[{key!r}]")
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype, f"{what}: {a.shape} {a.dtype} vs {b.shape} {b.dtype}"
    np.testing.assert_allclose(a.astype(float), b.astype(float), rtol=0, atol=1e-9, err_msg=what)


def steering(observations, config, rng: np.random.Generator, spread: np.ndarray) -> np.ndarray:
    """Lane keeping plus per-world noise: the calm worlds finish the stretch, the wild ones leave the road."""
    seen = physical(observations, config)  # metres and radians, whatever the observation's units
    y, theta, target = seen["state"][:, 1], seen["state"][:, 2], seen["lane_target"][:, 0]
    u = -0.06 * (y - target) - 2.7 * theta + rng.normal(0.0, spread)
    u[::5] = 0.9  # beyond the bound: clipped, as in the single env
    return u[:, None].astype(np.float32)


def run_against_single_envs(config: dict | None, num_envs: int, steps: int, seed: int = 100) -> int:
    """Step B batched worlds and B single envs (NEXT_STEP autoreset by hand) on the same actions; returns the
    number of episode ends seen."""
    venv = make_vec(num_envs, config)
    envs = [gym.make(ENV_ID, config=config) for _ in range(num_envs)]
    vobs, vinfo = venv.reset(seed=seed)
    for i, env in enumerate(envs):
        obs, info = env.reset(seed=seed + i)
        assert_close(row(vobs, i), obs, f"reset, world {i}")
        assert vinfo["step"][i] == 0 and vinfo["collision"][i] == info["collision"]
    rng = np.random.default_rng(0)
    spread = np.where(np.arange(num_envs) % 2 == 0, 0.02, 0.5)
    autoreset = np.zeros(num_envs, dtype=bool)
    ends = 0
    for t in range(steps):
        actions = steering(vobs, venv.unwrapped.env_config, rng, spread)
        vobs, vrew, vterm, vtrunc, vinfo = venv.step(actions)
        for i, env in enumerate(envs):
            if autoreset[i]:
                obs, info = env.reset()
                reward, terminated, truncated = 0.0, False, False
            else:
                obs, reward, terminated, truncated, info = env.step(actions[i])
                assert vinfo["_stage_cost"][i]
                assert abs(vinfo["stage_cost"][i] - info["stage_cost"]) <= 1e-9 * max(1.0, abs(info["stage_cost"]))
            what = f"step {t}, world {i}"
            assert_close(row(vobs, i), obs, what)
            assert abs(vrew[i] - reward) <= 1e-9, what
            assert (bool(vterm[i]), bool(vtrunc[i])) == (terminated, truncated), what
            assert (vinfo["step"][i], bool(vinfo["collision"][i]), bool(vinfo["off_road"][i])) == (
                info["step"],
                info["collision"],
                info["off_road"],
            ), what
            autoreset[i] = terminated or truncated
            ends += autoreset[i]
    return ends


def test_make_vec_gives_the_batched_env():
    venv = make_vec(3)
    assert isinstance(venv, VectorEnv) and isinstance(venv.unwrapped, HighwayVectorEnv)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    single = gym.make(ENV_ID)
    assert venv.single_observation_space == single.observation_space
    assert venv.single_action_space == single.action_space
    assert venv.action_space.shape == (3, 1)
    observations, _ = venv.reset(seed=0)
    assert venv.observation_space.contains(observations)


def test_identical_transitions_over_whole_episodes_and_autoresets():
    """Default config (feedback opponents): 4 worlds over 400 steps, more than two full 166-step episodes
    for the calm worlds and many early ends (off road, collisions) and autoresets for the wild ones."""
    ends = run_against_single_envs(None, 4, 400)
    assert ends >= 6


@pytest.mark.parametrize(
    "config",
    [
        {"observation": "flat", "opponent": "random"},
        {"opponent": "lane-keeping", "vehicle_sensing_range": 20.0, "field_of_view": 2.0, "noise_std": 0.5},
        {"opponent": None, "terminate_on_collision": False, "horizon": 50},
        {"normalize_observation": False, "opponent": "lane-keeping"},
        {"normalize_observation": False, "observation": "flat", "opponent": "random"},
    ],
)
def test_identical_transitions_for_other_configs_and_opponents(config):
    assert run_against_single_envs(config, 3, 120) >= 2


def test_same_step_autoreset_reports_the_final_observation():
    config = {"horizon": 12}
    venv = make_vec(2, config, autoreset_mode=AutoresetMode.SAME_STEP)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    single = gym.make(ENV_ID, config=config)
    venv.reset(seed=5)
    single.reset(seed=5)
    zero = np.zeros((2, 1), dtype=np.float32)
    for _ in range(11):
        venv.step(zero)
        single.step(zero[0])
    vobs, _, _, vtrunc, vinfo = venv.step(zero)
    last, _, _, truncated, info = single.step(zero[0])
    assert truncated and vtrunc.all() and vinfo["_final_obs"].all()
    assert_close(vinfo["final_obs"][0], last, "final observation")
    assert vinfo["final_info"]["step"][0] == info["step"] == 12
    first, _ = single.reset()  # the next seed, by Gymnasium's rule
    assert_close(row(vobs, 0), first, "the new episode's first observation")
    assert vinfo["step"][0] == 0 and not vinfo["_stage_cost"][0]


def test_disabled_autoreset_needs_a_reset_mask():
    venv = make_vec(2, {"horizon": 3}, autoreset_mode="disabled")
    venv.reset(seed=1)
    zero = np.zeros((2, 1))
    for _ in range(3):
        _, _, _, truncated, _ = venv.step(zero)
    assert truncated.all()
    with pytest.raises(EpisodeOverError, match="reset them first"):
        venv.step(zero)
    observations, infos = venv.reset(options={"reset_mask": np.array([True, False])})
    assert infos["_step"].tolist() == [True, False]
    assert observations["state"].shape == (1, 3)


def test_bad_actions_are_named():
    venv = make_vec(3)
    with pytest.raises(EpisodeOverError, match="before reset"):
        venv.step(np.zeros((3, 1)))
    venv.reset(seed=0)
    with pytest.raises(ActionError, match=r"actions\[1\] = nan is not finite \(world 1\)"):
        venv.step(np.array([[0.0], [np.nan], [0.0]]))
    with pytest.raises(ActionError, match=r"shape \(2, 1\): expected \(3, 1\)"):
        venv.step(np.zeros((2, 1)))
    with pytest.raises(ActionError, match="not numeric"):
        venv.step(np.array([["a"], ["b"], ["c"]]))


def test_config_is_validated_and_single_env_features_are_refused():
    with pytest.raises(ConfigError, match="unknown config key 'noise'"):
        make_vec(2, {"noise": 0.1})
    with pytest.raises(ConfigError, match="online_estimator.*single-env feature"):
        make_vec(2, {"online_estimator": "gtp-slam-online"})
    with pytest.raises(ConfigError, match="estimator.*single-env feature"):
        make_vec(2, {"estimator": "gtp-slam"})
    with pytest.raises(ConfigError, match="'receding' has no batched form"):
        make_vec(2, {"opponent": "receding"})
    with pytest.raises(ConfigError, match="not a known opponent"):
        make_vec(2, {"opponent": "nobody"})
    with pytest.raises(ConfigError, match="opponent_options"):
        make_vec(2, {"opponent": "lane-keeping", "opponent_options": {"gain": 1.0}})
    with pytest.raises(ValueError, match="render_mode"):
        HighwayVectorEnv(2, render_mode="rgb_array")
    with pytest.raises(ValueError, match="autoreset_mode"):
        HighwayVectorEnv(2, autoreset_mode="sometimes")


def test_episode_logs_are_the_single_envs():
    config = {"horizon": 20}
    venv = make_vec(2, config, record_episodes=True)
    venv.reset(seed=3)
    singles = [gym.make(ENV_ID, config=config) for _ in range(2)]
    for i, env in enumerate(singles):
        env.reset(seed=3 + i)
    actions = np.array([[0.0], [-0.004]], dtype=np.float32)
    for _ in range(20):
        _, _, _, truncated, infos = venv.step(actions)
        for i, env in enumerate(singles):
            env.step(actions[i])
    assert truncated.all() and infos["_episode_log"].all()
    for i, env in enumerate(singles):
        ours, theirs = infos["episode_log"][i], env.unwrapped.episode_log
        np.testing.assert_allclose(ours.states, theirs.states, atol=1e-12)
        np.testing.assert_allclose(ours.controls, theirs.controls, atol=1e-12)
        np.testing.assert_allclose(ours.landmark_returns.values, theirs.landmark_returns.values, atol=1e-12)
        np.testing.assert_allclose(ours.relative_returns.values, theirs.relative_returns.values, atol=1e-12)
    with pytest.raises(EpisodeOverError, match="record_episodes=True"):
        make_vec(1).episode_log(0)


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["overtaking", "merge"])
def test_identical_transitions_in_the_scenario_suite(scenario):
    """The suite's per-vehicle speeds, on-ramp road and traffic terms (road limits, proximity) in the
    batched core and the batched feedback opponents: the same transitions as the single env."""
    assert run_against_single_envs({"scenario": scenario, "horizon": 60}, 2, 70) >= 1


SUITE_IDS = [spec.gym_id for spec in SCENARIOS.values() if spec.name != "highway"] + [t.gym_id for t in TASKS.values()]


@pytest.mark.parametrize("env_id", SUITE_IDS)
def test_every_suite_id_has_the_batched_env(env_id):
    """``make_vec`` on a scenario's or a task's id gives the batched env of that scenario (and task), with
    the single env's spaces; lane-keeping opponents keep the check free of equilibrium solves."""
    config = {"opponent": "lane-keeping"}
    venv = gym.make_vec(env_id, num_envs=2, vectorization_mode="vector_entry_point", config=config)
    single = gym.make(env_id, config=config)
    assert isinstance(venv.unwrapped, HighwayVectorEnv)
    for key in ("scenario", "task", "speeds", "start_offsets"):
        assert venv.unwrapped.env_config[key] == single.unwrapped.env_config[key], key
    assert venv.single_observation_space == single.observation_space
    assert venv.spec.max_episode_steps == single.spec.max_episode_steps


def test_a_suite_id_refuses_a_config_of_another_scenario():
    with pytest.raises(ConfigError, match="contradicts the scenario 'merge'"):
        gym.make_vec(
            "gtpslam_env/Merge-v0", num_envs=2, vectorization_mode="vector_entry_point", config={"scenario": "dense"}
        )


def run_batched(num_envs: int, steps: int, config: dict | None = None, seed: int = 300) -> list:
    """Every observation, reward and flag of ``steps`` steps of the batched env (noisy lane keeping)."""
    venv = make_vec(num_envs, config)
    observations, _ = venv.reset(seed=seed)
    rng = np.random.default_rng(1)
    spread = np.where(np.arange(num_envs) % 2 == 0, 0.05, 0.3)
    out = [observations]
    for _ in range(steps):
        actions = steering(observations, venv.unwrapped.env_config, rng, spread)
        observations, reward, terminated, truncated, info = venv.step(actions)
        out.append((observations, reward, terminated, truncated, info["stage_cost"]))
    venv.close()
    return out


@pytest.mark.parametrize("config", [None, {"proximity": [10.0, 4.0], "road_margin": 1.0, "contact": [7.425, 3.182]}])
def test_compiled_kernels_leave_the_transitions_unchanged(monkeypatch, config):
    """The re-linearised feedback steps with the compiled kernels (``gtpslam_env.jit``) and on the NumPy path
    (the kernels switched off, as ``GTPSLAM_JIT=0`` does) give the same observations, rewards and flags to
    1e-9 over a full episode and its autoresets, with re-linearised windows in it; the default game and one with
    the traffic terms (proximity hinge, contact barrier, road term) on."""
    import agents.feedback as feedback
    from gtpslam_env.solver import lq as lq_module

    if lq_module._riccati_kernel is None:
        pytest.skip("numba not installed or GTPSLAM_JIT=0")
    calls = []
    fused = lq_module._window_gains_kernel
    monkeypatch.setattr(lq_module, "_window_gains_kernel", lambda *args: calls.append(1) or fused(*args))
    feedback.clear_cache()  # no strategies (and nominal windows) from another test or path
    steps = 170
    compiled = run_batched(6, steps, config)
    assert len(calls) > 10  # the windows went through the kernel
    for name in ("_riccati_kernel", "_lq_terms_kernel", "_window_gains_kernel"):
        monkeypatch.setattr(lq_module, name, None)
    feedback.clear_cache()
    reference = run_batched(6, steps, config)
    feedback.clear_cache()
    assert_close(compiled[0], reference[0], "reset")
    for t, (got, want) in enumerate(zip(compiled[1:], reference[1:], strict=True)):
        for a, b, what in zip(
            got, want, ("observation", "reward", "terminated", "truncated", "stage cost"), strict=True
        ):
            assert_close(a, b, f"step {t}, {what}")
    assert any(np.any(step[2] | step[3]) for step in compiled[1:])  # episode ends and autoresets happened
