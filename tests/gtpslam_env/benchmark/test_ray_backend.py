"""The Ray backend: the same experiments on a local Ray instance give identical results."""

import pytest

from gtpslam_env.benchmark import BenchmarkSpec, read_table, run_benchmark

ray = pytest.importorskip("ray", reason="the Ray backend is an optional extra: pip install 'gtpslam-env[ray]'")


def test_ray_backend_matches_the_local_pool(tmp_path):
    spec = BenchmarkSpec(noise=(0.1, 0.5), runs=2, estimators=("potential",))
    local = run_benchmark(spec, tmp_path / "local", workers=1, progress=False)
    remote = run_benchmark(spec, tmp_path / "ray", workers=2, backend="ray", progress=False)
    assert local["timing"]["experiments_run"] == remote["timing"]["experiments_run"] == 4
    assert not ray.is_initialized()  # the backend shuts down the instance it started

    def strip(rows):  # NaN (a column the metrics do not report) compares equal to NaN here
        return [{k: "nan" if v != v else v for k, v in r.items() if k != "wall_time"} for r in rows]

    assert strip(read_table(tmp_path / "ray" / "results.csv")) == strip(read_table(tmp_path / "local" / "results.csv"))
