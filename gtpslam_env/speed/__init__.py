"""Speed benchmarks (``gtpslam speed env|solver|estimators|start_bias|online|covariance``): scripts
that print figures."""
