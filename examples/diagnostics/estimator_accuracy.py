"""Per-seed accuracy and time of the game estimators, to compare a solver change before and after.

For each world (``default``: the paper's dense sensing; ``sparse``: the sparse preset's
SPARSE_SENSING, inter-vehicle returns cut to 15 m and a 120° forward field of view), each σ and
each seed: vehicle, landmark and ego position RMSE [m], LM iterations and wall time [s] of each
estimator, then the medians. Timings are wall time on this machine (noisy if it is shared).

    python examples/diagnostics/estimator_accuracy.py --seeds 6 --noise 0.05 0.5 --estimators gtp-slam potential
    python examples/diagnostics/estimator_accuracy.py --json /tmp/after.json --compare /tmp/before.json

``--json`` writes every per-seed row; ``--compare`` prints, per row, the change against an
earlier ``--json`` file (the largest vehicle and landmark RMSE change, in mm).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import agents
import estimators
from gtpslam_env.atomic import atomic_write_text
from gtpslam_env.benchmark import SPARSE_SENSING
from gtpslam_env.metrics import rmse

WORLDS = {"default": {}, "sparse": SPARSE_SENSING}
FIELDS = ("position", "landmark", "ego_position")


def measure(specs, noise, seeds, worlds) -> list[dict]:
    built = [(spec, estimators.make(spec)) for spec in specs]
    rows = []
    for world in worlds:
        for sigma in noise:
            logs = [agents.play_episode(config={**WORLDS[world], "noise_std": sigma}, seed=s) for s in range(seeds)]
            for spec, est in built:
                for seed, log in enumerate(logs):
                    e = estimators.run(est, log).estimate
                    m = rmse(e, log)
                    rows.append(
                        {
                            "world": world,
                            "noise_std": sigma,
                            "estimator": spec,
                            "seed": seed,
                            **{f: float(m[f]) for f in FIELDS},
                            "lm_iterations": int(e.diagnostics.lm_iterations),
                            "wall_time": float(e.diagnostics.wall_time),
                        }
                    )
    return rows


def _key(r: dict) -> tuple:
    return r["world"], r["noise_std"], r["estimator"], r["seed"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=6, help="seeds 0..n-1 (default 6)")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.05, 0.5])
    parser.add_argument("--worlds", nargs="+", choices=sorted(WORLDS), default=list(WORLDS))
    parser.add_argument("--estimators", nargs="+", default=["gtp-slam", "potential"])
    parser.add_argument("--json", type=Path, default=None, help="write the per-seed rows here")
    parser.add_argument("--compare", type=Path, default=None, help="an earlier --json file to compare against")
    args = parser.parse_args()
    rows = measure(args.estimators, args.noise, args.seeds, args.worlds)
    before = {}
    if args.compare is not None:
        before = {_key(r): r for r in json.loads(args.compare.read_text())}
    print(f"{'world':<8}{'sigma':>6}  {'estimator':<22}{'seed':>5}{'veh':>9}{'lm':>9}{'ego':>9}{'LM it':>7}{'time':>8}")
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(_key(r)[:3], []).append(r)
        diff = ""
        if _key(r) in before:
            b = before[_key(r)]
            diff = "  Δ veh {:+.2f} mm, Δ lm {:+.2f} mm".format(
                1e3 * (r["position"] - b["position"]), 1e3 * (r["landmark"] - b["landmark"])
            )
        print(
            f"{r['world']:<8}{r['noise_std']:>6.2f}  {r['estimator']:<22}{r['seed']:>5}{r['position']:>9.4f}"
            f"{r['landmark']:>9.4f}{r['ego_position']:>9.4f}{r['lm_iterations']:>7d}{r['wall_time']:>8.3f}{diff}"
        )
    print("medians")
    for (world, sigma, spec), group in groups.items():
        med = {f: float(np.median([r[f] for r in group])) for f in (*FIELDS, "lm_iterations", "wall_time")}
        print(
            f"{world:<8}{sigma:>6.2f}  {spec:<22}{'':>5}{med['position']:>9.4f}{med['landmark']:>9.4f}"
            f"{med['ego_position']:>9.4f}{med['lm_iterations']:>7.0f}{med['wall_time']:>8.3f}"
        )
    if args.json is not None:
        atomic_write_text(args.json, json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
