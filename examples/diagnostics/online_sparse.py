"""gtp-slam-online against the batch gtp-slam under sparse sensing (the sparse preset's SPARSE_SENSING).

For each seed: a Nash episode (open-loop drivers) at one σ, the batch estimate, and the online
run of its log (estimators.run). Prints the final vehicle RMSE of both and their largest
state difference, whether the last step fell back to the batch's start fixed point, the
filtered vehicle RMSE (each step's estimate of x_k right after step k), the episode's total
update time and median latency, and each certification's time and IBR rounds. Timings are wall
time on this machine; run it alone.

    python examples/diagnostics/online_sparse.py --noise 0.5 --seeds 0 1 2 3
    python examples/diagnostics/online_sparse.py --noise 0.5 --seeds 1 2 --certify-every 10
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import agents
import estimators
from gtpslam_env.benchmark import SPARSE_SENSING
from gtpslam_env.metrics import rmse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--noise", type=float, default=0.5)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--horizon", type=int, default=None, help="steps (default: the whole road)")
    parser.add_argument("--certify-every", type=int, default=50)
    args = parser.parse_args()
    config = {"noise_std": args.noise, **SPARSE_SENSING}
    if args.horizon is not None:
        config["horizon"] = args.horizon
    for seed in args.seeds:
        log = agents.play_episode(config=config, seed=seed)
        t0 = time.perf_counter()
        batch = estimators.run("gtp-slam", log).estimate
        batch_time = time.perf_counter() - t0
        run = estimators.run(f"gtp-slam-online:certify_every={args.certify_every}", log).online
        err = np.hypot(*(run.filtered[..., :2] - log.states[..., :2]).transpose(2, 0, 1))
        diff = np.abs(run.estimate.states[..., :2] - batch.states[..., :2]).max()
        latencies = np.asarray(run.latencies)
        print(
            f"seed {seed}: vehicle RMSE batch {rmse(batch, log)['position']:.3f} m, online "
            f"{rmse(run.estimate, log)['position']:.3f} m (largest difference {diff:.3f} m); fallback "
            f"{run.updates[-1].get('start_fallback')}; filtered {np.sqrt(np.mean(err**2)):.3f} m; "
            f"online {latencies.sum():.1f} s (median {1e3 * np.median(latencies):.1f} ms), batch {batch_time:.1f} s"
        )
        certified = [(k, u) for k, u in enumerate(run.updates) if "certify_time" in u]
        updates = sum(t for t, u in zip(latencies, run.updates, strict=True) if "certify_time" not in u)
        print(
            f"  updates without certification {updates:.1f} s; certifications: "
            + ", ".join(f"step {k} {u['certify_time']:.2f} s ({u['ibr_rounds']} IBR rounds)" for k, u in certified)
        )


if __name__ == "__main__":
    main()
