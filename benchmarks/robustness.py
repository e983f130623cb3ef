"""Robustness figures: the default controller under each perturbation, beside the unperturbed run.

    python benchmarks/robustness.py --limit 5 --workers 1 --out results/robustness
    python benchmarks/robustness.py --only obstacle_latency --only push --limit 10
    python benchmarks/robustness.py --controller hold --limit 1 --duration 0.2   # the pipeline alone

Every perturbation (:mod:`wbc_avoid.perturbation`) runs on the same trajectories as the unperturbed
baseline, each through :func:`~wbc_avoid.evaluation.run_grid`: the perturbation (kind, amount,
seed) is a field of the episode settings, so it is part of every episode's key in
OUT/results.sqlite, and an interrupted run resumes. Every draw of an episode comes from the seed
(``--seed``) and the trajectory index alone, so a figure can be repeated with any worker count.

Rows: skin noise (the planner's skin model: ToF depth errors at the VL53L5CX datasheet accuracy
and CPS reading errors of 1 % and 5 % of the reading at the range edge, both redrawn for every
plan; the paper's CPS mutual-coupling term, fixed per episode; AvoidMPC is built with
``skin_faults=True`` for those, which with no fault gives the baseline's targets bit for bit),
10 % and 30 % of the skin sites dead, obstacle-state latency
(10, 20, 40 ms) and noise (1 / 5 cm, 0.1 / 0.5 m/s), model mismatch in MuJoCo only (link masses
x0.9 and x1.1, sole friction x0.5 and x1.5, joint damping x2) and a 50 N, 0.1 s push on the pelvis
at a random time in the first second. ToF noise needs a sensor set with ToF: it runs on ``--config``
if that has ToF, else on ``tof`` at ``--tof-range``, with its own unperturbed baseline row.

Writes OUT/robustness.md (the table) and OUT/robustness.png (success per perturbation beside its
baseline). The paired difference counts, over the trajectories both rows hold, the episodes the
perturbation won (+) and lost (-) against its baseline.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

HERE = Path(__file__).resolve().parent
BASELINE = "none"

PERTURBATIONS = (
    ("tof_noise", 1.0),
    ("cps_noise", 0.01),
    ("cps_noise", 0.05),
    ("cps_coupling", 0.1),
    ("dead_sites", 0.1),
    ("dead_sites", 0.3),
    ("obstacle_latency", 0.01),
    ("obstacle_latency", 0.02),
    ("obstacle_latency", 0.04),
    ("obstacle_position_noise", 0.01),
    ("obstacle_position_noise", 0.05),
    ("obstacle_velocity_noise", 0.1),
    ("obstacle_velocity_noise", 0.5),
    ("mass_scale", 0.9),
    ("mass_scale", 1.1),
    ("foot_friction_scale", 0.5),
    ("foot_friction_scale", 1.5),
    ("joint_damping_scale", 2.0),
    ("push", 50.0),
)
"""(kind, amount) of every row; names ``kind=amount`` (``--only`` takes a name or a kind)."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    from wbc_avoid.errors import InvalidInputError
    from wbc_avoid.evaluation import CONTROLLERS, SENSOR_CONFIGS, parse_options
    from wbc_avoid.perturbation import Perturbation

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", choices=SENSOR_CONFIGS, default="cps", help="sensor set (default cps, the main job's)")
    p.add_argument("--range", type=float, default=0.25, dest="sensing_range", help="sensing range [m] (default 0.25)")
    p.add_argument("--tof-range", type=float, default=0.25, help="range [m] of the ToF rows when --config has no ToF (default 0.25)")
    p.add_argument("--trajectories", type=Path, default=HERE / "trajectories.json", help="trajectories JSON")
    p.add_argument("--limit", type=int, default=5, help="the first N trajectories (default 5)")
    p.add_argument("--out", type=Path, default=Path("results") / "robustness", help="output folder")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes (default: all cores)")
    p.add_argument("--only", action="append", default=[], metavar="NAME", help="a perturbation (kind=amount) or kind (repeatable)")
    p.add_argument("--duration", type=float, default=3.0, help="episode length [s]")
    p.add_argument("--seed", type=int, default=0, help="seed of every perturbation's draws (default 0)")
    p.add_argument("--controller", choices=CONTROLLERS, default="mpc", help="mpc (default) or hold (no skin rows)")
    p.add_argument("--mpc", action="append", default=[], metavar="KEY=VALUE", help="AvoidMPC option (JSON value), for every row")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.limit < 1:
        p.error(f"--limit must be >= 1, got {args.limit}")
    if args.workers < 1:
        p.error(f"--workers must be >= 1, got {args.workers}")
    for name in ("sensing_range", "tof_range"):
        value = getattr(args, name)
        if not (value > 0 and value < float("inf")):
            p.error(f"--{name.replace('_', '-')} must be a positive distance in m, got {value}")
    if args.out.exists() and not args.out.is_dir():
        p.error(f"--out {args.out} is a file, not a folder")
    try:
        args.options = parse_options(args.mpc)
        args.perturbations = [Perturbation(kind, amount, args.seed) for kind, amount in PERTURBATIONS]
    except InvalidInputError as exc:
        p.error(str(exc))
    if args.options and args.controller != "mpc":
        p.error("--mpc options need --controller mpc")
    if "skin_faults" in args.options:
        p.error("--mpc skin_faults is set by the skin rows, not by an option")
    names = {q.name for q in args.perturbations} | {q.kind for q in args.perturbations}
    unknown = [n for n in args.only if n not in names]
    if unknown:
        p.error(f"--only: unknown {unknown}; names: {sorted(q.name for q in args.perturbations)} (or a kind)")
    if args.only:
        args.perturbations = [q for q in args.perturbations if q.name in args.only or q.kind in args.only]
    if args.controller == "hold":
        skin = [q.name for q in args.perturbations if q.acts_on_skin]
        if skin and args.only:
            p.error(f"--controller hold has no skin model: {skin} cannot run")
        args.perturbations = [q for q in args.perturbations if not q.acts_on_skin]
    from wbc_avoid.sim import EpisodeConfig

    try:
        EpisodeConfig(duration=args.duration)
    except InvalidInputError as exc:
        p.error(str(exc).replace("EpisodeConfig.duration", "--duration"))
    return args


def rows_of(args) -> list[dict]:
    """The table's rows to run: name, perturbation (None: baseline), sensor set, range, options, baseline name."""
    uses_tof = args.config in ("tof", "cps+tof")
    main = (args.config, float(args.sensing_range))
    tof = main if uses_tof else ("tof", float(args.tof_range))
    base = dict(args.options)
    out = [{"name": BASELINE, "perturbation": None, "cell": main, "options": base, "baseline": None}]
    if tof != main and any(q.kind == "tof_noise" for q in args.perturbations):
        out.append({"name": f"{BASELINE} ({tof[0]})", "perturbation": None, "cell": tof, "options": base, "baseline": None})
    for q in args.perturbations:
        cell = tof if q.kind == "tof_noise" else main
        options = {**base, "skin_faults": True} if q.acts_on_skin else base
        baseline = BASELINE if cell == main else f"{BASELINE} ({tof[0]})"
        out.append({"name": q.name, "perturbation": q, "cell": cell, "options": options, "baseline": baseline})
    return out


def paired(rows: list[dict[str, str]], baseline: list[dict[str, str]]) -> tuple[int, int, int]:
    """(won, lost, pairs): episodes of ``rows`` that succeeded where the baseline's did not, and the reverse."""
    base = {int(r["trajectory"]): int(r["success"]) for r in baseline}
    pairs = [(int(r["success"]), base[int(r["trajectory"])]) for r in rows if int(r["trajectory"]) in base]
    return sum(a > b for a, b in pairs), sum(a < b for a, b in pairs), len(pairs)


def table(results: list[tuple[dict, list[dict[str, str]]]]) -> str:
    """The markdown table of the rows' results."""
    from wbc_avoid.report import summarize

    by_name = {spec["name"]: rows for spec, rows in results}
    lines = [
        "| perturbation | sensors, range | episodes | success | hits | falls "
        "| action magnitude, first 220 steps: mean (std) | vs baseline: +won -lost |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for spec, rows in results:
        s = next(iter(summarize(rows).values()), None)
        config, rng = spec["cell"]
        if s is None:
            lines.append(f"| {spec['name']} | {config}, {rng:g} m | 0 | | | | | |")
            continue
        wins = sum(int(r["success"]) for r in rows)
        if spec["baseline"] is None:
            diff = "(baseline)"
        else:
            won, lost, n = paired(rows, by_name[spec["baseline"]])
            diff = f"{won - lost:+d} (+{won} -{lost} of {n})"
        lines.append(
            f"| {spec['name']} | {config}, {rng:g} m | {s['episodes']} | {wins}/{s['episodes']} ({s['success']:.0%}) | "
            f"{s['hits']} | {s['falls']} | {s['action_mean']:.4f} ({s['action_std']:.4f}) | {diff} |"
        )
    return "\n".join(lines) + "\n"


def versions(results: list[tuple[dict, list[dict[str, str]]]]) -> set[str]:
    """The code versions (short commit, "(dirty)" for local changes) the table's episodes name."""
    out = set()
    for _, rows in results:
        for r in rows:
            if r.get("code_version"):
                out.add(str(r["code_version"])[:10] + (" (dirty)" if r.get("dirty") == "1" else ""))
    return out


def figure(results: list[tuple[dict, list[dict[str, str]]]], path: Path) -> Path:
    """Success per perturbation (bars) beside its baseline's (a grey bar behind each)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rate = {spec["name"]: (sum(int(r["success"]) for r in rows) / len(rows) if rows else 0.0) for spec, rows in results}
    shown = [spec for spec, _ in results if spec["baseline"] is not None]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * len(shown) + 2), 4.5))
    x = range(len(shown))
    ax.bar(x, [100 * rate[s["baseline"]] for s in shown], width=0.8, color="0.85", label="baseline (same trajectories)")
    ax.bar(x, [100 * rate[s["name"]] for s in shown], width=0.45, color="C0", label="perturbed")
    ax.set_xticks(list(x), [s["name"] for s in shown], rotation=60, ha="right", fontsize=8)
    ax.set_ylabel("success [%]")
    ax.set_ylim(0, 100)
    ax.set_title("Robustness: success under each perturbation")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import wbc_avoid
    from wbc_avoid.errors import InvalidInputError
    from wbc_avoid.evaluation import make_controller, provenance, run_grid
    from wbc_avoid.launcher import load_trajectories
    from wbc_avoid.perturbation import episode_effects
    from wbc_avoid.results import CodeVersion, TrajectorySet
    from wbc_avoid.sim import EpisodeConfig

    sys.path.insert(0, str(HERE))
    from run_mpc import check_folder

    robot = wbc_avoid.load_h12()
    try:
        trajectories = TrajectorySet.of(load_trajectories(args.trajectories, robot), str(args.trajectories)).first(args.limit)
    except InvalidInputError as exc:
        sys.exit(f"--trajectories / --limit: {exc}")
    specs = rows_of(args)
    # Every row's controller and settings are checked before the first episode.
    built = set()
    for spec in specs:
        try:
            episode = EpisodeConfig(duration=args.duration, perturbation=spec["perturbation"])
            controller = (spec["cell"], json.dumps(spec["options"], sort_keys=True))
            if controller not in built:
                built.add(controller)
                make_controller(robot, args.controller, *spec["cell"], spec["options"] if args.controller == "mpc" else None)
            if spec["perturbation"] is not None:
                episode_effects(spec["perturbation"], robot, trajectories.trajectories[0].index)
        except InvalidInputError as exc:
            sys.exit(f"{spec['name']}: {exc}")
        spec["episode"] = episode
    check_folder(args.out)
    n = len(specs) * len(trajectories)
    print(f"{args.controller}: {len(specs)} rows x {len(trajectories)} trajectories = {n} episodes, {args.workers} worker(s)")
    code = CodeVersion.of(provenance(HERE))
    results = []
    for spec in specs:
        print(f"{spec['name']} ({spec['cell'][0]}, {spec['cell'][1]:g} m)", file=sys.stderr)
        rows = run_grid(
            args.out,
            make_controller,
            args.controller,
            [spec["cell"][0]],
            [spec["cell"][1]],
            trajectories,
            workers=args.workers,
            episode=spec["episode"],
            progress=not args.no_progress,
            options=spec["options"] if args.controller == "mpc" else None,
            code=code,
        )
        results.append((spec, rows))
    m = len(trajectories)
    few = f" (the paper evaluates 100; at {m} one episode is {100 / m:.0f} points of success)" if m < 100 else ""
    text = (
        f"Robustness of {args.controller} ({args.config} at {args.sensing_range:g} m; options "
        f"{json.dumps(args.options, sort_keys=True) or '{}'}), the first {m} trajectories of "
        f"{trajectories.source}{few}, {args.duration:g} s episodes, perturbation seed {args.seed}; "
        f"code {', '.join(sorted(versions(results))) or code.text()}.\n\n" + table(results)
    )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "robustness.md").write_text(text)
    path = figure(results, args.out / "robustness.png")
    print(text)
    print(f"table {args.out / 'robustness.md'}, figure {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
