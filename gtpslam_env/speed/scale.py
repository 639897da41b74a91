"""Scale, one run: the Nash solve, the estimators and an env step against the number of vehicles.

    python -m gtpslam_env speed scale [--vehicles 4 8 12 16] [--seeds 1 | --seed-list 0 1 4]
        [--estimators gtp-slam bundle-adjustment] [--repeats 1]

On the ``dense`` road (:mod:`gtpslam_env.scenarios`) with its first N vehicles
(:func:`gtpslam_env.scenarios.first_vehicles`), per N and seed:

- Nash solve: :func:`agents.solve_equilibrium` (IBR, the drivers' solve) of the true game;
- the episode played by those drivers (:func:`agents.play_episode`, warm-started at that solve);
- each estimator's ``estimate(log.problem())`` (after one warm-up call at the smallest N), wall
  and CPU time (the process's; on a shared machine the CPU column is the one to compare); with
  ``--repeats R`` each problem is estimated R times, the estimators taking turns, and the fastest
  wall and CPU time of each kept (the load of a shared machine changes within a run);
- an env step: the ParallelEnv stepped with zero yaw rates over one episode (no rendering), per step;
- per estimator, its LM iterations (``diagnostics.lm_iterations``) and, where it reports them
  (``diagnostics.extra["phase_times"]``: the guess, the seed prediction, the first joint solve, the
  start fixed point, the IBR certificate), the wall time of each phase: where N's time goes.

Every time is the median over seeds; the ratio columns divide by the first N's time. Per seed, each
estimator's CPU time at every N and its ratio to that seed's first N are printed too (a target such
as "N = 16 within 4× N = 4" is a per-seed statement; the ratio of medians can hide a seed). A seed whose
drivers cannot play the episode (:class:`agents.FeedbackNashError`: on the dense road at N = 16,
seeds 2 and 3, the open-loop equilibrium does not converge from the nominal starts) is left out
of that N's medians and named in the output (the ``seeds`` column counts the seeds measured).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

DEFAULT_VEHICLES = (4, 8, 12, 16)
DEFAULT_ESTIMATORS = ("gtp-slam", "bundle-adjustment")
SCENARIO = "dense"


def env_step_seconds(config: dict, seed: int) -> float:
    """Mean wall time [s] of one ParallelEnv step (zero yaw rates, the whole episode)."""
    import gtpslam_env

    env = gtpslam_env.parallel_env(config={**config, "initial_state_std": [0.0, 0.0, 0.0]})
    zero = {agent: np.zeros(1, dtype=np.float32) for agent in env.possible_agents}
    env.reset(seed=seed)
    steps, start = 0, time.perf_counter()
    while env.agents:
        env.step({agent: zero[agent] for agent in env.agents})
        steps += 1
    elapsed = time.perf_counter() - start
    env.close()
    return elapsed / max(steps, 1)


def measure(
    vehicles: Sequence[int] = DEFAULT_VEHICLES,
    seeds: int | Sequence[int] = 1,
    specs: Sequence[str] = DEFAULT_ESTIMATORS,
    scenario: str = SCENARIO,
    skipped: list[tuple[int, int, str]] | None = None,
    repeats: int = 1,
    per_seed: dict[tuple[str, int], dict[int, float]] | None = None,
) -> list[dict[str, float]]:
    """One row per N: median wall times [s] over the seeds of the solve, each estimator and an env step
    (``seeds``: how many were measured), each estimator's CPU time, LM iterations (``"<spec> its"``) and
    phase wall times (``"<spec> <phase>"``, the phases it reports). ``seeds``: a count (seeds
    ``0..seeds-1``) or the seeds themselves. ``repeats``: estimates of each problem, the estimators
    taking turns; the fastest wall and CPU time of each are kept (its phases and iterations from the
    fastest CPU run). A seed whose episode cannot be played is left out and, if ``skipped`` is given,
    appended to it as ``(N, seed, reason)``. ``per_seed``, if given, receives each estimator's CPU
    time per seed and N: ``per_seed[(spec, seed)][N]``."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats!r}")
    import agents
    import estimators
    from gtpslam_env.config import validate_config
    from gtpslam_env.scenario import make_scenario
    from gtpslam_env.scenarios import first_vehicles

    built = []
    for spec in specs:
        name, options = estimators.parse_spec(spec)
        built.append((spec, estimators.make(name, **options)))
    seed_list = list(range(seeds)) if isinstance(seeds, int) else [int(s) for s in seeds]
    rows, warmed = [], False
    for n in vehicles:
        config = validate_config(first_vehicles(scenario, int(n)))
        times: dict[str, list[float]] = {"nash": [], "env_step": []}
        for spec, _ in built:
            times[spec], times[cpu_column(spec)] = [], []
        for seed in seed_list:
            sc = make_scenario(config, seed)
            t0 = time.perf_counter()
            eq = agents.solve_equilibrium(sc.true_game)
            nash = time.perf_counter() - t0
            try:
                log = agents.play_episode(config=dict(config), seed=seed, initial=(eq.states, eq.controls))
            except agents.FeedbackNashError as exc:
                if skipped is not None:
                    skipped.append((int(n), seed, str(exc)))
                continue
            times["nash"].append(nash)
            problem = log.problem()
            fastest: dict[str, tuple[float, float, object]] = {}  # spec -> (wall, CPU, result of the fastest CPU)
            for _ in range(repeats):
                for spec, est in built:
                    if not warmed:
                        est.estimate(problem)  # imports and caches
                    t0, c0 = time.perf_counter(), time.process_time()
                    result = est.estimate(problem)
                    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                    best = fastest.get(spec)
                    if best is None:
                        fastest[spec] = (wall, cpu, result)
                    else:
                        fastest[spec] = (min(wall, best[0]), *((cpu, result) if cpu < best[1] else best[1:]))
                warmed = True
            for spec, _ in built:
                wall, cpu, result = fastest[spec]
                times[spec].append(wall)
                times[cpu_column(spec)].append(cpu)
                if per_seed is not None:
                    per_seed.setdefault((spec, seed), {})[int(n)] = cpu
                times.setdefault(f"{spec} its", []).append(float(result.diagnostics.lm_iterations))
                for phase, seconds in result.diagnostics.extra.get("phase_times", {}).items():
                    times.setdefault(f"{spec} {phase}", []).append(float(seconds))
            times["env_step"].append(env_step_seconds(dict(config), seed))
        if not times["nash"]:
            named = f"0..{seeds - 1}" if isinstance(seeds, int) else ", ".join(map(str, seed_list))
            raise RuntimeError(f"speed scale: no seed of {named} could play the {scenario!r} road at N = {n}")
        rows.append(
            {"vehicles": int(n), "seeds": len(times["nash"]), **{k: float(np.median(v)) for k, v in times.items()}}
        )
    return rows


