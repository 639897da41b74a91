"""Estimation datasets: fixed splits of Nash-driver episodes, with the truth held back for ``test``.

:func:`make_dataset` (``gtpslam dataset make``) plays ``episodes`` episodes at each noise level σ
of a scenario, with the split's seeds (:mod:`gtpslam_env.datasets.seeds`), and writes:

- ``train``: ``DIR/manifest.json`` and ``DIR/<id>.npz``, one full episode log each
  (:class:`~gtpslam_env.log.EpisodeLog`, truth included), the seeds in the manifest;
- ``test``: two parts, each a folder with its own ``manifest.json``:

  - ``DIR/public/<id>.npz``: the problem each estimator sees (:mod:`~gtpslam_env.datasets.problem_io`:
    measurements, the told game, the initial-state prior; no states, controls, landmark
    positions, true objectives or seeds anywhere in its files);
  - ``DIR/truth/<id>.npz``: the episode's full log, for scoring (:mod:`~gtpslam_env.datasets.score`),
    and the seeds in its manifest. A host publishes ``public/`` and keeps ``truth/``.

Episode ids are ``sigma<σ:.4f>_ep<index:04d>``. A manifest records the schema, the split and
part, the scenario, the noise levels, the drivers, the config (the overrides given and each
σ's full validated config), the package versions, the code fingerprint
(:func:`gtpslam_env.benchmark.sweep.code_fingerprint`) and each file's SHA-256; its
``dataset_id`` is the hash of the public files' hashes, which names the dataset in a
leaderboard row. Every file is written atomically.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import os
import platform
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gtpslam_env.atomic import atomic_write_text
from gtpslam_env.datasets.problem_io import read_problem, write_problem
from gtpslam_env.datasets.seeds import SPLITS, sigma_key, split_seeds
from gtpslam_env.log import EpisodeLog, LogFormatError
from gtpslam_env.problem import Problem

SCHEMA = "gtpslam-env/dataset"
SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
PARTS = ("full", "public", "truth")  # train: full; test: public + truth
VERSION_PACKAGES = ("gtpslam-env", "numpy", "gtsam", "gymnasium", "highway-env", "pettingzoo")


class DatasetError(ValueError):
    """A bad dataset request, or a dataset folder that is not one (names the file and what is wrong)."""


@dataclass(frozen=True)
class Made:
    """What :func:`make_dataset` wrote: the folders of its parts (``full``, or ``public`` and ``truth``)."""

    parts: dict[str, Path]
    manifests: dict[str, dict[str, Any]]


def episode_id(noise_std: float, index: int) -> str:
    """The id of episode ``index`` at ``noise_std``: ``sigma<σ:.4f>_ep<index:04d>``."""
    return f"sigma{float(noise_std):.4f}_ep{int(index):04d}"


def sha256_file(path: str | os.PathLike) -> str:
    """The SHA-256 hex digest of the file ``path``."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def versions() -> dict[str, str]:
    """The versions of Python and of :data:`VERSION_PACKAGES` (``"absent"`` for one not installed)."""
    out = {"python": platform.python_version()}
    for name in VERSION_PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def make_dataset(
    scenario: str,
    noise_levels: Sequence[float],
    episodes: int,
    split: str,
    out: str | os.PathLike,
    *,
    config: dict[str, Any] | None = None,
    drivers: str | None = None,
    secret: str = "",
    progress: Callable[[str], None] | None = None,
) -> Made:
    """Play and write a dataset split (see the module doc); returns the folders and manifests written.

    ``scenario``: a name of :data:`gtpslam_env.scenarios.SCENARIOS`; ``noise_levels``: the σ's
    (config ``noise_std``), each > 0 and distinct; ``episodes``: per σ; ``split``: ``"train"``
    or ``"test"``; ``config``: further config overrides (not ``scenario``/``noise_std``);
    ``drivers``: :func:`agents.play_episode`'s (default: the scenario's); ``secret``: mixed
    into the seeds (:mod:`~gtpslam_env.datasets.seeds`). ``progress`` is called with a line per episode.
    An existing manifest in ``out`` raises :class:`DatasetError`: write each split to a fresh folder.
    """
    from agents import play_episode
    from gtpslam_env.benchmark.presets import DRIVERS
    from gtpslam_env.benchmark.sweep import code_fingerprint
    from gtpslam_env.config import validate_config
    from gtpslam_env.scenarios import SCENARIOS

    if split not in SPLITS:
        raise DatasetError(f"split {split!r} is unknown: expected one of {', '.join(SPLITS)}")
    if scenario not in SCENARIOS:
        raise DatasetError(f"scenario {scenario!r} is unknown: expected one of {', '.join(SCENARIOS)}")
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise DatasetError(f"episodes = {episodes!r} is invalid: expected an integer >= 1 (per noise level)")
    levels = [float(s) for s in noise_levels]
    if not levels or any(not s > 0 for s in levels):
        raise DatasetError(f"noise levels {list(noise_levels)!r} are invalid: expected one or more σ > 0")
    if len({sigma_key(s) for s in levels}) != len(levels):
        raise DatasetError(f"noise levels {levels} repeat a σ: expected distinct values")
    overrides = dict(config or {})
    for key in ("scenario", "noise_std"):
        if key in overrides:
            raise DatasetError(f"config[{key!r}] is set by the dataset's --{key.replace('_std', '')}: leave it out")
    if drivers is not None and drivers not in DRIVERS:
        raise DatasetError(f"drivers {drivers!r} are unknown: expected one of {', '.join(DRIVERS)}")
    drivers = drivers or SCENARIOS[scenario].drivers
    configs = {s: validate_config({**overrides, "scenario": scenario, "noise_std": s}) for s in levels}
    out = Path(out)
    parts = {"full": out} if split == "train" else {"public": out / "public", "truth": out / "truth"}
    for folder in parts.values():
        if (folder / MANIFEST).exists():
            raise DatasetError(f"{folder / MANIFEST} exists: write the split to a new folder")
    seeds = split_seeds(split, scenario, levels, episodes, secret)
    entries: dict[str, list[dict[str, Any]]] = {part: [] for part in parts}
    for n, seed in enumerate(seeds):
        sigma, index = levels[n // episodes], n % episodes
        eid = episode_id(sigma, index)
        log = play_episode(config=configs[sigma], seed=seed, drivers=drivers)
        base = {"id": eid, "noise_std": sigma, "index": index, "file": f"{eid}.npz", "steps": log.steps}
        if split == "train":
            path = log.save(parts["full"] / f"{eid}.npz")
            entries["full"].append({**base, "seed": seed, "sha256": sha256_file(path)})
        else:
            path = write_problem(log.problem(), parts["public"] / f"{eid}.npz", config=configs[sigma])
            entries["public"].append({**base, "sha256": sha256_file(path)})
            truth = log.save(parts["truth"] / f"{eid}.npz")
            entries["truth"].append({**base, "seed": seed, "sha256": sha256_file(truth)})
        if progress is not None:
            progress(f"{eid}: {log.steps} steps, finish steps {log.finish_steps.tolist()}")
    public = entries.get("public", entries.get("full"))
    dataset_id = hashlib.sha256("".join(e["sha256"] for e in public).encode()).hexdigest()[:16]
    common = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "dataset_id": dataset_id,
        "name": f"{scenario}/{split}",
        "split": split,
        "scenario": scenario,
        "noise_levels": levels,
        "episodes_per_level": episodes,
        "drivers": drivers,
        "observer": int(configs[levels[0]]["observer"]),
        "config": overrides,
        "configs": {f"{s:.4f}": configs[s] for s in levels},
        "seed_derivation": "gtpslam_env.datasets.seeds v1" + (" with a secret" if secret else ""),
        "versions": versions(),
        "code": code_fingerprint(),
    }
    manifests: dict[str, dict[str, Any]] = {}
    for part in ("full", "public", "truth"):  # public first: truth records its hash
        if part not in parts:
            continue
        manifest = {**common, "part": part, "episodes": entries[part]}
        if part == "truth":
            manifest["public_manifest_sha256"] = sha256_file(parts["public"] / MANIFEST)
        atomic_write_text(parts[part] / MANIFEST, json.dumps(manifest, indent=2) + "\n")
        manifests[part] = manifest
    return Made(parts=parts, manifests=manifests)


