"""Wall seconds of the test tiers, one worker against `-n auto` (pytest-xdist), run one after another.

    python benchmarks/test_tiers.py                      # the fast tier: -m "not process and not slow"
    python benchmarks/test_tiers.py --tiers fast default # and the default suite (what CI runs)
    python benchmarks/test_tiers.py --workers auto       # only the configured -n auto

Each run is a whole `python -m pytest` process from this checkout's interpreter, so start-up and collection count.
Run it on a quiet machine: a test suite shares the cores with whatever else runs.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TIERS = {
    "fast": ["-m", "not process and not slow"],
    "default": [],  # pyproject.toml's addopts: everything but the slow learning tests
}


def time_tier(tier: str, workers: str) -> tuple[float, str]:
    """Wall seconds of one tier's run with `workers` (`0`: no workers, the tests in this process), and its summary
    line (the last line pytest prints)."""
    command = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-n", workers, *TIERS[tier]]
    start = time.monotonic()
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    seconds = time.monotonic() - start
    lines = [line for line in result.stdout.splitlines() if line.strip()]
    summary = lines[-1] if lines else result.stderr.strip().splitlines()[-1]
    if result.returncode != 0:
        raise SystemExit(f"{tier} tier with -n {workers} failed (exit {result.returncode}): {summary}")
    return seconds, summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tiers", nargs="+", choices=sorted(TIERS), default=["fast"])
    parser.add_argument("--workers", nargs="+", default=["0", "auto"], help="values of -n; 0 runs in one process")
    args = parser.parse_args()
    print(f"{len(os.sched_getaffinity(0))} cores, load average {os.getloadavg()[0]:.2f} at the start")
    print(f"{'tier':8} {'-n':>5} {'wall s':>8}  pytest's summary")
    for tier in args.tiers:
        for workers in args.workers:
            seconds, summary = time_tier(tier, workers)
            print(f"{tier:8} {workers:>5} {seconds:8.1f}  {summary.strip('= ')}", flush=True)


if __name__ == "__main__":
    main()
