"""metrics.rpe on hand-computed cases (which pairs are scored, the frame of the error), and
against evo's RPE on the files gtpslam_env.export writes (that pins the convention)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from gtpslam_env.metrics import driven_mask, rpe, scored_mask
from tests.helpers import estimate, tiny_log


def straight_log(finish_steps=(3, 3)):
    """tiny_log: two vehicles driving straight (constant heading) for K = 3 steps of length ``step``."""
    log = tiny_log(finish_steps=finish_steps)
    np.testing.assert_allclose(log.states[..., 2], np.broadcast_to(log.states[:, :1, 2], (2, 4)), atol=1e-15)
    return log, float(log.true_game.speed[0]) * log.dt


def test_a_constant_offset_of_the_whole_trajectory_has_no_relative_error():
    log, _ = straight_log()
    s = log.states.copy()
    s[0, :, :2] += [5.0, -2.0]
    s[1, :, :2] += [-30.0, 1.5]
    m = rpe(estimate(s, None), log)
    assert m["position"] == pytest.approx(0.0, abs=1e-12) and m["heading"] == pytest.approx(0.0, abs=1e-12)
    assert m["pairs"] == 6 and m["vehicle_pairs"] == [3, 3] and m["delta"] == 1


def test_x0_starts_a_pair():
    """The motion out of x_0 is scored (module doc): a 1 m error of x_0 alone is one pair's 1 m."""
    log, _ = straight_log()
    s = log.states.copy()
    s[0, 0, 0] += 1.0
    m = rpe(estimate(s, None), log)
    assert m["vehicle_position"] == pytest.approx([math.sqrt(1.0 / 3), 0.0])
    assert m["ego_position"] == pytest.approx(math.sqrt(1.0 / 3))
    assert m["position"] == pytest.approx(math.sqrt(1.0 / 6))


def test_a_heading_error_at_one_step():
    """θ̂_2 = θ_2 + 0.2 (entered as 0.2 − 2π: wrapped): pairs (1,2) and (2,3) are 0.2 rad off;
    pair (2,3)'s motion, seen from the rotated pose 2, is rotated by −0.2: 2·step·sin(0.1) off."""
    log, step = straight_log()
    s = log.states.copy()
    s[0, 2, 2] += 0.2 - 2 * math.pi
    m = rpe(estimate(s, None), log)
    assert m["vehicle_heading"] == pytest.approx([math.sqrt(2 * 0.04 / 3), 0.0])
    assert m["ego_heading"] == pytest.approx(math.sqrt(2 * 0.04 / 3))
    assert m["heading"] == pytest.approx(math.sqrt(2 * 0.04 / 6))
    assert m["vehicle_position"] == pytest.approx([math.sqrt((2 * step * math.sin(0.1)) ** 2 / 3), 0.0])


def test_a_constant_heading_error_rotates_every_motion():
    """θ̂_k = θ_k + 0.1 at every k: no relative heading error, each motion 2·step·sin(0.05) off."""
    log, step = straight_log()
    s = log.states.copy()
    s[:, :, 2] += 0.1
    m = rpe(estimate(s, None), log)
    assert m["heading"] == pytest.approx(0.0, abs=1e-12)
    assert m["position"] == pytest.approx(2 * step * math.sin(0.05))


def test_each_vehicle_is_scored_only_up_to_its_finish_step():
    log, step = straight_log(finish_steps=(3, 1))
    s = log.states.copy()
    s[1, 2:, :2] += 50.0  # vehicle 1 finished at k = 1: its coasting is not scored
    s[1, 1, 1] += 0.3  # ... but its motion from x_0 to x_1 is
    m = rpe(estimate(s, None), log)
    assert m["vehicle_pairs"] == [3, 1] and m["pairs"] == 4
    assert m["vehicle_position"] == pytest.approx([0.0, 0.3])
    two = rpe(estimate(s, None), log, delta=2)
    assert two["vehicle_pairs"] == [2, 0] and two["delta"] == 2
    assert math.isnan(two["vehicle_position"][1]) and math.isnan(two["vehicle_heading"][1])
    assert two["position"] == pytest.approx(0.0)
    # pairs end at a scored step and start at a driven one
    np.testing.assert_array_equal(driven_mask(log), [[True] * 4, [True, True, False, False]])
    np.testing.assert_array_equal(driven_mask(log) & (np.arange(4) >= 1), scored_mask(log))


