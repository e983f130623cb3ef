"""Summaries and figures of an evaluation: success tables and the paper's Fig. 3 and Fig. 7."""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .evaluation import PAPER_ACTION_MAGNITUDE, PAPER_MPC_SUCCESS
from .results import RunInfo, RunKey

__all__ = [
    "PAPER_MPC_MEAN",
    "PAPER_MPC_POINTS",
    "PAPER_RL_BEST",
    "PAPER_RL_BOUNDS",
    "companion_runs",
    "hit_shapes",
    "replan_times",
    "replan_time_line",
    "runs_markdown",
    "summarize",
    "summary_markdown",
    "write_figures",
]

# The paper's success figures, only as its text states them (Sec. IV-A, the abstract); Fig. 3a's and
# Fig. 4's curves are not given as numbers.
PAPER_MPC_POINTS = {"cps": {0.15: 0.23, 0.25: 0.31}, "tof": {1.0: 0.11}, "cps+tof": {0.15: 0.25}, "cps_unnormalized": {0.2: 0.27}}
"""MPC success per configuration and range [m] (Sec. IV-A.1): CPS 31 % at 0.25 m and 23 % at 0.15 m;
the other configurations' best range only."""
PAPER_MPC_MEAN = {"cps": 0.154}
"""MPC success averaged over the eight ranges (Sec. IV-A.1: CPS 15.4 %)."""
PAPER_RL_BOUNDS = {"cps+tof": (0.15, 0.5, 0.75), "cps": (1.0, 4.0, 0.90)}
"""RL success lower bounds: (range from [m], to [m], success above). Sec. IV-A.2: CPS+ToF (ToF at 4 m)
"greater than 75 % in the 0.15-0.5 m CPS sensing range"; CPS "above 90 %" for "detection ranges greater
than 1 cm", read as from 1 m (the next paragraph: "neither CPS or ToF sensors performed particularly
well in ranges under 1 m"), up to the 4 m of the grid."""
PAPER_RL_BEST = (0.96, 0.97)
"""The RL policy's top success: 96 % (Sec. IV-A.2), 97 % with CPS+ToF (abstract); range not stated."""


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


def preparation_times(rows: list[dict[str, str]]) -> np.ndarray:
    """Wall time [s] of every preparation (``MPCConfig.replan.prepare``) of the rows' episodes
    (``controller_stats["preparation_ms"]``; empty where nothing was prepared)."""
    out = [ms for r in rows for ms in json.loads(r["controller_stats"] or "{}").get("preparation_ms", [])]
    return 1e-3 * np.asarray(out, dtype=float)


def replan_time_line(rows: list[dict[str, str]], period: float | None) -> str | None:
    """``Replan time: median 12.1 ms, p95 17.8 ms, max 31.0 ms over 900 replans; 3% over the 20 ms replan period.``
    (None without timed replans); ``period`` [s] the replan period (None: not compared). Where
    replans were prepared, the replan time is the feedback phase's (from the observation to the
    plan) and a second sentence gives the preparations'."""
    times = replan_times(rows)
    if times.size == 0:
        return None
    med, p95, worst = np.percentile(times, [50, 95, 100])
    prepared = preparation_times(rows)
    what = "Replan time (feedback phase, from the observation)" if prepared.size else "Replan time"
    line = f"{what}: median {1e3 * med:.1f} ms, p95 {1e3 * p95:.1f} ms, max {1e3 * worst:.1f} ms over {times.size} replans"
    if period is not None:
        line += f"; {np.mean(times > period):.0%} over the {1e3 * period:.0f} ms replan period"
    line += "."
    if prepared.size:
        med, p95, worst = np.percentile(prepared, [50, 95, 100])
        line += f" Preparation before the observation: median {1e3 * med:.1f} ms, p95 {1e3 * p95:.1f} ms, max {1e3 * worst:.1f} ms."
    return line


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


def companion_runs(runs: Sequence[RunKey], current: RunKey) -> list[RunKey]:
    """The runs that differ from ``current`` only in their timing (``realtime``, ``latency``): same
    controller, options, trajectory set and other episode settings; ``current`` itself excluded."""

    def untimed(run: RunKey) -> tuple:
        settings = {k: v for k, v in run.settings.items() if k not in ("realtime", "latency")}
        return run.controller, run.options, run.trajectory_set, json.dumps(settings, sort_keys=True)

    return sorted(r for r in dict.fromkeys(runs) if r != current and untimed(r) == untimed(current))


_STYLES = ("-", "--", ":", "-.")


def _colours(configs: Sequence[str]) -> dict[str, str]:
    """A fixed colour per sensor configuration (the grid's order first), so the paper's marks match ours."""
    from .evaluation import SENSOR_CONFIGS

    order = list(SENSOR_CONFIGS) + sorted(set(configs) - set(SENSOR_CONFIGS))
    return {c: f"C{order.index(c) % 10}" for c in configs}


