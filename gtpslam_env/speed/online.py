"""Online estimator speed: per-step update latency against batch re-solves from scratch.

Each online estimator's update latency on one Nash episode of the default scenario,
against re-solving its batch counterpart from scratch on the problem cut at a few steps
(K/4, K/2, 3K/4, K), and the whole episode online against three batch solves; with
``--accuracy``, the final and filtered RMSE against the batch estimator over several
seeds and noise levels.

    python -m gtpslam_env speed online [--seed 0] [--noise 0.05] [--repeats 3] [--horizon K]
        [--estimators NAME[:key=value,...] ...] [--accuracy [--seeds 10] [--accuracy-noise 0.05 0.5]]

Times are wall clock and CPU (thread) time: on a shared machine the CPU figures are the
steadier ones. The whole-episode figure counts ``start`` and every update.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

TARGET_MEDIAN = 0.010  # [s] per-step update latency targets (issue 10)
TARGET_P95 = 0.050
TARGET_RATIO = 10.0  # batch re-solve at a step / online median
TARGET_EPISODE = 3.0  # whole episode online < this many batch solves
CUT_FRACTIONS = (0.25, 0.5, 0.75, 1.0)


def batch_counterpart(name: str) -> str | None:
    """The batch estimator an online one grows incrementally (``X-online`` → ``X``), or None."""
    import estimators

    base = name.removesuffix("-online")
    return base if base != name and base in estimators.names(kind="batch") else None


@dataclass(frozen=True)
class OnlineTiming:
    """One online run: each update's wall and CPU (thread) time [s], and the run itself."""

    wall: np.ndarray  # (K+1,)
    cpu: np.ndarray  # (K+1,)
    start_wall: float  # start(): what the estimator prepares before the first step
    start_cpu: float
    run: object  # estimators.online.OnlineRun


def time_online(spec: str, log, repeats: int) -> OnlineTiming:
    """The quietest of ``repeats`` runs (least total wall time) of the online estimator ``spec``
    (``name`` or ``name:key=value,...``) over ``log``'s problem (:func:`estimators.run`)."""
    import estimators

    problem = log.problem()
    best = None
    for _ in range(max(1, repeats)):
        run = estimators.run(estimators.make(spec), problem).online
        timing = OnlineTiming(run.latencies, run.cpu_latencies, run.start_wall, run.start_cpu, run)
        if best is None or timing.wall.sum() < best.wall.sum():
            best = timing
    return best


def time_batch(name: str, problem, repeats: int) -> tuple[float, float]:
    """Least wall and CPU time [s] of ``repeats`` from-scratch solves of ``problem`` by the batch estimator ``name``."""
    import estimators
    from gtpslam_env.solver import lm

    est = estimators.make(name)
    walls, cpus = [], []
    for _ in range(max(1, repeats)):
        # From scratch: a re-solve at a new step has a new layout, so the LM damping cache never hits.
        lm._damping.cache_clear()
        t0, c0 = time.perf_counter(), time.thread_time()
        estimators.run(est, problem)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.thread_time() - c0)
    return min(walls), min(cpus)


def _ms(x: float) -> str:
    return f"{x * 1e3:8.2f}"


def speed_report(names: Sequence[str], noise: float, seed: int, repeats: int, horizon: int | None = None) -> int:
    """Print the latency table of each online estimator in ``names`` on one episode (``horizon``
    steps, default the scenario's); returns 0."""
    import agents
    import estimators
    from gtpslam_env.problem import cut_problem

    log = agents.play_episode(config={"noise_std": noise, "horizon": horizon}, seed=seed)
    problem = log.problem()
    horizon = problem.horizon
    cuts = sorted({max(1, round(f * horizon)) for f in CUT_FRACTIONS})
    print(
        f"one Nash episode of the default scenario: seed {seed}, noise_std {noise}, "
        f"{problem.n_players} vehicles, K = {horizon}; best of {repeats} runs; times in ms (wall / CPU)"
    )
    for spec in names:
        name, _ = estimators.parse_spec(spec)
        try:
            if estimators.kind_of_object(estimators.make(spec)) != "online":
                raise estimators.EstimatorError(f"{name!r} is a batch estimator")
        except Exception as exc:  # another helper's estimator may not import yet: say so, go on
            print(f"\n{spec}: skipped, it does not load ({type(exc).__name__}: {exc})")
            continue
        batch = batch_counterpart(name)
        timing = time_online(spec, log, repeats)
        print(f"\n{spec}" + (f"  (batch counterpart: {batch})" if batch else "  (no batch counterpart)"))
        for label, lat in (("wall", timing.wall), ("cpu", timing.cpu)):
            print(
                f"  per-step update [{label:>4}]: median {_ms(np.median(lat))}  p95 {_ms(np.percentile(lat, 95))}  "
                f"max {_ms(lat.max())}  episode {_ms(lat.sum())}"
            )
        if batch is None:
            continue
        print(
            f"  {'step k':>6} {'online near k':>14} {'batch re-solve':>15} {'ratio':>7}   "
            "wall; online near k: median of the updates k-10..k; (cpu: online, batch, ratio)"
        )
        ratios = []
        for k in cuts:
            bw, bc = time_batch(batch, cut_problem(problem, k), repeats)
            ow, oc = (float(np.median(t[max(0, k - 10) : k + 1])) for t in (timing.wall, timing.cpu))
            ratios.append(bw / ow)
            print(
                f"  {k:>6} {_ms(ow):>14} {_ms(bw):>15} {bw / ow:>7.1f}   "
                f"({_ms(oc).strip()}, {_ms(bc).strip()}, {bc / oc:.1f})"
            )
        med_w = float(np.median(timing.wall))
        episode_w, episode_c = time_batch(batch, problem, repeats)
        total_w, total_c = timing.wall.sum() + timing.start_wall, timing.cpu.sum() + timing.start_cpu
        print(
            f"  whole episode online (start + every update) {_ms(total_w).strip()} ms wall ({_ms(total_c).strip()} cpu;"
            f" start {_ms(timing.start_wall).strip()}) vs one batch solve {_ms(episode_w).strip()} ms wall"
            f" ({_ms(episode_c).strip()} cpu): {total_w / episode_w:.2f} batch solves wall, {total_c / episode_c:.2f}"
            f" cpu (target < {TARGET_EPISODE:.0f})"
        )
        episode_ok = timing.wall.sum() + timing.start_wall < TARGET_EPISODE * episode_w
        print(
            f"  targets: median <= {TARGET_MEDIAN * 1e3:.0f} ms: {'yes' if med_w <= TARGET_MEDIAN else 'NO'} (wall), "
            f"p95 <= {TARGET_P95 * 1e3:.0f} ms: {'yes' if np.percentile(timing.wall, 95) <= TARGET_P95 else 'NO'}"
            f" (wall), {'yes' if np.percentile(timing.cpu, 95) <= TARGET_P95 else 'NO'} (cpu); "
            f"batch re-solve >= {TARGET_RATIO:.0f}x the online update at every cut: "
            f"{'yes' if min(ratios) >= TARGET_RATIO else 'NO'} (least {min(ratios):.1f}x, wall); "
            f"episode < {TARGET_EPISODE:.0f} batch solves: {'yes' if episode_ok else 'NO'} (wall)"
        )
        _print_relinearization(timing.run)
    return 0


