"""Speed benchmarks (``gtpslam speed env|solver|estimators|online``): scripts that print figures."""