def test_delta_beyond_the_episode_gives_no_pair():
    log, _ = straight_log()
    m = rpe(estimate(log.states, None), log, delta=4)
    assert m["pairs"] == 0 and math.isnan(m["position"]) and math.isnan(m["heading"])


@pytest.mark.parametrize("delta", [0, -1, 1.5, True, "1"])
def test_bad_delta_is_named(delta):
    log, _ = straight_log()
    with pytest.raises(ValueError, match=rf"delta = {delta!r} is invalid: expected a whole number of steps >= 1"):
        rpe(estimate(log.states, None), log, delta=delta)


def test_bad_estimates_are_named():
    log, _ = straight_log()
    with pytest.raises(ValueError, match="estimate.states has shape"):
        rpe(estimate(log.states[:, :2], None), log)
    bad = log.states.copy()
    bad[0, 1, 2] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        rpe(estimate(bad, None), log)


# --- against evo ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A real episode (vehicle 2 cut short at step 25), gtp-slam's estimate and its exported TUM files."""
    import estimators
    from gtpslam_env.export import export_tum
    from tests.helpers import saved_episode as episode

    tmp = tmp_path_factory.mktemp("rpe")
    log, _ = episode(tmp)
    est = estimators.make("gtp-slam").estimate(log.problem())
    return log, est, export_tum(est, log, tmp / "tum")


@pytest.mark.parametrize(("delta", "all_pairs"), [(1, False), (1, True), (3, True), (7, True)])
@pytest.mark.slow
def test_rpe_is_evos_on_the_exported_files(exported, delta, all_pairs):
    """evo's RPE (delta in frames, no alignment) on each vehicle's files is rpe's per vehicle:
    translation part to 1e-6 m, rotation angle to 1e-9 rad. evo's default (consecutive pairs
    0→δ, δ→2δ, …) is rpe's only at δ = 1; rpe scores every pair (evo's all_pairs)."""
    pytest.importorskip("evo")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    log, est, written = exported
    m = rpe(est, log, delta=delta)
    for i, (truth, estimate_file) in enumerate(zip(written.truth, written.estimate, strict=True)):
        ref, traj = sync.associate_trajectories(
            file_interface.read_tum_trajectory_file(str(truth)),
            file_interface.read_tum_trajectory_file(str(estimate_file)),
        )
        errors = {}
        for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_rad):
            evo_rpe = metrics.RPE(relation, delta=delta, delta_unit=metrics.Unit.frames, all_pairs=all_pairs)
            evo_rpe.process_data((ref, traj))
            errors[relation] = np.asarray(evo_rpe.error)
        translation = errors[metrics.PoseRelation.translation_part]
        assert translation.size == m["vehicle_pairs"][i]
        assert math.sqrt(np.mean(translation**2)) == pytest.approx(m["vehicle_position"][i], abs=1e-6)
        rotation = errors[metrics.PoseRelation.rotation_angle_rad]
        assert math.sqrt(np.mean(rotation**2)) == pytest.approx(m["vehicle_heading"][i], abs=1e-9)
    assert m["position"] > 1e-3 and m["heading"] > 1e-5  # a real estimate: not a comparison of zeros


# --- the benchmark's RPE columns ----------------------------------------------------------


