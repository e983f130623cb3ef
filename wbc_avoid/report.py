"""Summaries and figures of an evaluation: success tables and the paper's Fig. 3 and Fig. 7."""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .evaluation import PAPER_ACTION_MAGNITUDE, PAPER_MPC_SUCCESS
from .results import RunInfo, RunKey

__all__ = ["hit_shapes", "replan_times", "replan_time_line", "runs_markdown", "summarize", "summary_markdown", "write_figures"]


def summarize(rows: list[dict[str, str]]) -> dict[tuple[str, float], dict[str, float]]:
    """Per (config, range): episodes, success rate, hits, falls, mean real-time factor, action magnitude stats."""
    groups: dict[tuple[str, float], list[dict[str, str]]] = defaultdict(list)
    for r in rows:
        groups[(r["config"], float(r["sensing_range"]))].append(r)
    out = {}
    for key, rs in sorted(groups.items()):
        magnitudes = [np.asarray(json.loads(r["action_magnitude"])) for r in rs]
        first220 = np.concatenate(magnitudes) if magnitudes else np.zeros(0)
        out[key] = {
            "episodes": len(rs),
            "success": float(np.mean([int(r["success"]) for r in rs])),
            "hits": sum(int(r["hit"]) for r in rs),
            "falls": sum(int(r["fell"]) for r in rs),
            "real_time_factor": float(np.mean([float(r["real_time_factor"]) for r in rs])),
            "action_mean": float(first220.mean()) if first220.size else float("nan"),
            "action_std": float(first220.std()) if first220.size else float("nan"),
        }
    return out


def replan_times(rows: list[dict[str, str]]) -> np.ndarray:
    """Wall time [s] of every replan of the rows' episodes (``controller_stats["replan_ms"]``; empty
    for controllers that do not plan and for rows recorded before replans were timed)."""
    out = [ms for r in rows for ms in json.loads(r["controller_stats"] or "{}").get("replan_ms", [])]
    return 1e-3 * np.asarray(out, dtype=float)


def replan_time_line(rows: list[dict[str, str]], period: float | None) -> str | None:
    """``Replan time: median 12.1 ms, p95 17.8 ms, max 31.0 ms over 900 replans; 3% over the 20 ms replan period.``
    (None without timed replans); ``period`` [s] the replan period (None: not compared)."""
    times = replan_times(rows)
    if times.size == 0:
        return None
    med, p95, worst = np.percentile(times, [50, 95, 100])
    line = f"Replan time: median {1e3 * med:.1f} ms, p95 {1e3 * p95:.1f} ms, max {1e3 * worst:.1f} ms over {times.size} replans"
    if period is not None:
        line += f"; {np.mean(times > period):.0%} over the {1e3 * period:.0f} ms replan period"
    return line + "."


