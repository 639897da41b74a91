"""Speed benchmarks (``gtpslam speed env|solver|estimators``): scripts that print figures."""
