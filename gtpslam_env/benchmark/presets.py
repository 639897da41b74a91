"""The benchmark's presets and the settings they are built from: the paper's noise levels, sparse
sensing, the matched world, hidden driver variation, the default estimators, and the ways a
Nash episode's vehicles are driven (:data:`DRIVERS`, :func:`agents.play_episode`'s ``drivers``).

Plain data: importing it loads nothing else, so the command line, the estimators and the
agents read it without loading the benchmark.
"""

from __future__ import annotations

import math
from typing import Any

DRIVERS = ("open-loop", "feedback")  # agents.play_episode(drivers=...); the first is its default
# hidden per-driver variation of the objectives (gtpslam benchmark --driver-variation)
DRIVER_VARIATION = {"driver_lane_offset_std": 0.3, "driver_weight_std": 0.2}
PAPER_NOISE = tuple(round(0.05 * i, 2) for i in range(1, 21))
# inter-vehicle returns within 15 m and ±60° of the heading: the other vehicles are out of view for stretches
SPARSE_SENSING = {"vehicle_sensing_range": 15.0, "vehicle_field_of_view": 2 * math.pi / 3}
# The matched setting: a world that bundle adjustment's model describes exactly, in which its
# covariances must be consistent (ANEES inside the χ² bounds; tests/gtpslam_env/test_nees.py).
# - the ego alone (no other vehicle, no inter-vehicle return, no game interaction), starting on
#   its lane centre with heading 0 (no start perturbation; its x_0 is known anyway), no lane
#   change: its Nash plan is u = 0 exactly;
# - the estimator's dynamics factor is told σ = hypot(sigma_dynamics, process_noise_std)
#   (gtpslam_env.scenario): with sigma_dynamics negligible (1e-6) that is the simulator's
#   process noise, the default [0.02, 0.02, 1e-4], to a relative 1e-6 (the drivers plan with
#   that stiff a dynamics weight too: their LM then barely steers, harmless here, where the
#   plan from the lane centre is u = 0; do not perturb the start in this world);
# - the lane, heading and control-effort priors flat (σ = 1e3): the truth is not a draw from
#   them, so informative ones would act as pseudo-measurements whose errors are not what they
#   claim; the unknown controls are measured by odometry (σ 0.01 rad/s, the applied yaw rate
#   plus Gaussian noise, as the estimator models it);
# - landmark returns as always: range and bearing plus Gaussian noise of the σ the estimator
#   is given, the bearing wrapped (so is the residual), selected by the true range only.
# Tried and rejected (bundle adjustment, 50 runs each): the default lane/heading/effort priors
# (40 steps, process noise 3e-4: ANEES 0.74 at σ 0.2, 0.69 at 0.5, over-cautious); the process
# noise [3e-4, 3e-4, 3e-5] with flat priors and odometry (the along-track position is then
# pinned to millimetres while cos θ's curvature in the heading error adds a bias: ANEES 1.6 at
# σ 0.2, 5.8 at 0.5 over the full horizon); flat priors without odometry (only the step-0
# returns anchor the rotation: at σ 0.5 single runs with NEES 45–94).
MATCHED: dict[str, Any] = {
    "start_lanes": [1],
    "start_offsets": [0.0],
    "lane_changes": [],
    "initial_state_std": [0.0, 0.0, 0.0],
    "sigma_dynamics": [1e-6, 1e-6, 1e-7],
    "process_noise_std": [0.02, 0.02, 1e-4],
    "sigma_lane": 1e3,
    "sigma_heading": 1e3,
    "sigma_control": 1e3,
    "ego_odometry_std": 0.01,
}
COVARIANCE_ESTIMATORS = ("bundle-adjustment", "potential", "gtp-slam")  # those with a covariances option
PRESETS: dict[str, dict[str, Any]] = {
    # about two minutes on a 2-core machine, and still shows the comparison
    "quick": {"noise": (0.05, 0.1, 0.2, 0.35, 0.5, 0.75, 1.0), "runs": 20},
    # the paper's study (§V): 20 levels × 50 runs
    "paper": {"noise": PAPER_NOISE, "runs": 50},
    # the paper's levels and runs with sparse inter-vehicle sensing
    "sparse": {"noise": PAPER_NOISE, "runs": 50, "config": SPARSE_SENSING},
    # the consistency check: the matched world (MATCHED), covariances on
    "matched": {
        "noise": (0.05, 0.2, 0.5),
        "runs": 50,
        "config": MATCHED,
        "estimators": COVARIANCE_ESTIMATORS,
        "covariances": True,
    },
}
# `prediction` (the drivers' game with no measurements) is the degeneracy guard (stats.GUARD), `motion-priors`
# (gtp-slam without its interaction terms) the game-prior ablation (stats.ABLATION)
DEFAULT_ESTIMATORS = ("gtp-slam", "motion-priors", "bundle-adjustment", "prediction")