def summary_markdown(
    rows: list[dict[str, str]],
    controller: str,
    timing: str = "synchronous",
    period: float | None = None,
    runs: Sequence[RunInfo] = (),
    current: RunKey | None = None,
) -> str:
    """Markdown table of success per configuration and range, beside the paper's MPC.

    ``timing`` names the mode the episodes ran in (a heading line); ``period`` [s] is the replan
    period the replan-time line compares with; ``runs`` (a store's :meth:`~wbc_avoid.results.ResultsStore.runs`),
    if given, are listed at the end with ``current`` (the run ``rows`` are of) marked."""
    summary = summarize(rows)
    lines = [
        f"# Evaluation: controller `{controller}`",
        "",
        f"Timing: {timing}.",
        "",
        "| config | range [m] | episodes | success | hits | falls | real-time factor | paper MPC best |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for (config, rng), s in summary.items():
        paper = PAPER_MPC_SUCCESS.get(config)
        paper_txt = f"{paper[0]:.0%} at {paper[1]} m" if paper else "-"
        lines.append(
            f"| {config} | {rng:g} | {s['episodes']} | {s['success']:.0%} | {s['hits']} | {s['falls']} | "
            f"{s['real_time_factor']:.2f} | {paper_txt} |"
        )
    lines += ["", "Action magnitude over the first 220 steps (L2 norm of the per-step target change), mean (std):", ""]
    lines += ["| config | range [m] | ours | paper |", "| --- | --- | --- | --- |"]
    for (config, rng), s in summary.items():
        paper = PAPER_ACTION_MAGNITUDE.get(config)
        paper_txt = f"{paper[0]:.3f} ({paper[1]:.3f})" if paper else "-"
        lines.append(f"| {config} | {rng:g} | {s['action_mean']:.3f} ({s['action_std']:.3f}) | {paper_txt} |")
    lines += _hit_shape_lines(rows)
    replans = replan_time_line(rows, period)
    if replans is not None:
        lines += ["", replans]
    if runs:
        lines += ["", *runs_markdown(runs, current)]
    return "\n".join(lines) + "\n"


def runs_markdown(runs: Sequence[RunInfo], current: RunKey | None = None) -> list[str]:
    """Lines of a table of the runs a results folder holds, ``current`` marked as the one summarised."""
    covered = "this summary covers the run marked **this**" if current is not None else "each row is one run"
    lines = [
        f"Runs in this folder: {len(runs)} ({covered}; the others are kept under their own keys in results.sqlite):",
        "",
        "| run | controller | options | duration [s] | timing | trajectory set | cells (episodes) | code |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for info in runs:
        run = info.run
        mark = "**this**" if run == current else "other"
        trajectories = f"{run.trajectory_set[:12]} ({', '.join(s for s in info.sources if s) or 'given'})"
        cells = ", ".join(f"{c} {r:g} m ({n})" for c, r, n in info.cells)
        lines.append(
            f"| {mark} | {run.controller} | {run.options_text()} | {run.settings['duration']:g} | {run.timing_text()} | "
            f"{trajectories} | {cells} | {', '.join(info.code_versions)} |"
        )
    return lines


def hit_shapes(rows: list[dict[str, str]]) -> dict[tuple[str, float], dict[str, int]]:
    """Per (config, range): the number of hits per collision shape first touched (most first);
    hits recorded before shapes were (an empty ``hit_geom``) count under their link name."""
    out: dict[tuple[str, float], dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for r in rows:
        if int(r["hit"]):
            out[(r["config"], float(r["sensing_range"]))][r.get("hit_geom") or r["hit_link"]] += 1
    return {k: dict(sorted(v.items(), key=lambda kv: (-kv[1], kv[0]))) for k, v in sorted(out.items())}


def _hit_shape_lines(rows: list[dict[str, str]]) -> list[str]:
    shapes = hit_shapes(rows)
    if not shapes:
        return []
    lines = ["", "Hits by the collision shape first touched:", "", "| config | range [m] | shapes (hits) |", "| --- | --- | --- |"]
    for (config, rng), counts in shapes.items():
        lines.append(f"| {config} | {rng:g} | " + ", ".join(f"{name} {n}" for name, n in counts.items()) + " |")
    return lines


def write_figures(rows: list[dict[str, str]], out_dir: str | Path) -> list[Path]:
    """Fig. 3a (success vs range), Fig. 3b (mean action magnitude, first 50 steps), Fig. 7 (first 220 steps)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(rows)
    configs = sorted({c for c, _ in summary})
    paths = []

    fig, ax = plt.subplots(figsize=(6, 4))
    for config in configs:
        pts = sorted((r, s["success"]) for (c, r), s in summary.items() if c == config)
        ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], "o-", label=config)
    ax.set_xscale("log")
    ax.set_xlabel("sensing range [m]")
    ax.set_ylabel("success [%]")
    ax.set_title("Avoidance success vs sensing range (Fig. 3a)")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.legend()
    paths.append(out_dir / "fig3a_success_vs_range.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    series: dict[str, list[np.ndarray]] = defaultdict(list)
    for r in rows:
        series[r["config"]].append(np.asarray(json.loads(r["action_magnitude"])))

    fig, ax = plt.subplots(figsize=(6, 4))
    means = [np.mean([m[:50].mean() for m in series[c] if m.size]) if series[c] else 0.0 for c in configs]
    ax.bar(configs, means)
    ax.set_ylabel("mean action magnitude, first 50 steps")
    ax.set_title("Action magnitude (Fig. 3b)")
    paths.append(out_dir / "fig3b_action_magnitude_50.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for config in configs:
        curves = [m for m in series[config] if m.size]
        if not curves:
            continue
        length = min(220, max(len(m) for m in curves))
        stacked = np.full((len(curves), length), np.nan)
        for i, m in enumerate(curves):
            stacked[i, : min(length, len(m))] = m[:length]
        ax.plot(np.arange(length), np.nanmean(stacked, axis=0), label=config)
    ax.set_xlabel("step (0.002 s)")
    ax.set_ylabel("action magnitude")
    ax.set_title("Action magnitude over the first 220 steps (Fig. 7)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    paths.append(out_dir / "fig7_action_magnitude_220.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths
