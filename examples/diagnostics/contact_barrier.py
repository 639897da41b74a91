"""What the contact barrier changes in a scenario's world: each episode with it (the suite's default)
against the same seed with it off (``contact=None``).

Per seed it prints the closest approach of the episode without the barrier in units of the contact
ellipse (``c``; below 1 the barrier acts), whether either episode had a collision, and the largest
difference of the two episodes' true states. Seeds are the benchmark's (``--seed``, ``--noise``,
runs ``0 … --runs − 1``, as ``gtpslam benchmark`` draws them), or ``--seeds`` (a list, as
``gtpslam scenario --collision-seeds``). Example::

    PYTHONPATH=. python examples/diagnostics/contact_barrier.py merge --runs 3
    PYTHONPATH=. python examples/diagnostics/contact_barrier.py dense --seeds 41,95
"""

from __future__ import annotations

import argparse

import numpy as np

import agents
from gtpslam_env import game as game_terms
from gtpslam_env.benchmark.experiment import experiment_seed
from gtpslam_env.config import validate_config
from gtpslam_env.interaction import episode_events
from gtpslam_env.scenario import make_scenario


def closest_contact(states: np.ndarray, game: game_terms.Game) -> float:
    """The smallest contact-ellipse distance ``c`` of any pair at any step of ``states`` ``(N, K+1, 3)``."""
    i, j = np.triu_indices(states.shape[0], 1)
    angle = None if game.road_frames is None else game_terms.pair_angle(game.road_frames[i], game.road_frames[j])
    along, across = game_terms._along_across(states[i], states[j], angle)
    return float(np.hypot(along / game.contact_length, across / game.contact_width).min())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("scenario")
    parser.add_argument("--seed", type=int, default=0, help="the benchmark's base seed")
    parser.add_argument("--noise", type=float, default=0.1, help="the benchmark's noise level of the seeds")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seeds", default=None, help="comma-separated episode seeds instead of the benchmark's")
    args = parser.parse_args()
    if args.seeds:
        seeds = [int(s) for s in args.seeds.split(",")]
    else:
        seeds = [experiment_seed(args.seed, args.noise, run) for run in range(args.runs)]
    config = validate_config({"scenario": args.scenario})
    if config["contact"] is None:
        raise SystemExit(f"scenario {args.scenario!r} has no contact barrier (config['contact'] is None)")
    print(f"{'seed':>11} {'min c (off)':>11} {'collide on':>10} {'collide off':>11} {'max |Δx| [m]':>13}")
    for seed in seeds:
        on = agents.play_episode(config={"scenario": args.scenario}, seed=seed)
        off = agents.play_episode(config={"scenario": args.scenario, "contact": None}, seed=seed)
        scenario = make_scenario(config, seed)
        c = closest_contact(off.states, scenario.true_game)
        hit_on = episode_events(on, scenario)[0]
        hit_off = episode_events(off, scenario)[0]
        diff = float(np.abs(on.states - off.states).max())
        print(f"{seed:>11} {c:>11.3f} {hit_on!s:>10} {hit_off!s:>11} {diff:>13.3g}", flush=True)


if __name__ == "__main__":
    main()
