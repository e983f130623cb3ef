"""The real-time frontier: success against replan time, one row per results folder of run_mpc.py.

Each folder is one design and timing (its ``options.json`` and ``timing.json``). A row gives the
success, hits and falls, and the replan times recorded in the episodes (median, p95, max; what the
planner took in that run, under that run's load), so that designs run separately can be set side
by side on the same trajectories. Episodes are paired on the trajectories every folder holds.

    python benchmarks/run_mpc.py --range 0.15 --limit 30 --out results/sync
    python benchmarks/run_mpc.py --range 0.15 --limit 30 --realtime --latency 0.04 --out results/lat40
    python benchmarks/realtime_frontier.py results/sync results/lat40
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def describe(folder: Path) -> tuple[str, str]:
    """(options, timing) of a results folder, as short texts."""
    options_path, timing_path = folder / "options.json", folder / "timing.json"
    options = json.loads(options_path.read_text()) if options_path.is_file() else {}
    timing = json.loads(timing_path.read_text()) if timing_path.is_file() else {"mode": "synchronous"}
    text = " ".join(f"{k}={json.dumps(v)}" for k, v in sorted(options.items())) or "defaults"
    if timing["mode"] == "synchronous":
        return text, "synchronous"
    return text, "real time, measured" if timing.get("latency") is None else f"real time, fixed {1e3 * timing['latency']:g} ms"


def main(argv: list[str] | None = None) -> int:
    from wbc_avoid.evaluation import load_results
    from wbc_avoid.report import replan_times

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", type=Path, help="results folders of run_mpc.py (--out)")
    args = p.parse_args(argv)
    runs = {}
    for folder in args.folders:
        rows = load_results(folder / "results.csv")
        if not rows:
            p.error(f"{folder} holds no results")
        runs[folder] = {(r["config"], r["sensing_range"], r["trajectory"]): r for r in rows}
    common = set.intersection(*(set(r) for r in runs.values()))
    if not common:
        p.error("the folders share no episode (configuration, range and trajectory)")
    print(f"{len(common)} episodes common to every folder\n")
    print("| design (AvoidMPC options) | timing | success | hits | falls | replan time median / p95 / max [ms] |")
    print("| --- | --- | --- | --- | --- | --- |")
    for folder, by_key in runs.items():
        rows = [by_key[k] for k in sorted(common)]
        times = replan_times(rows)
        spread = " / ".join(f"{1e3 * t:.1f}" for t in np.percentile(times, [50, 95, 100])) if times.size else "-"
        options, timing = describe(folder)
        n = len(rows)
        wins = sum(int(r["success"]) for r in rows)
        hits, falls = sum(int(r["hit"]) for r in rows), sum(int(r["fell"]) for r in rows)
        print(f"| {options} | {timing} | {wins} / {n} ({wins / n:.0%}) | {hits} | {falls} | {spread} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
