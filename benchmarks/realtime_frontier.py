"""The real-time frontier: success against replan time, one row per results folder of run_mpc.py.

Each run a folder's results store holds (one design, timing, duration and trajectory set: its
:class:`~wbc_avoid.results.RunKey`) is a row, giving the success, hits and falls, and the replan
times recorded in the episodes (median, p95, max; what the planner took in that run, under that
run's load; for a design with ``prepare``, the feedback phase from the observation, with the
preparations before it in the last column), so that designs run separately can be set side by
side on the same trajectories.
Episodes are paired on what every run holds: the same trajectory set and index, sensor set and range.

    python benchmarks/run_mpc.py --range 0.15 --limit 30 --out results/sync
    python benchmarks/run_mpc.py --range 0.15 --limit 30 --realtime --latency 0.04 --out results/lat40
    python benchmarks/realtime_frontier.py results/sync results/lat40
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _percentiles_ms(times: np.ndarray, q: list[float]) -> str:
    """``12.1 / 17.8 / 31.0``: the percentiles ``q`` of ``times`` [s] in ms ("-" for none)."""
    return " / ".join(f"{1e3 * t:.1f}" for t in np.percentile(times, q)) if times.size else "-"


def main(argv: list[str] | None = None) -> int:
    from wbc_avoid.errors import InvalidInputError
    from wbc_avoid.report import preparation_times, replan_times
    from wbc_avoid.results import STORE_NAME, ResultsStore

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", type=Path, help="results folders of run_mpc.py (--out)")
    args = p.parse_args(argv)
    runs = {}  # (folder, run) -> {(trajectory set, config, range, trajectory): row}
    for folder in args.folders:
        if not (folder / STORE_NAME).is_file():
            hint = " (a results.csv from before the results store: rerun it)" if (folder / "results.csv").is_file() else ""
            p.error(f"{folder} holds no results store {STORE_NAME}{hint}")
        try:
            with ResultsStore(folder / STORE_NAME, create=False) as store:
                held = [(info.run, store.rows(info.run)) for info in store.runs()]
        except InvalidInputError as exc:
            p.error(str(exc))
        if not held:
            p.error(f"{folder} holds no results")
        for run, rows in held:
            runs[(folder, run)] = {(r["trajectory_set"], r["config"], r["sensing_range"], r["trajectory"]): r for r in rows}
    common = set.intersection(*(set(r) for r in runs.values()))
    if not common:
        p.error("the runs share no episode (trajectory set and index, configuration and range)")
    print(f"{len(common)} episodes common to every folder\n")
    columns = "success | hits | falls | replan time median / p95 / max [ms] | preparation median / p95 [ms]"
    print(f"| design (AvoidMPC options) | timing | {columns} |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for (_folder, run), by_key in runs.items():
        rows = [by_key[k] for k in sorted(common)]
        spread, ahead = _percentiles_ms(replan_times(rows), [50, 95, 100]), _percentiles_ms(preparation_times(rows), [50, 95])
        options, timing = run.options_text(), run.timing_text()
        n = len(rows)
        wins = sum(int(r["success"]) for r in rows)
        hits, falls = sum(int(r["hit"]) for r in rows), sum(int(r["fell"]) for r in rows)
        print(f"| {options} | {timing} | {wins} / {n} ({wins / n:.0%}) | {hits} | {falls} | {spread} | {ahead} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
