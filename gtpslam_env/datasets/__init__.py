"""Datasets and the leaderboard protocol (``gtpslam dataset``, ``gtpslam score``, ``gtpslam leaderboard``).

- :mod:`~gtpslam_env.datasets.seeds`: the splits' seeds, a documented derivation disjoint from
  the benchmark's and from each other;
- :mod:`~gtpslam_env.datasets.make`: :func:`make_dataset` writes a ``train`` split (full
  episode logs) or a ``test`` split (a public part of problems, no truth in its files, and a
  truth part for scoring), with manifests; :func:`load_problems`, :func:`load_logs` read them;
- :mod:`~gtpslam_env.datasets.problem_io`: problem files (:func:`read_problem` gives a
  :class:`~gtpslam_env.problem.Problem` every estimator takes);
- :mod:`~gtpslam_env.datasets.submission`: the submission format (``gtpslam export``'s TUM
  files and ``landmarks.csv``), :func:`write_submission`, :func:`read_submission`;
- :mod:`~gtpslam_env.datasets.score`: :func:`score_submission` (a leaderboard row) and
  :func:`leaderboard` (markdown);
- :mod:`~gtpslam_env.datasets.nash_minari`: Minari datasets of the Nash drivers (needs the
  ``datasets`` extra, ``pip install "gtpslam-env[datasets]"``).

See ``docs/datasets.md`` for the protocol.
"""

from __future__ import annotations

from gtpslam_env.datasets.make import DatasetError, episode_id, load_logs, load_manifest, load_problems, make_dataset
from gtpslam_env.datasets.problem_io import ProblemFormatError, read_problem, write_problem
from gtpslam_env.datasets.score import leaderboard, read_row, score_submission, write_row
from gtpslam_env.datasets.seeds import SPLITS, split_seed
from gtpslam_env.datasets.submission import SubmissionError, read_submission, write_submission

__all__ = [
    "SPLITS",
    "DatasetError",
    "ProblemFormatError",
    "SubmissionError",
    "episode_id",
    "leaderboard",
    "load_logs",
    "load_manifest",
    "load_problems",
    "make_dataset",
    "read_problem",
    "read_row",
    "read_submission",
    "score_submission",
    "split_seed",
    "write_problem",
    "write_row",
    "write_submission",
]
