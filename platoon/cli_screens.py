"""Command line of step 6's screens and step 7's ceiling: `python -m platoon explore`, `python -m platoon
safety-screen` and `python -m platoon ceiling` (the sweeps that choose, and the planner's episodes).

Each is resumable (run it again to go on) and errs as `platoon.cli` does: one line on stderr, exit status 2,
nothing written before the arguments are checked.
"""
from __future__ import annotations

from pathlib import Path

from platoon.cli import Parser, check_sweep_args, parse_choices, parse_seeds, sweep_parser, workers_count
from platoon.planner import PlannerBudget
from platoon.runs import check_not_fewer, writable_folder, write_stamp


def main_explore(argv: list[str] | None = None) -> int:
    """``python -m platoon explore [--seeds 0-4] [--workers N] [--out DIR] [--figures DIR] [--report]``: the
    exploration screen, grown where a first choice falls on an edge; writes `<out>/summary.md` and
    `<figures>/exploration.png`."""
    from platoon import exploration, figures, sweep

    parser = sweep_parser("python -m platoon explore", "The exploration screen: sigma0 for NoisyNet-MADQN and the "
                          "epsilon schedule for MADQN, paper-literal and default setting, low and high density "
                          "(resumable: run it again to go on), then the choice rule's scores.", "0-4",
                          "results/exploration")
    parser.add_argument("--figures", type=Path, default=Path("figures"), help="where exploration.png goes")
    args = parser.parse_args(argv)
    fixed = [f"--{k}" for k in ("densities", "algos", "episodes", "set") if getattr(args, k) not in (None, [])]
    if fixed:
        parser.error(f"{', '.join(fixed)}: the screen's grid is fixed (exploration.EXPLORATION, SCREEN_DENSITIES, each "
                     "setting's preset); valid options here: --seeds, --workers, --backend, --address, --out, "
                     "--figures, --report")
    out = args.out or Path("results/exploration")
    check_sweep_args(parser, args, out, args.figures)
    seeds = args.default_seeds if args.seeds is None else args.seeds
    try:
        runs = sweep.plan(exploration.exploration_cells(), seeds, out)
    except (KeyError, ValueError, TypeError) as err:
        parser.error(str(err.args[0] if isinstance(err, KeyError) else err))
    if not args.report:
        sweep.sweep(runs, args.workers, args.backend, args.address)
    choice, diffs, grown = exploration.screen(out, seeds)
    if grown and not args.report:  # a first choice at an edge: both algorithms' grids of its setting, one step on
        sweep.sweep(sweep.plan(grown, seeds, out), args.workers, args.backend, args.address)
        choice, diffs, grown = exploration.screen(out, seeds)
    finished = [f"{'/'.join(cell)}/seed{k}" for cell, per_seed in diffs.items() for k in per_seed]
    stamp = Path(out) / "summary.runs.json"
    check_not_fewer(stamp, finished, args.force)
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "summary.md").write_text(exploration.format_screen(choice, diffs) + "\n")
    args.figures.mkdir(parents=True, exist_ok=True)
    figures.plot_exploration(choice, diffs, args.figures / "exploration.png")
    write_stamp(stamp, finished)
    print(exploration.format_exploration(choice))
    print(f"The screen's summary is in {Path(out) / 'summary.md'}, its figure in {args.figures / 'exploration.png'}")
    return 0