def _print_relinearization(run) -> None:
    """The custom-factor linearisations per update, if the estimator reports them."""
    counts = [u.get("custom_linearizations") for u in run.updates]
    if any(c is None for c in counts):
        return
    c = np.asarray(counts, dtype=float)
    print(
        f"  CustomFactor linearisations per update: median {np.median(c):.0f}, p95 {np.percentile(c, 95):.0f}, "
        f"max {c.max():.0f}, total {c.sum():.0f}"
    )


def accuracy_report(names: Sequence[str], noise: Sequence[float], seeds: int, horizon: int | None = None) -> int:
    """Print median RMSE of each online estimator's final and filtered estimates against its batch counterpart."""
    import agents
    import estimators
    from gtpslam_env.metrics import rmse

    print(f"\naccuracy: medians over seeds 0..{seeds - 1} of Nash episodes of the default scenario")
    header = f"{'sigma':>6} {'estimator':<34} {'veh final':>9} {'veh filt':>9} {'veh batch':>9} {'final/batch':>11}"
    print(header + f" {'lm final':>9} {'lm batch':>9} {'final/batch':>11}")
    for sigma in noise:
        logs = [agents.play_episode(config={"noise_std": sigma, "horizon": horizon}, seed=s) for s in range(seeds)]
        for spec in names:
            name, _ = estimators.parse_spec(spec)
            batch = batch_counterpart(name)
            try:
                runs = [estimators.run(spec, log).online for log in logs]
            except Exception as exc:
                print(f"{sigma:>6.2f} {spec:<34} skipped ({type(exc).__name__}: {exc})")
                continue
            rows = []
            for log, run in zip(logs, runs, strict=True):
                final = rmse(run.estimate, log)
                filtered = rmse(_Trajectories(run.filtered, run.estimate.landmarks), log)
                b = rmse(estimators.run(batch, log).estimate, log) if batch else None
                nan = float("nan")
                rows.append(
                    (
                        final["position"],
                        filtered["position"],
                        b["position"] if b else nan,
                        final["landmark"],
                        b["landmark"] if b else nan,
                    )
                )
            m = np.median(np.asarray(rows), axis=0)
            print(
                f"{sigma:>6.2f} {spec:<34} {m[0]:>9.4f} {m[1]:>9.4f} {m[2]:>9.4f} {m[0] / m[2]:>11.4f}"
                f" {m[3]:>9.4f} {m[4]:>9.4f} {m[3] / m[4]:>11.4f}"
            )
    return 0


@dataclass(frozen=True)
class _Trajectories:
    states: np.ndarray
    landmarks: np.ndarray


def main(argv: Sequence[str] | None = None) -> int:
    import estimators

    parser = argparse.ArgumentParser(prog="gtpslam speed online", description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="episode seed for the latency table (default 0)")
    parser.add_argument("--noise", type=float, default=0.05, help="noise_std of that episode (default 0.05)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per timing; the quietest is shown (default 3)")
    parser.add_argument(
        "--estimators",
        nargs="+",
        default=None,
        help="online estimators: name[:key=value,...] (default: all)",
    )
    parser.add_argument("--horizon", type=int, default=None, help="steps of the episode (default: the scenario's)")
    parser.add_argument("--accuracy", action="store_true", help="also print final/filtered RMSE against batch")
    parser.add_argument("--seeds", type=int, default=10, help="episodes per noise level for --accuracy (default 10)")
    parser.add_argument("--accuracy-noise", type=float, nargs="+", default=[0.05, 0.5])
    args = parser.parse_args(argv)
    names = args.estimators or estimators.names(kind="online")
    speed_report(names, args.noise, args.seed, args.repeats, args.horizon)
    if args.accuracy:
        accuracy_report(names, args.accuracy_noise, args.seeds, args.horizon)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
