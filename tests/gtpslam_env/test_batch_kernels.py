"""The batched env's compiled passes over every world (the ``fast`` extra) against the one-world loops they wrap.

Each batch loop (:func:`gtpslam_env.sensors.landmark_returns_batch_loop`, ``vehicle_returns_batch_loop``,
:func:`agents.feedback.world_controls_batch_loop`), as plain Python and compiled, gives each world exactly the
one-world loop's numbers (the single env's kernels), the windows' rollout loop
(:func:`agents.feedback.window_rollout_loop`) the NumPy rollout's to round-off; then the batched env with them
and on the NumPy kernels makes the same transitions to 1e-9 over whole episodes and their autoresets.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

import agents.feedback
import gtpslam_env  # noqa: F401  (registers the ids)
from gtpslam_env import jit, sensors
from gtpslam_env.config import validate_config
from gtpslam_env.scenario import make_scenario

compiled = pytest.mark.skipif(not jit.enabled(), reason="numba (the fast extra) is not installed or GTPSLAM_JIT=0")


def _forms(loop, kernel):
    """The batch loop as plain Python and, when numba is there, compiled."""
    return [loop] if kernel is None else [loop, kernel]


def _same(got, want):
    got, want = (x if isinstance(x, tuple) else (x,) for x in (got, want))
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)


def _worlds(rng, w, n):
    return np.stack(
        [np.column_stack([rng.uniform(0, 120, n), rng.uniform(-8, 8, n), rng.uniform(-4, 4, n)]) for _ in range(w)]
    )


@pytest.mark.parametrize("limits", [(None, None), (60.0, None), (None, 2.0), (45.0, 2 * np.pi), (80.0, 0.3)])
def test_landmark_and_vehicle_batch_loops_are_the_one_world_loops(limits):
    rng = np.random.default_rng(0)
    kernel_limits = sensors.kernel_limits(*limits)
    assert kernel_limits == (
        math.inf if limits[0] is None else limits[0],
        math.inf if limits[1] is None else 0.5 * limits[1],
    )
    one_lm = sensors.LANDMARK_RETURNS_KERNEL or sensors.landmark_returns_loop
    one_veh = sensors.VEHICLE_RETURNS_KERNEL or sensors.vehicle_returns_loop
    for _ in range(10):
        w, n, n_lm = int(rng.integers(1, 9)), int(rng.integers(2, 6)), int(rng.integers(0, 25))
        m = int(rng.integers(1, n + 1))  # the observers: the first m vehicles (the ego alone, or all)
        states = _worlds(rng, w, n)
        landmarks = np.stack([np.column_stack([rng.uniform(-50, 250, n_lm), rng.uniform(-30, 30, n_lm)])] * w)
        landmarks += rng.normal(0, 5, landmarks.shape)
        active = rng.random((w, n)) < 0.75
        noise = rng.normal(0, [0.5, 0.3], (w, m, n_lm, 2))
        others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64)[:m]
        rel_noise = rng.normal(0, 0.2, (w, m, n - 1, 2))
        observers = states[:, :m]
        for form in _forms(sensors.landmark_returns_batch_loop, sensors.LANDMARK_RETURNS_BATCH_KERNEL):
            z, mask = form(observers, landmarks, noise, *kernel_limits, active[:, :m])
            assert z.shape == (w, m, n_lm, 2) and mask.shape == (w, m, n_lm)
            for i in range(w):
                _same((z[i], mask[i]), one_lm(observers[i], landmarks[i], noise[i], *kernel_limits, active[i, :m]))
        for form in _forms(sensors.vehicle_returns_batch_loop, sensors.VEHICLE_RETURNS_BATCH_KERNEL):
            z, mask = form(states, others, rel_noise, *kernel_limits, active)
            assert z.shape == (w, m, n - 1, 2) and mask.shape == (w, m, n - 1)
            for i in range(w):
                _same((z[i], mask[i]), one_veh(states[i], others, rel_noise[i], *kernel_limits, active[i]))


def test_world_controls_batch_loop_is_the_one_world_loop():
    strategies = agents.feedback.feedback_strategies(make_scenario(validate_config(), 0))
    one = agents.feedback.WORLD_CONTROLS_KERNEL or agents.feedback.world_controls_loop
    rng = np.random.default_rng(2)
    steps = np.array([0, 30, 31, 100, 7, strategies.horizon - 1])
    states = np.stack([strategies.solution.states[:, k] for k in steps])
    states[:3, 0] += [-5.0, 2.5, 0.0]  # close encounters: the re-linearisation test fires
    states += rng.normal(0.0, 0.3, states.shape) * [1.0, 1.0, 0.01]
    active = np.ones((6, 4), dtype=bool)
    active[1, 3] = active[3, 2] = False
    first, second = strategies._pairs
    args = (strategies._states, strategies._controls, strategies._P)
    for form in _forms(agents.feedback.world_controls_batch_loop, agents.feedback.WORLD_CONTROLS_BATCH_KERNEL):
        u, close = form(states, steps, *args, active, strategies._close_threshold, first, second, True)
        for i in range(6):
            want = one(states[i], steps[i], *args, active[i], strategies._close_threshold, first, second, True)
            _same((u[i], close[i]), want)
        assert close.any() and not close.all()


def _run(config, num_envs, steps, record):
    venv = gym.make_vec(
        "gtpslam_env/Highway-v0",
        num_envs=num_envs,
        vectorization_mode="vector_entry_point",
        config=config,
        record_episodes=record,
    )
    rng = np.random.default_rng(3)
    observations, _ = venv.reset(seed=40)
    out = [observations]
    for _ in range(steps):
        actions = rng.uniform(-0.4, 0.4, (num_envs, 1)).astype(np.float32)
        actions[::3] = 0.0
        observations, reward, terminated, truncated, info = venv.step(actions)
        out.append((observations, reward, terminated, truncated, info["collision"], info["off_road"]))
    logs = [venv.unwrapped.episode_log(i) for i in range(num_envs)] if record else []
    venv.close()
    return out, logs


def _close(a, b, what):
    if isinstance(a, dict):
        for key in a:
            _close(a[key], b[key], f"{what}[{key!r}]")
    elif isinstance(a, tuple):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{what}[{i}]")
    else:
        np.testing.assert_allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=0, atol=1e-9)


BATCH_KERNELS = [
    (sensors, "LANDMARK_RETURNS_BATCH_KERNEL"),
    (sensors, "VEHICLE_RETURNS_BATCH_KERNEL"),
    (agents.feedback, "WORLD_CONTROLS_BATCH_KERNEL"),
    (agents.feedback, "WINDOW_ROLLOUT_KERNEL"),
]


@compiled
@pytest.mark.parametrize(
    ("config", "record"),
    [
        (None, False),
        ({"vehicle_sensing_range": 20.0, "field_of_view": 2.0, "noise_std": 0.5, "opponent": "lane-keeping"}, True),
        ({"observation": "flat", "opponent": "random", "horizon": 60}, False),
    ],
)
def test_the_batch_kernels_leave_the_transitions_unchanged(monkeypatch, config, record):
    """The batched env with its compiled passes and with the NumPy kernels: the same observations, rewards, flags
    and infos to 1e-9 over 190 steps (full episodes, early ends, autoresets), the episode logs too."""
    for module, name in BATCH_KERNELS:
        assert getattr(module, name) is not None
    agents.feedback.clear_cache()
    got, got_logs = _run(config, 5, 190, record)
    for module, name in BATCH_KERNELS:
        monkeypatch.setattr(module, name, None)
    agents.feedback.clear_cache()
    want, want_logs = _run(config, 5, 190, record)
    agents.feedback.clear_cache()
    _close(got[0], want[0], "reset")
    for t, (a, b) in enumerate(zip(got[1:], want[1:], strict=True)):
        _close(a, b, f"step {t}")
        assert all(np.array_equal(x, y) for x, y in zip(a[2:], b[2:], strict=True)), f"step {t}: flags"
    assert any(np.any(step[2] | step[3]) for step in got[1:])  # episode ends and autoresets happened
    for a, b in zip(got_logs, want_logs, strict=True):  # every vehicle's returns: all observers, not the ego's only
        _close(a.states, b.states, "log states")
        _close(a.controls, b.controls, "log controls")
        for kind in ("landmark_returns", "relative_returns"):
            x, y = getattr(a, kind), getattr(b, kind)
            assert len(x) == len(y) and np.array_equal(x.observer, y.observer) and np.array_equal(x.step, y.step)
            _close(x.values, y.values, kind)
    if record:
        assert any(len(log.relative_returns) and np.any(log.relative_returns.observer > 0) for log in got_logs)


@pytest.mark.parametrize("form", ["loop", "compiled"])
def test_the_window_rollout_loop_is_the_numpy_rollout(monkeypatch, form):
    """The re-linearised windows rolled out by :func:`agents.feedback.window_rollout_loop` (plain Python and
    compiled) give the NumPy rollout's first affine terms to round-off: windows from perturbed states, every
    player driving and one gone, full and cut windows."""
    if form == "compiled" and agents.feedback.WINDOW_ROLLOUT_KERNEL is None:
        pytest.skip("numba (the fast extra) is not installed or GTPSLAM_JIT=0")
    compiled_kernel = agents.feedback.WINDOW_ROLLOUT_KERNEL
    strategies = agents.feedback.feedback_strategies(make_scenario(validate_config(), 0))
    rng = np.random.default_rng(5)
    for steps in (np.array([30, 31, 40]), np.array([strategies.horizon - 5] * 2)):
        states = np.stack([strategies.solution.states[:, k] for k in steps])
        states[:, 0] += [-5.0, 0.5, 0.0]
        states += rng.normal(0.0, 0.3, states.shape) * [1.0, 1.0, 0.02]
        for idx in (np.arange(4), np.array([0, 1, 3])):
            monkeypatch.setattr(agents.feedback, "WINDOW_ROLLOUT_KERNEL", None)
            want = strategies._window_alphas(steps, states[:, idx], idx)
            kernel = agents.feedback.window_rollout_loop if form == "loop" else compiled_kernel
            monkeypatch.setattr(agents.feedback, "WINDOW_ROLLOUT_KERNEL", kernel)
            got = strategies._window_alphas(steps, states[:, idx], idx)
            np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
            assert np.abs(want).max() > 1e-6  # the windows do correct the law
