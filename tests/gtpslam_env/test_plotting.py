"""The `gtpslam estimate --plot` figure: its title and legend are both visible."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from gtpslam_env.plotting import estimate_figure, plot_estimate
from tests.helpers import run_parallel


@pytest.mark.slow
def test_title_and_legend_do_not_overlap_and_fit_the_figure(tmp_path):
    _, log = run_parallel(config={"horizon": 20}, seed=0)
    estimate = SimpleNamespace(states=log.states + 0.3, landmarks=log.landmarks[log.measured_landmarks()] + 0.2)
    fig = estimate_figure(estimate, log, title="gtp-slam: vehicle RMSE 0.3 m, landmark RMSE 0.2 m")
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    title = fig._suptitle.get_window_extent(renderer)
    legend = fig.axes[0].get_legend().get_window_extent(renderer)
    page = fig.bbox
    assert not title.overlaps(legend), (title, legend)
    assert title.y0 > legend.y1  # the title above the legend
    for box in (title, legend):
        assert page.x0 <= box.x0 and box.x1 <= page.x1 and page.y0 <= box.y0 and box.y1 <= page.y1
    path = plot_estimate(estimate, log, tmp_path / "estimate.png", title="t")
    assert path.stat().st_size > 10_000