def load_manifest(folder: str | os.PathLike, part: str | None = None) -> dict[str, Any]:
    """The manifest of the dataset part in ``folder``, checked (schema, version, fields, ``part`` if given).

    ``folder`` may also be a test split's root (holding ``public/`` and ``truth/``) when
    ``part`` is given. :class:`DatasetError` names the file and what is wrong."""
    folder = Path(folder)
    if part in ("public", "truth") and not (folder / MANIFEST).exists() and (folder / part / MANIFEST).exists():
        folder = folder / part
    path = folder / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise DatasetError(f"{path} does not exist: {folder} is not a dataset part") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"cannot read {path}: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}:{exc.lineno}: not valid JSON: {exc.msg}") from exc
    if not isinstance(manifest, dict) or manifest.get("schema") != SCHEMA:
        raise DatasetError(f"{path} is not a gtpslam-env dataset manifest")
    if manifest.get("version") != SCHEMA_VERSION:
        raise DatasetError(f"{path} has dataset version {manifest.get('version')!r}, expected {SCHEMA_VERSION}")
    if manifest.get("part") not in PARTS or not isinstance(manifest.get("episodes"), list):
        raise DatasetError(f"{path}: 'part' must be one of {', '.join(PARTS)} and 'episodes' a list")
    if part is not None and manifest["part"] != part and not (part == "truth" and manifest["part"] == "full"):
        raise DatasetError(f"{path} is the {manifest['part']!r} part of a dataset, expected the {part!r} part")
    for n, e in enumerate(manifest["episodes"]):
        if not isinstance(e, dict) or not {"id", "noise_std", "file", "sha256", "steps"} <= set(e):
            raise DatasetError(f"{path}: episode entry {n} lacks one of id, noise_std, file, sha256, steps")
    manifest["folder"] = str(folder)
    return manifest


