"""``gtpslam speed scale``: one row per N with every timing, ratios to the first N."""

from __future__ import annotations

from gtpslam_env.speed import scale


def test_scale_measures_every_column_and_prints_ratios():
    rows = scale.measure(vehicles=(2, 3), seeds=1, specs=("bundle-adjustment",))
    assert [r["vehicles"] for r in rows] == [2, 3]
    for r in rows:
        assert all(r[k] > 0 for k in ("nash", "bundle-adjustment", "bundle-adjustment CPU", "env_step"))
    table = scale.format_table(rows, ["bundle-adjustment"]).splitlines()
    assert "env_step [ms]" in table[0] and "bundle-adjustment CPU [s]" in table[0] and len(table) == 4
    assert table[2].split()[2] == "1.00"  # the first N's ratio to itself
