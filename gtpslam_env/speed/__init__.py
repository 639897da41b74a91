"""Speed benchmarks (``gtpslam speed env|solver|estimators|start_bias|online|covariance|scale``): scripts
that print figures."""