def cpu_column(spec: str) -> str:
    """The row key of an estimator's CPU time."""
    return f"{spec} CPU"


def format_table(rows: Sequence[dict[str, float]], specs: Sequence[str]) -> str:
    """The printed table: times and ratios to the first row."""
    columns = ["nash", *specs, *(cpu_column(s) for s in specs), "env_step"]
    labels = {c: c + (" [ms]" if c == "env_step" else " [s]") for c in columns}
    head = f"{'N':>3} {'seeds':>5} " + " ".join(f"{labels[c]:>22} {'x':>5}" for c in columns)
    lines = [head, "-" * len(head)]
    first = rows[0]
    for r in rows:
        cells = [f"{r[c] * (1e3 if c == 'env_step' else 1.0):>22.3f} {r[c] / first[c]:>5.2f}" for c in columns]
        lines.append(f"{r['vehicles']:>3} {r['seeds']:>5} " + " ".join(cells))
    return "\n".join(lines)


def format_breakdown(rows: Sequence[dict[str, float]], specs: Sequence[str]) -> str:
    """Per estimator and N: its median LM iterations and the median wall time [s] of each phase it
    reports, with the ratio to the first N's (where the growth is)."""
    lines = []
    first = rows[0]
    for spec in specs:
        keys = [k for k in first if k.startswith(f"{spec} ") and k not in (cpu_column(spec),)]
        if not keys:
            continue
        labels = [k[len(spec) + 1 :] + ("" if k.endswith(" its") else " [s]") for k in keys]
        lines.append(f"{spec}: " + "  ".join(f"{lab:>20}" for lab in labels))
        for r in rows:
            cells = [f"{r.get(k, float('nan')):>13.3f} {r.get(k, float('nan')) / first[k]:>5.2f}x" for k in keys]
            lines.append(f"{'N = ' + str(r['vehicles']):>{len(spec) + 1}} " + "  ".join(cells))
    return "\n".join(lines)


def format_per_seed(per_seed: dict[tuple[str, int], dict[int, float]], specs: Sequence[str]) -> str:
    """Per estimator and seed: its CPU time [s] at each N and the ratio to that seed's first N."""
    lines = []
    for spec in specs:
        for (name, seed), by_n in sorted(per_seed.items(), key=lambda item: item[0][1]):
            if name != spec or not by_n:
                continue
            ns = sorted(by_n)
            first = by_n[ns[0]]
            cells = "  ".join(f"N = {n}: {by_n[n]:.3f} s ({by_n[n] / first:.2f}x)" for n in ns)
            lines.append(f"{spec}, seed {seed}: {cells}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="gtpslam speed scale", description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, nargs="+", default=list(DEFAULT_VEHICLES), help="the N values")
    p.add_argument("--seeds", type=int, default=1, help="seeds per N: 0..SEEDS-1 (default 1)")
    p.add_argument("--seed-list", type=int, nargs="+", default=None, help="these seeds instead of --seeds")
    p.add_argument("--estimators", nargs="+", default=list(DEFAULT_ESTIMATORS), help="estimator specs")
    p.add_argument("--repeats", type=int, default=1, help="estimates of each problem, the fastest kept (default 1)")
    args = p.parse_args(argv)
    if args.seeds < 1 or args.repeats < 1 or any(n < 1 for n in args.vehicles):
        p.error("--seeds, --repeats and --vehicles must be >= 1")
    if args.seed_list is not None and any(s < 0 for s in args.seed_list):
        p.error("--seed-list: seeds must be >= 0")
    seeds = args.seed_list if args.seed_list is not None else args.seeds
    skipped: list[tuple[int, int, str]] = []
    per_seed: dict[tuple[str, int], dict[int, float]] = {}
    rows = measure(args.vehicles, seeds, args.estimators, skipped=skipped, repeats=args.repeats, per_seed=per_seed)
    named = f"{args.seeds} seed(s)" if args.seed_list is None else "seeds " + ", ".join(map(str, args.seed_list))
    fastest = f", the fastest of {args.repeats} estimates" if args.repeats > 1 else ""
    print(f"scale on the {SCENARIO!r} road, {named} per N, one run (medians{fastest})")
    for n, seed, reason in skipped:
        print(f"N = {n}, seed {seed}: left out ({reason})")
    print(format_table(rows, args.estimators))
    print("\nLM iterations and phase wall times (medians; x: ratio to the first N)")
    print(format_breakdown(rows, args.estimators))
    print("\nper seed: CPU time and the ratio to the first N")
    print(format_per_seed(per_seed, args.estimators))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
