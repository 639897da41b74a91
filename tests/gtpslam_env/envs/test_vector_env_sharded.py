"""The batched env sharded over worker processes (``num_workers``): exactly the unsharded env's transitions,
infos, seeds, episode logs and errors (with this env's world indices)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import gtpslam_env  # noqa: F401  (registers the ids)
from gtpslam_env.envs.vector import HighwayVectorEnv
from gtpslam_env.errors import ActionError, EpisodeOverError

ENV_ID = "gtpslam_env/Highway-v0"


def make_vec(num_envs: int, config: dict | None = None, **kwargs) -> HighwayVectorEnv:
    return gym.make_vec(ENV_ID, num_envs=num_envs, vectorization_mode="vector_entry_point", config=config, **kwargs)


def assert_same(a, b, what: str) -> None:
    """Equal to 1e-9: arrays, dicts of them, object arrays of observations / episode logs (``None`` where absent)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), f"{what}: keys {sorted(a)} vs {sorted(b)}"
        for key in a:
            assert_same(a[key], b[key], f"{what}[{key!r}]")
        return
    if isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), what
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{what}[{i}]")
        return
    if a is None or b is None:
        assert a is None and b is None, what
        return
    if hasattr(a, "states") and hasattr(a, "controls"):  # an EpisodeLog
        for field in ("states", "controls", "finish_steps"):
            assert_same(np.asarray(getattr(a, field)), np.asarray(getattr(b, field)), f"{what}.{field}")
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype, f"{what}: {a.shape} {a.dtype} vs {b.shape} {b.dtype}"
    if a.dtype == object:
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{what}[{i}]")
        return
    np.testing.assert_allclose(a.astype(float), b.astype(float), rtol=0, atol=1e-9, err_msg=what)


def wild_actions(rng: np.random.Generator, num_envs: int) -> np.ndarray:
    """Calm and wild worlds: some finish, some leave the road early (many autoresets); one beyond the bound."""
    spread = np.where(np.arange(num_envs) % 2 == 0, 0.01, 0.3)
    u = rng.normal(0.0, spread)
    u[::4] = 0.9
    return u[:, None].astype(np.float32)


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize(
    "config", [{"horizon": 40}, {"horizon": 30, "observation": "flat", "opponent": "lane-keeping", "noise_std": 0.5}]
)
def test_sharded_env_makes_the_unsharded_transitions(mode, config):
    """5 worlds over 2 workers (shards of 2 and 3) against the same 5 worlds in one process: observations,
    rewards, flags and every info (final observations included) over several episodes per world."""
    plain = make_vec(5, config, autoreset_mode=mode)
    sharded = make_vec(5, config, autoreset_mode=mode, num_workers=2)
    try:
        assert sharded.unwrapped.world is None and sharded.unwrapped.num_workers == 2
        assert sharded.single_observation_space == plain.single_observation_space
        assert sharded.observation_space == plain.observation_space
        assert_same(sharded.reset(seed=7), plain.reset(seed=7), "reset")
        rng = np.random.default_rng(1)
        ends = 0
        for t in range(100):
            actions = wild_actions(rng, 5)
            ours, theirs = sharded.step(actions), plain.step(actions)
            assert_same(ours, theirs, f"step {t}")
            assert sharded.observation_space.contains(ours[0])
            ends += int(np.count_nonzero(theirs[2] | theirs[3]))
        assert ends >= 10
        np.testing.assert_array_equal(sharded.unwrapped.seeds, plain.unwrapped.seeds)
    finally:
        sharded.close()


def test_disabled_autoreset_and_partial_resets_across_shards():
    plain = make_vec(4, {"horizon": 5}, autoreset_mode="disabled")
    sharded = make_vec(4, {"horizon": 5}, autoreset_mode="disabled", num_workers=2)
    try:
        with pytest.raises(EpisodeOverError, match="before reset"):
            sharded.step(np.zeros((4, 1)))
        assert_same(sharded.reset(seed=[3, 4, 5, 9]), plain.reset(seed=[3, 4, 5, 9]), "reset")
        zero = np.zeros((4, 1))
        for t in range(5):
            assert_same(sharded.step(zero), plain.step(zero), f"step {t}")
        with pytest.raises(EpisodeOverError, match=r"worlds \[0, 1, 2, 3\] have ended"):
            sharded.step(zero)
        for mask in ([False, False, True, False], [True, True, False, True]):  # one shard, then both
            mask = np.array(mask)
            assert_same(
                sharded.reset(options={"reset_mask": mask}), plain.reset(options={"reset_mask": mask}), f"reset {mask}"
            )
        assert_same(sharded.step(zero), plain.step(zero), "after the partial resets")
    finally:
        sharded.close()


def test_errors_name_this_envs_worlds():
    sharded = make_vec(4, num_workers=2)
    try:
        sharded.reset(seed=0)
        with pytest.raises(ActionError, match=r"actions\[3\] = nan is not finite \(world 3\)"):
            sharded.step(np.array([[0.0], [0.0], [0.0], [np.nan]]))
        with pytest.raises(ActionError, match=r"shape \(2, 1\): expected \(4, 1\)"):
            sharded.step(np.zeros((2, 1)))
        # an error raised in a worker comes back as its own type, naming the worker
        with pytest.raises(EpisodeOverError, match=r"record_episodes=True.*in worker 1, worlds 2-3"):
            sharded.unwrapped.episode_log(3)
        with pytest.raises(EpisodeOverError, match=r"record_episodes=True"):  # shard 0 runs in this process
            sharded.unwrapped.episode_log(1)
        sharded.step(np.zeros((4, 1)))  # the workers go on after an error
    finally:
        sharded.close()
    for bad in (0, 5, 1.5, True):
        with pytest.raises(ValueError, match="num_workers"):
            HighwayVectorEnv(4, num_workers=bad)


def test_episode_logs_come_back_from_the_workers():
    config = {"horizon": 12}
    plain = make_vec(3, config, record_episodes=True)
    sharded = make_vec(3, config, record_episodes=True, num_workers=2)
    try:
        plain.reset(seed=2)
        sharded.reset(seed=2)
        actions = np.array([[0.0], [0.01], [-0.02]], dtype=np.float32)
        for _ in range(12):
            ours, theirs = sharded.step(actions), plain.step(actions)
        assert ours[4]["_episode_log"].all()
        assert_same(ours[4]["episode_log"], theirs[4]["episode_log"], "episode logs")
        assert_same(sharded.unwrapped.episode_log(2), plain.unwrapped.episode_log(2), "world 2's log")
    finally:
        sharded.close()


def test_close_stops_the_workers_and_cpu_time_counts_them():
    sharded = make_vec(3, {"opponent": "lane-keeping"}, num_workers=3)
    sharded.reset(seed=0)
    for _ in range(3):
        sharded.step(np.zeros((3, 1)))
    processes = sharded.unwrapped._pool._processes
    assert len(processes) == 2 and all(p.is_alive() for p in processes)  # shard 0 is stepped in this process
    assert sharded.unwrapped.cpu_time() > 0.0
    times = sharded.unwrapped.cpu_times()  # this process's, then each worker's
    assert len(times) == 3 and all(t > 0.0 for t in times)
    assert sharded.unwrapped.shard_sizes == [1, 1, 1]
    assert make_vec(2).unwrapped.shard_sizes == [2] and len(make_vec(2).unwrapped.cpu_times()) == 1
    sharded.close()
    assert not any(p.is_alive() for p in processes)
    sharded.close()  # twice is fine