def _checked_file(manifest: dict[str, Any], entry: dict[str, Any], verify: bool) -> Path:
    path = Path(manifest["folder"]) / entry["file"]
    if not path.is_file():
        raise DatasetError(f"{path} is missing: the manifest lists episode {entry['id']!r}")
    if verify and sha256_file(path) != entry["sha256"]:
        raise DatasetError(f"{path} does not match its SHA-256 in {Path(manifest['folder']) / MANIFEST}: changed")
    return path


def load_problems(folder: str | os.PathLike, verify: bool = True) -> dict[str, Problem]:
    """The problems of a dataset part, by episode id: a ``public`` part's problem files, or a
    ``full``/``truth`` part's logs' :meth:`~gtpslam_env.log.EpisodeLog.problem` (equal content).
    ``verify``: check each file's SHA-256 against the manifest first."""
    manifest = load_manifest(folder)
    if manifest["part"] == "public":
        return {e["id"]: read_problem(_checked_file(manifest, e, verify)) for e in manifest["episodes"]}
    return {eid: log.problem() for eid, log in load_logs(folder, verify).items()}


def load_logs(folder: str | os.PathLike, verify: bool = True) -> dict[str, EpisodeLog]:
    """The episode logs (truth included) of a ``train`` split or a ``test`` split's ``truth`` part, by id."""
    manifest = load_manifest(folder, part="truth")
    out = {}
    for e in manifest["episodes"]:
        path = _checked_file(manifest, e, verify)
        try:
            out[e["id"]] = EpisodeLog.load(path)
        except LogFormatError as exc:
            raise DatasetError(str(exc)) from exc
    return out
