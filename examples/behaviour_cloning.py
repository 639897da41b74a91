"""Behaviour cloning from a Minari dataset of the Nash drivers (``gtpslam/highway/nash-v0``).

Loads the dataset offline (``minari.load_dataset``, from ``--root`` or ``MINARI_DATASETS_PATH``:
write it first with ``gtpslam dataset minari --scenario highway --episodes 1000 --root DIR``),
fits a small MLP (torch) to its (observation, action) pairs by mean-squared error, and drives
the env the dataset recovers (``dataset.recover_environment()``: the registered id with the
config it was recorded with) for ``--eval-episodes`` episodes with deterministic actions, on
seeds none of the dataset's episodes used. Prints the finish rate (the ego reached the end of
the stretch: truncated at the horizon, not terminated by a collision or leaving the road),
the mean return and the normalised score (``minari.get_normalized_score``: 0 for the random
policy, 1 for the expert) next to the dataset's own expert episodes, and writes them as JSON
with ``--out``.

The observation, a ``Dict`` of ``Box`` spaces or one flat ``Box`` (whatever the env emitted),
is flattened in the space's key order and standardised with the training set's mean and
standard deviation; the action is the yaw rate, scaled to ``[-1, 1]`` by the action bound and
clipped to it at play time. Needs the ``datasets`` and ``rl`` extras (minari, torch). Example::

    gtpslam dataset minari --scenario highway --episodes 1000 --root ~/minari
    python examples/behaviour_cloning.py --root ~/minari --dataset gtpslam/highway/nash-v0
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def flatten(space: Any, observations: Any) -> np.ndarray:
    """``(T, D)`` float32: ``T`` observations of ``space`` (a ``Dict`` of ``Box`` or a ``Box``), each flattened."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Dict):
        parts = [np.asarray(observations[key], dtype=np.float32) for key in space.spaces]
        t = parts[0].shape[0]
        return np.concatenate([p.reshape(t, -1) for p in parts], axis=1)
    arr = np.asarray(observations, dtype=np.float32)
    return arr.reshape(arr.shape[0], -1)


def training_set(dataset: Any) -> tuple[np.ndarray, np.ndarray]:
    """Every step's observation (flattened) and action of ``dataset``'s episodes."""
    space = dataset.observation_space
    xs, ys = [], []
    for episode in dataset.iterate_episodes():
        obs = flatten(space, episode.observations)
        xs.append(obs[:-1])  # the observation before each action (the last one follows the final step)
        ys.append(np.asarray(episode.actions, dtype=np.float32).reshape(len(obs) - 1, -1))
    return np.concatenate(xs), np.concatenate(ys)


