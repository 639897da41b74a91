"""Write ``reference_gtp_slam.npz``: the default ``gtp-slam`` estimate of the reference episode.

``reference_default.npz`` holds what the original code gave (commit 0ca6bc4): the reference
episodes and the ``gtp-slam`` and ``bundle-adjustment`` estimates of the open-loop one (σ = 0.3,
seed 50811456, the paper preset's first experiment), its ``gtp-slam`` the start fixed point then
the default (``gtp-slam:start_method=fixed-point`` now). Since 2026-12-18 the default start fit is
the Newton loop (``start_method="auto"``), so the default's own estimate is committed here, written
deliberately by this script from the current code:

    python tests/gtpslam_env/data/make_reference_gtp_slam.py

Run from the repository root. Re-write it only when the default GTP-SLAM estimate is meant to
move, and say so in the commit.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
OUT = Path(__file__).parent / "reference_gtp_slam.npz"
SPEC = "gtp-slam"  # the default, as a user names it
CONFIG = {"noise_std": 0.3}  # the reference episode (tests/gtpslam_env/test_default_reproduces.py)
SEED = 50811456


def main() -> int:
    sys.path.insert(0, str(ROOT))
    import agents
    import estimators
    from gtpslam_env.atomic import atomic_open

    log = agents.play_episode(config=CONFIG, seed=SEED)
    est = estimators.make(SPEC).estimate(log.problem())
    method = est.diagnostics.extra["start_method"]
    with atomic_open(OUT, "wb") as f:
        np.savez(f, states=est.states, landmarks=est.landmarks, start_method=np.array(method))
    print(f"wrote {OUT} ({SPEC}, start_method {method!r})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
