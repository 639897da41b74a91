"""Speed benchmarks (``gtpslam speed env|solver|estimators|start_bias|covariance``): scripts that print figures."""