@pytest.mark.slow
def test_benchmark_rows_carry_the_rpe_of_the_estimate(tmp_path):
    """run_experiment's rpe_* columns are metrics.rpe of the estimate over the spec's rpe_delta,
    and `gtpslam benchmark --rpe-delta` sets it; the results, the summary and both tables show it."""
    import agents
    import estimators
    from gtpslam_env import cli
    from gtpslam_env.benchmark import read_table, run_benchmark

    spec = cli.benchmark.benchmark_spec(
        cli.build_parser().parse_args(
            ["benchmark", "--noise", "0.3", "--runs", "1", "--estimators", "prediction", "--rpe-delta", "5"]
        )
    )
    assert spec.rpe_delta == 5 and spec.fingerprint() != replace(spec, rpe_delta=1).fingerprint()
    exp = spec.experiments()[0]
    result = run_benchmark(spec, tmp_path / "bench", workers=1, progress=False)
    log = agents.play_episode(config=exp.config, seed=exp.seed)
    expected = rpe(estimators.make("prediction").estimate(log.problem()), log, delta=5)
    row = read_table(result["paths"]["results"])[0]
    assert row["rpe_delta"] == 5 and expected["position"] > 0.01
    assert row["rpe_position"] == pytest.approx(expected["position"], rel=1e-12)
    assert row["rpe_heading"] == pytest.approx(expected["heading"], rel=1e-12)
    summary = read_table(result["paths"]["summary"])[0]
    assert summary["rpe_position_median"] == pytest.approx(expected["position"], rel=1e-12)
    assert summary["rpe_delta"] == 5 and summary["rpe_position_ci_low"] <= summary["rpe_position_median"]
    md = result["paths"]["summary_md"].read_text()
    assert "Vehicle relative pose error [m] over δ = 5 step(s)" in md and f"{expected['position']:.3f} [" in md


def test_summary_tables_show_the_rpe_beside_the_rmse():
    from gtpslam_env.benchmark import summarise
    from gtpslam_env.benchmark.tables import format_markdown, format_summary

    def row(run, rpe_position=None):
        r = {"noise_std": 0.1, "run": run, "seed": run, "estimator": "e", "status": "ok", "position": 1.0 + run}
        r.update(landmark=0.5, ego_position=0.2, heading=0.01, wall_time=0.1)
        return r if rpe_position is None else {**r, "rpe_position": rpe_position, "rpe_heading": 0.001, "rpe_delta": 1}

    values = [0.02, 0.03, 0.05, 0.04]
    summary = summarise([row(run, v) for run, v in enumerate(values)])
    assert summary[0]["rpe_position_median"] == pytest.approx(0.035) and summary[0]["rpe_delta"] == 1
    assert summary[0]["rpe_heading_median"] == pytest.approx(0.001)
    header, line = format_summary(summary).splitlines()
    assert "RPE δ=1 [m], 95% CI" in header
    assert header.index("vehicle RMSE") < header.index("RPE δ=1") < header.index("landmark RMSE")
    assert f"0.035 [{summary[0]['rpe_position_ci_low']:.3f}, {summary[0]['rpe_position_ci_high']:.3f}]" in line
    assert "over δ = 1 step(s)" in format_markdown(summary)
    old = summarise([row(run) for run in range(4)])  # rows written before the RPE columns
    assert math.isnan(old[0]["rpe_position_median"]) and math.isnan(old[0]["rpe_delta"])
    assert "relative pose error" not in format_markdown(old) and "RPE δ=? [m]" in format_summary(old)


@pytest.mark.parametrize("delta", [0, 2.0, True])
def test_a_bad_rpe_delta_is_refused_before_any_run(delta):
    from gtpslam_env.benchmark import BenchmarkError, BenchmarkSpec

    with pytest.raises(BenchmarkError, match=rf"rpe_delta = {delta!r} is invalid: expected a whole number of steps"):
        BenchmarkSpec(rpe_delta=delta)


def test_the_default_rpe_delta_keeps_the_fingerprint():
    from gtpslam_env.benchmark import BenchmarkSpec

    assert BenchmarkSpec(rpe_delta=1).fingerprint() == BenchmarkSpec().fingerprint()
