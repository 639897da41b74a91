"""``gtpslam speed scale``: one row per N with every timing, ratios to the first N."""

from __future__ import annotations

import pytest

from gtpslam_env.speed import scale


def test_scale_measures_every_column_and_prints_ratios():
    rows = scale.measure(vehicles=(2, 3), seeds=1, specs=("bundle-adjustment",))
    assert [r["vehicles"] for r in rows] == [2, 3]
    for r in rows:
        assert all(r[k] > 0 for k in ("nash", "bundle-adjustment", "bundle-adjustment CPU", "env_step"))
    table = scale.format_table(rows, ["bundle-adjustment"]).splitlines()
    assert "env_step [ms]" in table[0] and "bundle-adjustment CPU [s]" in table[0] and len(table) == 4
    assert table[2].split()[3] == "1.00"  # the first N's ratio to itself (after N, seeds, the nash time)
    assert all(r["bundle-adjustment its"] >= 1 for r in rows)
    breakdown = scale.format_breakdown(rows, ["bundle-adjustment"]).splitlines()
    assert "its" in breakdown[0] and len(breakdown) == 3 and breakdown[1].split()[-1] == "1.00x"


def test_scale_keeps_the_fastest_of_repeats_and_reports_each_seed():
    per_seed: dict = {}
    rows = scale.measure(vehicles=(2, 3), seeds=[0, 1], specs=("bundle-adjustment",), repeats=2, per_seed=per_seed)
    assert sorted(per_seed) == [("bundle-adjustment", 0), ("bundle-adjustment", 1)]
    for n, row in zip((2, 3), rows, strict=True):
        cpus = [per_seed[("bundle-adjustment", s)][n] for s in (0, 1)]
        assert row["bundle-adjustment CPU"] == pytest.approx(sorted(cpus)[0] / 2 + sorted(cpus)[1] / 2)
    lines = scale.format_per_seed(per_seed, ["bundle-adjustment"]).splitlines()
    assert len(lines) == 2 and lines[0].startswith("bundle-adjustment, seed 0: N = 2:") and "(1.00x)" in lines[0]
    ratio = per_seed[("bundle-adjustment", 1)][3] / per_seed[("bundle-adjustment", 1)][2]
    assert lines[1].endswith(f"({ratio:.2f}x)")
    with pytest.raises(ValueError, match="repeats must be >= 1"):
        scale.measure(vehicles=(2,), seeds=1, specs=("bundle-adjustment",), repeats=0)


def test_repeats_keep_the_fastest_cpu_time(monkeypatch):
    """The estimates' CPU times cycle 5, 2, 7 s (a stand-in clock): with three repeats the 2 s one is kept."""
    clock = {"now": 0.0, "calls": 0}
    durations = [5.0, 2.0, 7.0]

    def fake_process_time():
        clock["calls"] += 1
        if clock["calls"] % 2 == 0:  # the end of an estimate
            clock["now"] += durations[(clock["calls"] // 2 - 1) % 3]
        return clock["now"]

    monkeypatch.setattr(scale.time, "process_time", fake_process_time)
    rows = scale.measure(vehicles=(2,), seeds=1, specs=("bundle-adjustment",), repeats=3)
    assert rows[0]["bundle-adjustment CPU"] == 2.0 and rows[0]["bundle-adjustment"] > 0


def test_scale_takes_a_list_of_seeds():
    rows = scale.measure(vehicles=(2,), seeds=[1], specs=("bundle-adjustment",))
    assert rows[0]["seeds"] == 1 and rows[0]["bundle-adjustment"] > 0


@pytest.mark.slow
def test_a_seed_whose_drivers_cannot_play_is_left_out_and_named(monkeypatch):
    import agents

    play = agents.play_episode

    def failing_seed_1(*args, seed, **kwargs):
        if seed == 1:
            raise agents.FeedbackNashError(seed, 0, "the open-loop equilibrium (ibr) did not converge")
        return play(*args, seed=seed, **kwargs)

    monkeypatch.setattr(agents, "play_episode", failing_seed_1)
    skipped: list = []
    rows = scale.measure(vehicles=(2,), seeds=2, specs=("bundle-adjustment",), skipped=skipped)
    assert rows[0]["seeds"] == 1 and rows[0]["bundle-adjustment"] > 0
    assert [s[:2] for s in skipped] == [(2, 1)] and "seed 1, step 0" in skipped[0][2]
    assert scale.format_table(rows, ["bundle-adjustment"]).splitlines()[2].split()[1] == "1"


def test_no_seed_that_can_play_is_an_error(monkeypatch):
    import agents

    def never(*args, seed, **kwargs):
        raise agents.FeedbackNashError(seed, 0, "did not converge")

    monkeypatch.setattr(agents, "play_episode", never)
    with pytest.raises(RuntimeError, match="no seed of 0..0 could play"):
        scale.measure(vehicles=(2,), seeds=1, specs=("bundle-adjustment",))
