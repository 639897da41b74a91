"""The batched env's noise draws: the compiled draw (:func:`gtpslam_env.batch.kept_normals_loop`) against NumPy's
``standard_normal`` (the same numbers, the generator left in the same state), and the env with and without it making
the same transitions; each world draws only the steps its episode has left."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import agents.feedback
import gtpslam_env  # noqa: F401  (registers the ids)
from gtpslam_env import batch, jit
from gtpslam_env.batch import WorldBatch
from gtpslam_env.config import horizon, validate_config
from gtpslam_env.opponents import batch_opponent

compiled = pytest.mark.skipif(not jit.enabled(), reason="numba (the fast extra) is not installed or GTPSLAM_JIT=0")


def _forms():
    """The draw as plain Python and, when numba is there, compiled."""
    kernel = batch.KEPT_NORMALS_KERNEL
    return [batch.kept_normals_loop] if kernel is None else [batch.kept_normals_loop, kernel]


@pytest.mark.parametrize("form", range(2))
def test_the_kept_draws_are_numpys_draws_and_leave_the_generator_where_numpy_does(form):
    forms = _forms()
    if form >= len(forms):
        pytest.skip("numba (the fast extra) is not installed or GTPSLAM_JIT=0")
    draw = forms[form]
    rng = np.random.default_rng(11)
    for seed in range(12):
        rows, size = int(rng.integers(1, 70)), int(rng.integers(1, 200))
        keep = np.full(size, -1, dtype=np.int64)
        cols = np.sort(rng.choice(size, int(rng.integers(0, size + 1)), replace=False))
        keep[cols] = np.arange(cols.size)
        ours, numpys = np.random.default_rng(seed), np.random.default_rng(seed)
        out = np.full((rows, max(cols.size, 1)), np.nan)
        draw(ours, rows, keep, out)
        want = numpys.standard_normal((rows, size))[:, cols]
        np.testing.assert_array_equal(out[:, : cols.size], want)
        assert ours.bit_generator.state == numpys.bit_generator.state
        assert np.isnan(out[:, cols.size :]).all()  # nothing written beyond the kept columns


@compiled
def test_the_compiled_draws_take_numpys_rare_branches_too():
    """Over two million draws (the ziggurat's wedges and its tail, a few thousand times each) the compiled draw
    gives NumPy's numbers, and the generator ends where NumPy's does."""
    ours, numpys = np.random.default_rng(2026), np.random.default_rng(2026)
    out = np.empty((2048, 1024))
    batch.KEPT_NORMALS_KERNEL(ours, 2048, np.arange(1024, dtype=np.int64), out)
    want = numpys.standard_normal((2048, 1024))
    np.testing.assert_array_equal(out, want)
    assert ours.bit_generator.state == numpys.bit_generator.state
    assert np.abs(want).max() > 3.6541528853610088  # past the ziggurat's last layer: the tail branch ran


def _run(config, num_envs, steps):
    venv = gym.make_vec(
        "gtpslam_env/Highway-v0", num_envs=num_envs, vectorization_mode="vector_entry_point", config=config
    )
    rng = np.random.default_rng(5)
    observations, _ = venv.reset(seed=70)
    out = [observations]
    for _ in range(steps):
        actions = rng.uniform(-0.3, 0.3, (num_envs, 1)).astype(np.float32)
        observations, reward, terminated, truncated, _ = venv.step(actions)
        out.append((observations, reward, terminated, truncated))
    venv.close()
    return out


@compiled
@pytest.mark.parametrize(
    "config", [{"horizon": 70, "opponent": "lane-keeping"}, {"observation": "flat", "horizon": 40, "noise_std": 0.5}]
)
def test_the_env_makes_the_same_transitions_with_either_draw(monkeypatch, config):
    """With the compiled draws and with NumPy's: the same observations, rewards and flags, exactly, over episodes
    that end and autoreset (episodes longer than a chunk of draws, and shorter)."""
    agents.feedback.clear_cache()
    got = _run(config, 4, 150)
    monkeypatch.setattr(batch, "KEPT_NORMALS_KERNEL", None)
    want = _run(config, 4, 150)
    agents.feedback.clear_cache()
    assert any(np.any(step[2] | step[3]) for step in got[1:])
    for t, (a, b) in enumerate(zip(got, want, strict=True)):
        for x, y in zip(a if isinstance(a, tuple) else (a,), b if isinstance(b, tuple) else (b,), strict=True):
            if isinstance(x, dict):
                for key in x:
                    np.testing.assert_array_equal(x[key], y[key], err_msg=f"step {t} {key}")
            else:
                np.testing.assert_array_equal(x, y, err_msg=f"step {t}")


@pytest.mark.parametrize("kernel", ["compiled", "numpy"])
def test_a_world_draws_only_the_steps_its_episode_has(monkeypatch, kernel):
    """Through a whole episode a world draws ``K + 1`` states' sensor noise and ``K`` steps' process noise
    (not whole chunks past the horizon): its generators end where ``K + 1`` and ``K`` draws leave NumPy's."""
    if kernel == "numpy":
        monkeypatch.setattr(batch, "KEPT_NORMALS_KERNEL", None)
    elif batch.KEPT_NORMALS_KERNEL is None:
        pytest.skip("numba (the fast extra) is not installed or GTPSLAM_JIT=0")
    config = validate_config({"horizon": 70, "opponent": "lane-keeping", "terminate_on_collision": False})
    world = WorldBatch(config, 2, batch_opponent(config["opponent"], config, 2))
    world.reset(np.arange(2), [3, 4])
    k = horizon(config)
    while not world.done.all():
        world.step(np.zeros(2), ~world.done)
    assert (world.k == k).all()  # both ran to the horizon
    n, n_lm = world.n_vehicles, world.n_landmarks
    for w, seed in enumerate([3, 4]):
        sensors_ = batch.world_stream(seed, "sensors")
        sensors_.standard_normal((k + 1, n * n_lm * 2 + n * (n - 1) * 2))
        assert world._sensor_rng[w].bit_generator.state == sensors_.bit_generator.state
        process = batch.world_stream(seed, "process")
        process.standard_normal((k, n, 3))
        assert world._process_rng[w].bit_generator.state == process.bit_generator.state


def test_a_compiled_draw_that_is_not_numpys_is_not_used(monkeypatch):
    """A numba whose normals differ from this NumPy's (its ziggurat is a port) leaves the env on NumPy's draws."""

    def shifted(rng, rows, keep, out):
        batch.kept_normals_loop(rng, rows, keep, out)
        out += 1e-12

    monkeypatch.setattr(batch, "KEPT_NORMALS_KERNEL", shifted)
    config = validate_config({"opponent": "lane-keeping"})
    assert WorldBatch(config, 1, batch_opponent(config["opponent"], config, 1))._normals_kernel is None
    monkeypatch.setattr(batch, "KEPT_NORMALS_KERNEL", batch.kept_normals_loop)
    assert (
        WorldBatch(config, 1, batch_opponent(config["opponent"], config, 1))._normals_kernel is batch.kept_normals_loop
    )