def main_safety(argv: list[str] | None = None) -> int:
    """``python -m platoon safety-screen [--seeds 0-4] [--workers N] [--out DIR] [--figures DIR] [--report]``: the
    safety screen's stage 1, then, once it has chosen, stage 2 on its choice; writes `<out>/summary.md` and
    `<figures>/safety_screen.png`."""
    from platoon import figures, safety_screen, sweep

    parser = sweep_parser("python -m platoon safety-screen", "The safety screen: the shield-aware options (stage 1), "
                          "then the exploration down to none on the chosen shield (stage 2), both algorithms, every "
                          "density (resumable: run it again to go on), then the rule's choice.", "0-4",
                          str(safety_screen.OUT))
    parser.add_argument("--figures", type=Path, default=Path("figures"), help="where safety_screen.png goes")
    args = parser.parse_args(argv)
    fixed = [f"--{k}" for k in ("densities", "algos", "episodes", "set") if getattr(args, k) not in (None, [])]
    if fixed:
        parser.error(f"{', '.join(fixed)}: the screen's grid is fixed (safety_screen.SHIELD, EXPLORATION); valid "
                     "options here: --seeds, --workers, --backend, --address, --out, --figures, --report")
    out = args.out or safety_screen.OUT
    check_sweep_args(parser, args, out, args.figures)
    seeds = args.default_seeds if args.seeds is None else args.seeds
    try:
        runs = sweep.plan(safety_screen.cells(), seeds, out, scenes=safety_screen.SCENES)
    except (KeyError, ValueError, TypeError) as err:
        parser.error(str(err.args[0] if isinstance(err, KeyError) else err))
    if not args.report:  # each run evaluates itself unshielded too; `complete` catches up runs trained before that
        sweep.complete(runs, args.workers, progress=False, shields=True)
        sweep.sweep(runs, args.workers, args.backend, args.address)
    result = safety_screen.screen(out, seeds, args.workers)
    if result["to_train"] and not args.report:  # stage 1 has chosen: stage 2 on its choice
        sweep.sweep(sweep.plan(result["to_train"], seeds, out, scenes=safety_screen.SCENES), args.workers,
                    args.backend, args.address)
        result = safety_screen.screen(out, seeds, args.workers)
    finished = [f"{name}/seed{k}" for name, per_seed in result["metrics"].items() for k in per_seed]
    stamp = Path(out) / "summary.runs.json"
    check_not_fewer(stamp, finished, args.force)
    (Path(out) / "summary.md").write_text(safety_screen.format_screen(result, seeds) + "\n")
    args.figures.mkdir(parents=True, exist_ok=True)
    figures.plot_safety_screen(result, args.figures / "safety_screen.png")
    write_stamp(stamp, finished)
    print(f"stage 1 chose {result['shield']['chosen'] or 'nothing yet'}; stage 2: "
          + (", ".join(f"{a} {c['chosen'] or 'not yet'}" for a, c in result["exploration"].items()) or "not yet"))
    print(f"The screen's summary is in {Path(out) / 'summary.md'}, its figure in {args.figures / 'safety_screen.png'}")
    return 0


def main_ceiling(argv: list[str] | None = None) -> int:
    """``python -m platoon ceiling [--presets default,paper] [--only check|rows] [--scenes 400-449] [--workers N]``:
    the look-ahead planner's episodes (resumable) for the budget check and for the presets' reports (or the presets'
    scenes on other env seeds, `--scenes`: a confirmation's before its runs exist), then the check's table."""
    from platoon import ceiling, compare

    parser = Parser(prog="python -m platoon ceiling", description="The ceiling: the look-ahead planner on the "
                    "screen's scenes at its budget and twice its horizon (the budget check), and on each preset's "
                    "held-out scenes with the safety layers on and unshielded (the reports' planner rows), scene by "
                    "scene; each episode is saved in results/ceiling.json as it finishes (run it again to go on).")
    parser.add_argument("--presets", default="default,paper", help="comma-separated, of " + ", ".join(compare.PLANS)
                        + ": whose reports' scenes the planner rows are on (default: the two confirmations)")
    parser.add_argument("--only", choices=("check", "rows"), default=None, help="play only the budget check, or "
                        "only the reports' rows (default: both, scene by scene)")
    parser.add_argument("--scenes", type=parse_seeds, default=None, help="env seeds of the rows (default: each "
                        "preset's held-out scenes, compare.PLANS)")
    parser.add_argument("--workers", type=workers_count, default=None, help="parallel episodes (default: one per "
                        "core)")
    args = parser.parse_args(argv)
    presets = parse_choices(parser, args.presets, list(compare.PLANS), "preset", ())
    if args.scenes is not None and args.only == "check":
        parser.error("--scenes picks the rows' env seeds, and --only check plays no rows (the check's scenes are "
                     "the screen's)")
    try:
        writable_folder(ceiling.CACHE.parent, "results/")
    except ValueError as err:
        parser.error(str(err))
    budget, groups = PlannerBudget(), []
    if args.only != "rows":
        groups += ceiling.check_groups(budget)
    for preset in presets if args.only != "check" else ():
        groups += [g for g in ceiling.row_groups(compare.comparison(preset, scenes=args.scenes), budget)
                   if g not in groups]
    played = ceiling.play_ceiling(groups, ceiling.CACHE, workers=args.workers)
    print(f"The planner ({budget}) played {played} episodes; all of them are in {ceiling.CACHE}")
    print(ceiling.format_budget_check(ceiling.budget_check(ceiling.read_ceiling(ceiling.CACHE), budget), budget))
    return 0
