"""The env speed command's interleaved comparison of the Gymnasium env against highway-fast-v0."""

from __future__ import annotations

import pytest

from gtpslam_env import jit
from gtpslam_env.speed.env import SINGLE_ENV_KERNELS, _summary, kernel_ablation, main, single_env_comparison


def test_summary_gives_median_quartiles_and_range():
    s = _summary([4.0, 1.0, 3.0, 2.0, 5.0])
    assert (s["min"], s["q1"], s["median"], s["q3"], s["max"]) == (1.0, 2.0, 3.0, 4.0, 5.0)


@pytest.mark.parametrize("flag", ["--rounds", "--gym-episodes", "--highway-steps", "--default-steps"])
def test_counts_must_be_positive(flag, capsys):
    with pytest.raises(SystemExit):
        main([flag, "0"])
    assert f"{flag} 0: expected a positive count" in capsys.readouterr().err


@pytest.mark.slow
def test_comparison_interleaves_rounds_and_counts_every_step():
    pytest.importorskip("highway_env")
    result = single_env_comparison(rounds=2, gym_episodes=1, highway_steps=3, default_steps=2, seed=0)
    assert len(result["rounds"]) == 2
    assert result["gym"]["episodes"] == 2
    assert result["gym"]["steps"] == 2 * 166  # the lane-keeping ego drives both episodes to the horizon
    assert result["gym"]["ended_early"] == 0
    assert result["like"]["steps"] == 6 and result["default"]["steps"] == 4
    assert result["like"]["vehicles"] == 4 and result["like"]["dt"] == pytest.approx(0.2)
    assert result["default"]["dt"] == pytest.approx(1.0)
    for key in ("like_wall", "like_cpu", "default_wall", "default_cpu"):
        s = result["ratios"][key]
        assert 0 < s["min"] <= s["q1"] <= s["median"] <= s["q3"] <= s["max"]
    # with two rounds, each round's ratio is the smallest or the largest
    wall = result["ratios"]["like_wall"]
    assert result["rounds"][0]["gym"][0] / result["rounds"][0]["like"][0] in {wall["min"], wall["max"]}


@pytest.mark.slow
def test_kernel_ablation_times_every_variant_and_restores_the_kernels():
    import importlib

    if not jit.enabled():
        assert kernel_ablation(rounds=1, episodes=1) == {"variants": {}, "saved": {}}
        return
    before = {name: getattr(importlib.import_module(module), name) for _, module, name in SINGLE_ENV_KERNELS}
    result = kernel_ablation(rounds=2, episodes=1)
    labels = [label for label, _, _ in SINGLE_ENV_KERNELS]
    assert set(result["variants"]) == {"all kernels", "no kernels"} | {f"without {label}" for label in labels}
    assert all(len(v["rounds"]) == 2 and v["median"] > 0 for v in result["variants"].values())
    assert set(result["saved"]) == {*labels, "all"}
    after = {name: getattr(importlib.import_module(module), name) for _, module, name in SINGLE_ENV_KERNELS}
    assert after == before and all(kernel is not None for kernel in after.values())


def test_vector_env_speed_warms_the_kernels_up_before_timing():
    """The batched env's row compiles or loads the compiled kernels before its timing starts and says so."""
    from gtpslam_env import jit
    from gtpslam_env.solver import lq
    from gtpslam_env.speed.env import vector_env_speed

    row = vector_env_speed(2, 3)
    assert row["jit"] is jit.enabled()
    assert row["jit_warmup_s"] >= 0.0 and (row["jit_warmup_s"] == 0.0) is (lq._riccati_kernel is None)
    if lq._riccati_kernel is not None:
        for kernel in (lq._riccati_kernel, lq._lq_terms_kernel, lq._window_gains_kernel):
            assert kernel.signatures  # compiled (or loaded) already
    assert row["env_steps_per_s"] > 0 and row["env_steps_per_cpu_s"] > 0 and row["steps"] == 3
    assert row["env_steps_per_cpu_s_per_process"] == [pytest.approx(row["env_steps_per_cpu_s"], rel=0.01)]
    if jit.enabled():  # the batched env's own compiled loops ran at its reset, before the timing
        import agents.feedback
        from gtpslam_env import sensors

        for kernel in (sensors.LANDMARK_RETURNS_BATCH_KERNEL, sensors.VEHICLE_RETURNS_BATCH_KERNEL):
            assert kernel.signatures
        for kernel in (agents.feedback.WORLD_CONTROLS_BATCH_KERNEL, agents.feedback.WINDOW_ROLLOUT_KERNEL):
            assert kernel.signatures


def test_vector_env_speed_reports_each_shards_cpu():
    from gtpslam_env.speed.env import vector_env_speed

    row = vector_env_speed(4, 3, config={"opponent": "lane-keeping"}, num_workers=2)
    per_process = row["env_steps_per_cpu_s_per_process"]
    assert len(per_process) == 2 and all(v > 0 for v in per_process)
    # the total is the worlds' env-steps over the processes' summed CPU time: between the slowest and fastest
    assert (
        min(per_process) <= row["env_steps_per_cpu_s"] * 1.01 and row["env_steps_per_cpu_s"] <= max(per_process) * 1.01
    )


@pytest.mark.slow
def test_kernel_comparison_times_each_variant_and_restores_the_kernels():
    from gtpslam_env.solver import lq
    from gtpslam_env.speed.env import kernel_comparison

    if lq._riccati_kernel is None:
        pytest.skip("numba not installed or GTPSLAM_JIT=0")
    kernels = (lq._riccati_kernel, lq._lq_terms_kernel, lq._window_gains_kernel)
    result = kernel_comparison(2, 3, rounds=2)
    assert list(result) == ["NumPy path", "Riccati kernel", "Riccati and LQ kernels", "fused windows"]
    assert all(len(v) == 2 and min(v) > 0 for v in result.values())
    assert (lq._riccati_kernel, lq._lq_terms_kernel, lq._window_gains_kernel) == kernels


@pytest.mark.slow
def test_batch_loop_comparison_times_each_variant_and_restores_the_loops():
    import importlib

    from gtpslam_env import batch, jit
    from gtpslam_env.speed.env import BATCH_LOOPS, batch_loop_comparison

    if not jit.enabled():
        pytest.skip("numba not installed or GTPSLAM_JIT=0")
    keys = [key for keys in BATCH_LOOPS.values() for key in keys]
    before = [getattr(importlib.import_module(module), name) for module, name in keys]
    result = batch_loop_comparison(2, 3, rounds=2)
    assert list(result)[:2] == ["every pass", "none"] and len(result) == 2 + len(BATCH_LOOPS) + 1
    assert all(len(v) == 2 and min(v) > 0 for v in result.values())
    assert [getattr(importlib.import_module(module), name) for module, name in keys] == before
    assert batch.BATCH_NOISE_CHUNK == 64


def test_batch_reset_times_times_each_part():
    from gtpslam_env import jit
    from gtpslam_env.speed.env import batch_reset_times

    result = batch_reset_times(4, rounds=2, seed=3)
    draws = ["compiled draw", "NumPy draw"] if jit.enabled() else ["NumPy draw"]
    assert list(result) == [*draws, "reset", "scenario draw", "scenario build"]
    assert all(len(v) == 2 and min(v) > 0 for v in result.values())