def write_figures(
    rows: list[dict[str, str]],
    out_dir: str | Path,
    label: str = "",
    beside: Mapping[str, list[dict[str, str]]] | None = None,
) -> list[Path]:
    """Fig. 3a (success vs range), Fig. 3b (mean action magnitude, first 50 steps), Fig. 7 (first 220 steps).

    Args:
        rows: the run's episodes (text rows).
        label: the run's name in the legends where ``beside`` is given (e.g. its timing, ``synchronous``).
        beside: other runs to plot beside it, by name (e.g. the same grid in real time,
            :func:`companion_runs`): dashed and dotted where the run's lines are solid.

    The paper's figures drawn for reference, only those its text states: Fig. 3a its MPC success
    where it gives a range (:data:`PAPER_MPC_POINTS`, crosses), the CPS mean over its eight ranges,
    its RL lower bounds over their ranges (:data:`PAPER_RL_BOUNDS`) and its best RL success (a band,
    range not stated); Fig. 3b and Fig. 7 its mean action magnitudes over the first 220 steps
    (:data:`~wbc_avoid.evaluation.PAPER_ACTION_MAGNITUDE`; the paper gives no 50-step value).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = [(label, rows), *(beside or {}).items()]
    named = len(runs) > 1
    summaries = [(name, summarize(rs)) for name, rs in runs]
    configs = sorted({c for _, s in summaries for c, _ in s})
    colour = _colours(configs)
    paths = []

    def tag(name: str) -> str:
        return f" ({name or 'this run'})" if named else ""

    fig, ax = plt.subplots(figsize=(8.5, 4.5))
    shown = [r for _, s in summaries for _, r in s]
    for i, (name, summary) in enumerate(summaries):
        for config in configs:
            pts = sorted((r, s["success"]) for (c, r), s in summary.items() if c == config)
            if pts:
                style = _STYLES[i % len(_STYLES)]
                ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], "o" + style, color=colour[config], label=config + tag(name))
    for config in configs:
        points = PAPER_MPC_POINTS.get(config, {})
        if points:
            xs = sorted(points)
            ax.plot(xs, [100 * points[x] for x in xs], "x", ms=9, mew=2, color=colour[config], label=f"paper MPC {config}")
            shown += xs
        if config in PAPER_MPC_MEAN:
            ax.axhline(100 * PAPER_MPC_MEAN[config], color=colour[config], ls=":", lw=1, label=f"paper MPC {config}, mean of 8 ranges")
        if config in PAPER_RL_BOUNDS:
            lo, hi, rate = PAPER_RL_BOUNDS[config]
            text = f"paper RL {config} > {rate:.0%}, {lo:g}-{hi:g} m" + (" (text: > '1 cm', read as 1 m)" if config == "cps" else "")
            ax.plot([lo, hi], [100 * rate] * 2, "^-", color=colour[config], lw=4, alpha=0.35, label=text)
            shown += [lo, hi]
    best = PAPER_RL_BEST
    ax.axhspan(100 * best[0], 100 * best[1], color="0.5", alpha=0.3, label=f"paper RL best {best[0]:.0%}-{best[1]:.0%} (range not stated)")
    ax.set_xscale("log")
    if shown:
        ax.set_xlim(min(shown) / 1.4, max(shown) * 1.4)
        ticks = sorted(set(shown))
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks], rotation=45, fontsize=8)  # 0.15, 0.2, 0.25 sit close on a log axis
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_xlabel("sensing range [m]")
    ax.set_ylabel("success [%]")
    ax.set_title("Avoidance success vs sensing range (Fig. 3a)")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    paths.append(out_dir / "fig3a_success_vs_range.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    series = []
    for _, rs in runs:
        per_config: dict[str, list[np.ndarray]] = defaultdict(list)
        for r in rs:
            per_config[r["config"]].append(np.asarray(json.loads(r["action_magnitude"])))
        series.append(per_config)

    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / len(runs)
    x = np.arange(len(configs))
    for i, ((name, _), per_config) in enumerate(zip(runs, series, strict=True)):
        means = [np.mean([m[:50].mean() for m in per_config[c] if m.size]) if per_config[c] else 0.0 for c in configs]
        ax.bar(x - 0.4 + (i + 0.5) * width, means, width, color=[colour[c] for c in configs], alpha=1.0 - 0.3 * i,
               hatch=("", "//", "..", "xx")[i % 4], label=(name or "this run") if named else None)  # fmt: skip
    reference = [(i, PAPER_ACTION_MAGNITUDE[c][0]) for i, c in enumerate(configs) if c in PAPER_ACTION_MAGNITUDE]
    for j, (i, mean) in enumerate(reference):
        ax.hlines(mean, i - 0.45, i + 0.45, colors="k", linestyles="--", label="paper mean, first 220 steps" if j == 0 else None)
    ax.set_xticks(x, configs)
    ax.set_ylabel("mean action magnitude, first 50 steps")
    ax.set_title("Action magnitude (Fig. 3b)")
    if named or reference:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # outside: the bars and lines stay in view
    paths.append(out_dir / "fig3b_action_magnitude_50.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 4))
    for i, ((name, _), per_config) in enumerate(zip(runs, series, strict=True)):
        for config in configs:
            curves = [m for m in per_config[config] if m.size]
            if not curves:
                continue
            length = min(220, max(len(m) for m in curves))
            stacked = np.full((len(curves), length), np.nan)
            for k, m in enumerate(curves):
                stacked[k, : min(length, len(m))] = m[:length]
            ax.plot(
                np.arange(length), np.nanmean(stacked, axis=0), _STYLES[i % len(_STYLES)], color=colour[config], label=config + tag(name)
            )
    for config in configs:
        if config in PAPER_ACTION_MAGNITUDE:
            mean = PAPER_ACTION_MAGNITUDE[config][0]
            ax.axhline(mean, color=colour[config], ls=(0, (6, 3)), lw=1, alpha=0.7, label=f"paper mean {config} ({mean:.3f})")
    ax.set_xlabel("step (0.002 s)")
    ax.set_ylabel("action magnitude")
    ax.set_title("Action magnitude over the first 220 steps (Fig. 7)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    paths.append(out_dir / "fig7_action_magnitude_220.png")
    fig.tight_layout()
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    return paths
