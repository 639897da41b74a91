"""Pictures of an estimate against the truth (matplotlib, imported lazily)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from gtpslam_env.atomic import atomic_open
from gtpslam_env.log import EpisodeLog


def plot_estimate(estimate, log: EpisodeLog, path: str | Path, title: str = "") -> Path:
    """Draw truth against ``estimate`` for every vehicle and landmark (:func:`estimate_figure`)
    and save it to ``path`` (png, svg, pdf: from the suffix), atomically."""
    import matplotlib.pyplot as plt

    path = Path(path)
    fig = estimate_figure(estimate, log, title)
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format=path.suffix.lstrip(".") or "png", dpi=130)
    plt.close(fig)
    return path


def estimate_figure(estimate, log: EpisodeLog, title: str = ""):
    """The matplotlib figure of truth against ``estimate``.

    Top: the road seen from above (lateral axis stretched), true tracks solid and
    estimated tracks dashed, true landmarks as circles and estimated ones as crosses
    joined by their error; its legend above it and the title (a figure title) above that.
    Bottom: each vehicle's position error over the episode.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 6.5), constrained_layout=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    truth, est = log.states, np.asarray(estimate.states)
    for i in range(truth.shape[0]):
        c = colors[i % len(colors)]
        top.plot(truth[i, :, 0], truth[i, :, 1], "-", color=c, lw=1.6, label=f"vehicle_{i} truth")
        top.plot(est[i, :, 0], est[i, :, 1], "--", color=c, lw=1.2, label=f"vehicle_{i} estimate")
        err = np.linalg.norm(est[i, :, :2] - truth[i, :, :2], axis=-1)
        bottom.plot(np.arange(len(err)) * log.dt, err, color=c, label=f"vehicle_{i}")
    lm_true = log.landmarks
    measured = np.unique(log.problem().observations.landmark_returns.landmark)
    top.scatter(lm_true[:, 0], lm_true[:, 1], facecolors="none", edgecolors="k", s=30, label="landmarks (truth)")
    if estimate.landmarks is not None and measured.size:
        lm_est = np.asarray(estimate.landmarks)[measured]
        top.scatter(lm_est[:, 0], lm_est[:, 1], marker="x", c="k", s=25, label="landmarks (estimate)")
        for a, b in zip(lm_true[measured], lm_est, strict=True):
            top.plot([a[0], b[0]], [a[1], b[1]], "k-", lw=0.6)
    edges = log.config["lane_width"] * np.array([-0.5, log.config["lanes_count"] - 0.5])
    for y in edges:
        top.axhline(y, color="0.6", lw=0.8)
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    # the legend sits just above the road axes, the title above it (constrained layout makes room for both)
    top.legend(fontsize=7, ncol=5, loc="lower center", bbox_to_anchor=(0.5, 1.02), borderaxespad=0.0)
    if title:
        fig.suptitle(title, fontsize=9)
    bottom.set_xlabel("time [s]")
    bottom.set_ylabel("position error [m]")
    bottom.grid(alpha=0.3)
    bottom.legend(fontsize=7)
    return fig