def fit(x: np.ndarray, y: np.ndarray, bound: float, *, hidden: int, epochs: int, seed: int) -> Any:
    """An MLP ``obs -> action / bound`` fitted by MSE with Adam; returns ``policy(obs_flat) -> action``."""
    import torch

    torch.manual_seed(seed)
    torch.set_num_threads(1)
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-6
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], hidden),
        torch.nn.ReLU(),
        torch.nn.Linear(hidden, hidden),
        torch.nn.ReLU(),
        torch.nn.Linear(hidden, y.shape[1]),
    )
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    xt = torch.as_tensor((x - mean) / std)
    yt = torch.as_tensor(y / bound)
    rng = np.random.default_rng(seed)
    batch = 256
    for epoch in range(epochs):
        order = rng.permutation(len(xt))
        total = 0.0
        for start in range(0, len(order), batch):
            idx = torch.as_tensor(order[start : start + batch])
            loss = torch.nn.functional.mse_loss(net(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        print(f"  epoch {epoch + 1}/{epochs}: training MSE {total / len(order):.3g} (action / bound)", flush=True)
    net.eval()

    def policy(obs_flat: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            out = net(torch.as_tensor((obs_flat - mean) / std)[None])[0].numpy()
        return np.clip(out * bound, -bound, bound).astype(np.float32)

    return policy


def evaluate(env: Any, policy: Any, seeds: Sequence[int]) -> dict[str, Any]:
    """Drive ``env`` with ``policy`` from each seed: returns, finish flags and the mean finish rate."""
    space = env.observation_space
    returns, finished = [], []
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        done, total, terminated = False, 0.0, False
        while not done:
            flat = flatten(
                space, {k: np.asarray(v)[None] for k, v in obs.items()} if isinstance(obs, dict) else obs[None]
            )
            obs, reward, terminated, truncated, _ = env.step(policy(flat[0]))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
        finished.append(not terminated)
    return {"returns": returns, "finished": finished, "finish_rate": float(np.mean(finished))}


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="gtpslam/highway/nash-v0", help="the Minari dataset id")
    parser.add_argument("--root", type=Path, help="the Minari datasets folder (default MINARI_DATASETS_PATH)")
    parser.add_argument("--episodes", type=int, help="train on the first N episodes only (default all)")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--hidden", type=int, default=128)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0, help="the training seed (torch, batch order)")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)

    import minari

    from gtpslam_env.datasets.nash_minari import datasets_root
    from gtpslam_env.datasets.seeds import minari_seed

    with datasets_root(args.root):
        try:
            dataset = minari.load_dataset(args.dataset)
        except Exception as exc:  # minari raises FileNotFoundError / ValueError for an absent id
            print(f"behaviour_cloning: error: cannot load {args.dataset!r}: {exc}", file=sys.stderr)
            return 2
        if args.episodes is not None:
            dataset = _first(dataset, args.episodes)
        env = dataset.recover_environment()
    start = time.perf_counter()
    x, y = training_set(dataset)
    bound = float(env.action_space.high[0])
    print(f"{args.dataset}: {dataset.total_episodes} episodes, {len(x)} steps, {x.shape[1]} features")
    policy = fit(x, y, bound, hidden=args.hidden, epochs=args.epochs, seed=args.seed)
    train_time = time.perf_counter() - start
    seeds = [minari_seed(f"{args.dataset}/bc-eval", i) for i in range(args.eval_episodes)]
    result = evaluate(env, policy, seeds)
    expert = [float(np.sum(ep.rewards)) for ep in dataset.iterate_episodes()]
    expert_finished = [not bool(ep.terminations[-1]) for ep in dataset.iterate_episodes()]
    score = minari.get_normalized_score(dataset, np.asarray(result["returns"]))
    report = {
        "dataset": args.dataset,
        "training_episodes": int(dataset.total_episodes),
        "training_steps": int(len(x)),
        "epochs": args.epochs,
        "hidden": args.hidden,
        "seed": args.seed,
        "eval_episodes": args.eval_episodes,
        "finish_rate": result["finish_rate"],
        "mean_return": float(np.mean(result["returns"])),
        "normalized_score": float(np.mean(score)),
        "expert_finish_rate": float(np.mean(expert_finished)),
        "expert_mean_return": float(np.mean(expert)),
        "ref_min_score": dataset.storage.metadata.get("ref_min_score"),
        "ref_max_score": dataset.storage.metadata.get("ref_max_score"),
        "train_seconds": train_time,
    }
    print(
        f"behaviour cloning: finish rate {report['finish_rate']:.3f} over {args.eval_episodes} episodes, "
        f"mean return {report['mean_return']:.2f}, normalised score {report['normalized_score']:.3f} "
        f"(expert in the dataset: finish rate {report['expert_finish_rate']:.3f}, return "
        f"{report['expert_mean_return']:.2f}; training {train_time:.1f} s)"
    )
    if args.out:
        from gtpslam_env.atomic import atomic_write_text

        atomic_write_text(args.out, json.dumps(report, indent=2) + "\n")
    env.close()
    return 0


def _first(dataset: Any, n: int) -> Any:
    """The dataset's first ``n`` episodes (a :class:`minari.MinariDataset` view)."""
    import minari

    ids = list(range(min(n, dataset.total_episodes)))
    return minari.MinariDataset(dataset.storage, episode_indices=np.asarray(ids))


if __name__ == "__main__":
    sys.exit(main())
