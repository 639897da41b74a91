"""Re-measure the values the regression tier checks against, and print them.

The regression tests (``@pytest.mark.regression``) compare what they compute on fixed seeds with
a value measured once, read from ``tests/regression/values.json`` through
``tests.helpers.check_measured(key, actual, ...)`` (or ``measured(key, actual)``). Each entry there
holds the ``value``, the ``test`` that measures it and ``how``. This script runs those tests with
``GTPSLAM_REMEASURE`` set, so that each records what it computes now instead of comparing,
adds the measurements no test makes in full (the scan of seeds 0–199 for open-loop episodes
that end early), and prints every value with its stored one. ``--write`` stores the new values.

    python tests/regression/remeasure.py                  # print: key, stored, new, change
    python tests/regression/remeasure.py --write          # and write values.json
    python tests/regression/remeasure.py KEY [KEY ...]    # only the tests of these keys

Run from the repository root. A value that moved a lot is a finding: look at it before --write.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
VALUES = ROOT / "tests" / "regression" / "values.json"


def open_loop_off_road_seeds() -> list[int]:
    """The seeds 0–199 of the default config on which an open-loop episode ends early."""
    sys.path.insert(0, str(ROOT))
    import agents

    return [s for s in range(200) if bool(agents.play_episode(seed=s, drivers="open-loop").ended_early.any())]


# measurements that a test checks only in part (it replays the seeds found here)
SCANS = {
    "feedback.open_loop_off_road_seeds": (
        open_loop_off_road_seeds,
        "tests/agents/test_feedback.py::test_feedback_drivers_do_not_drift_off_the_road",
        "seeds 0-199 of the default config, agents.play_episode(seed=s) (open-loop drivers): ended early",
    ),
}


def run_tests(keys: list[str], stored: dict, scans: dict, workers: int) -> list[dict]:
    """Run the regression tests (those of ``keys``, or all) recording their values; the records.
    The tests that replay a scan's result read the new ``scans``."""
    with tempfile.TemporaryDirectory() as tmp:
        record = Path(tmp) / "values.jsonl"
        record.touch()
        scanned = Path(tmp) / "scans.json"
        scanned.write_text(json.dumps(scans))
        tests = sorted({stored[k]["test"] for k in keys if k in stored and k not in SCANS}) if keys else []
        if keys and not tests:
            return []
        command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-m", "regression"]
        command += ["-n", str(workers)] if workers > 1 else []
        command += tests
        env = {**os.environ, "GTPSLAM_REMEASURE": str(record), "GTPSLAM_REMEASURE_SCANS": str(scanned)}
        done = subprocess.run(command, cwd=ROOT, env=env)
        if done.returncode not in (0, 5):  # 5: nothing collected
            sys.exit(f"the regression tests failed (exit {done.returncode}): a behaviour check broke, see above")
        return [json.loads(line) for line in record.read_text().splitlines() if line.strip()]


def change(old, new) -> str:
    if isinstance(old, (int, float)) and isinstance(new, (int, float)) and old:
        return f"{(new - old) / abs(old):+.1%}"
    return "same" if old == new else "changed"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("keys", nargs="*", help="only these entries (default: every entry)")
    parser.add_argument("--write", action="store_true", help="write the new values to values.json")
    parser.add_argument("-n", "--workers", type=int, default=2, help="pytest-xdist workers (default 2)")
    args = parser.parse_args(argv)
    stored = json.loads(VALUES.read_text()) if VALUES.exists() else {}
    unknown = [k for k in args.keys if k not in stored and k not in SCANS]
    if unknown:
        parser.error(f"unknown keys {unknown}; known: {sorted(set(stored) | set(SCANS))}")

    new: dict[str, dict] = {}
    for key, (measure, test, how) in SCANS.items():
        if not args.keys or key in args.keys:
            new[key] = {"value": measure(), "test": test, "how": how}
    scans = {key: (new.get(key) or stored[key])["value"] for key in SCANS if key in new or key in stored}
    for rec in run_tests(args.keys, stored, scans, args.workers):
        new[rec["key"]] = {"value": rec["value"], "test": rec["test"]}

    width = max((len(k) for k in new), default=10)
    for key in sorted(new):
        old = stored.get(key, {}).get("value")
        value = new[key]["value"]
        print(f"{key:<{width}}  stored {json.dumps(old)}  new {json.dumps(value)}  {change(old, value)}")
    missing = sorted(set(stored) - set(new)) if not args.keys else []
    if missing:
        print(f"not measured in this run: {missing}")
    if args.write:
        merged = {**stored}
        for key, entry in new.items():
            merged[key] = {**stored.get(key, {}), **entry}
        tmp = VALUES.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(dict(sorted(merged.items())), indent=2, ensure_ascii=False) + "\n")
        tmp.replace(VALUES)  # atomic
        print(f"wrote {len(new)} values to {VALUES.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
