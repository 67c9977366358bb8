"""Command line of step 5: `python -m platoon train` and `python -m platoon evaluate` (run bookkeeping, not Alg. 1).

Every error is one line on stderr that says what is wrong and what to do, with exit status 2; nothing in an output
folder changes unless the run goes ahead. Every setting is checked before anything is written, every file read
is checked before it is used (`platoon.runs.RunFileError`, turned into one line by `platoon.__main__`), and a
report never replaces one that read more finished runs unless --force is given.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from platoon.evaluation import REFERENCE_POLICIES, evaluate, greedy_policy, reference_policy
from platoon.madqn import ALGOS, TrainConfig, load_network, train, untrained_network
from platoon.planner import PlannerBudget, planner_policy
from platoon.runs import CheckpointError, check_not_fewer, writable_folder, write_stamp
from platoon.scenes import DENSITIES
from platoon.settings import PRESETS, merge

MAX_SEEDS = 100_000  # env seeds one command evaluates at most


class Parser(argparse.ArgumentParser):
    """argparse, with its errors on one line (no usage block): `prog: error: what is wrong`."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def parse_seeds(text: str) -> list[int]:
    """"100-119" -> [100, ..., 119]; "1,5,9" -> [1, 5, 9]: at most MAX_SEEDS seeds, each in [0, 2^31)."""
    from platoon.settings import MAX_SEED

    try:
        if "-" in text:
            lo, hi = (int(t) for t in text.split("-"))
            if hi < lo:
                raise ValueError
            seeds = range(lo, hi + 1)
        else:
            seeds = [int(t) for t in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must look like 100-119 or 1,5,9; got {text!r}") from None
    if len(seeds) > MAX_SEEDS or not all(0 <= s < MAX_SEED for s in (min(seeds), max(seeds))):
        raise argparse.ArgumentTypeError(f"seeds must be at most {MAX_SEEDS:_} seeds, each in [0, {MAX_SEED}); got "
                                         f"{text!r}")
    return list(seeds)


def at_least(low: int):
    """An argparse type: a whole number >= `low`, else a one-line error saying so."""
    def whole(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            n = None
        if n is None or n < low:
            raise argparse.ArgumentTypeError(f"must be a whole number >= {low}, got {text!r}")
        return n

    return whole


def workers_count(text: str) -> int:
    """--workers N: a whole number of parallel runs, at least 1."""
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"--workers takes a number of parallel runs >= 1 (leave it out for one per "
                                         f"core), got {text!r}")
    return n


def parse_set(parser: Parser, items: list[str], valid: list[str] | None = None) -> dict:
    """--set KEY=VALUE items -> dict; VALUE is JSON where it parses (numbers, true, {"duration": 20}), else text."""
    values = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep:
            parser.error(f"--set takes KEY=VALUE items, got {item!r}")
        if valid is not None and key not in valid:
            parser.error(f"--set {key}: unknown key; valid keys here: {valid}")
        try:
            values[key] = json.loads(text)
        except ValueError:
            values[key] = text  # a bare string such as rmsprop
    return values


def main_train(argv: list[str] | None = None) -> int:
    """``python -m platoon train --algo noisynet --density low --episodes 200 --seed 0 --out runs/x``"""
    defaults = TrainConfig()
    parser = Parser(prog="python -m platoon train", description="Train (NoisyNet-)MADQN; run the same command "
                    "again on the same --out folder to resume.")
    parser.add_argument("--preset", choices=list(PRESETS), default="default",
                        help="named settings under the options below; paper: the paper-literal setting")
    parser.add_argument("--algo", choices=ALGOS, default=None, help=f"default {defaults.algo}")
    parser.add_argument("--density", choices=list(DENSITIES), default=None, help=f"default {defaults.density}")
    parser.add_argument("--episodes", type=int, default=None, help="default: the preset's, else "
                        f"{defaults.episodes}")
    parser.add_argument("--seed", type=int, default=None, help=f"default {defaults.seed}")
    parser.add_argument("--out", required=True, help="folder for episodes.csv, evals.csv, checkpoint.pt")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="any other TrainConfig field, e.g. --set lr=1e-3 target_period=200")
    args = parser.parse_args(argv)
    given = {k: v for k, v in (("algo", args.algo), ("density", args.density), ("episodes", args.episodes),
                               ("seed", args.seed)) if v is not None}
    values = merge(PRESETS[args.preset], {**given, **parse_set(parser, args.set)})
    try:
        config = TrainConfig.from_dict(values)
        result = train(config, args.out)
    except (KeyError, ValueError, TypeError) as err:
        parser.error(str(err.args[0] if isinstance(err, KeyError) else err))
    last = result["episodes"][-1]
    print(f"done: {len(result['episodes'])} episodes, last return {last['return']:.1f}; logs in {args.out}")
    return 0


def main_evaluate(argv: list[str] | None = None) -> int:
    """``python -m platoon evaluate --checkpoint runs/x/checkpoint.pt --seeds 100-119 --json``"""
    parser = Parser(prog="python -m platoon evaluate", description="Greedy evaluation on held-out seeds of a "
                    "checkpoint, a reference platoon (scripted, random, or every AV on one action), the look-ahead "
                    "planner (the ceiling) or the untrained network of a training seed. With a checkpoint, its own "
                    "density and env_config are the defaults.")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path)
    policies = [*REFERENCE_POLICIES, "untrained", "planner"]
    source.add_argument("--policy", metavar="POLICY", help=f"one of {', '.join(policies)}")
    parser.add_argument("--seed", type=int, default=None,
                        help="with --policy untrained: the training seed whose initial network is evaluated")
    parser.add_argument("--algo", choices=ALGOS, default=None,
                        help=f"with --policy untrained: the network's kind (default {TrainConfig.algo})")
    parser.add_argument("--density", choices=list(DENSITIES), default=None,
                        help="default: the checkpoint's, or low for a reference policy")
    parser.add_argument("--seeds", type=parse_seeds, default=parse_seeds("100-119"))
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help='env_config={...}: platoon.env keys, merged into the checkpoint\'s env_config')
    parser.add_argument("--preset", choices=list(PRESETS), default=None,
                        help="with --policy: the scene of a named setting (default: the project's; paper: the paper's)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    extra = parse_set(parser, args.set, valid=["env_config"]).get("env_config", {})
    if not isinstance(extra, dict):
        parser.error(f"env_config must be a JSON object such as {{\"duration\": 20}}, got {extra!r}")
    if args.preset and args.checkpoint:
        parser.error("--preset is for --policy; a checkpoint brings its own settings")
    if args.policy is not None and args.policy not in policies:
        parser.error(f"unknown policy {args.policy!r}; valid: {', '.join(policies)}")
    if args.policy != "untrained" and (args.seed is not None or args.algo is not None):
        parser.error("--seed and --algo are for --policy untrained")
    if args.policy == "untrained" and args.seed is None:
        parser.error("--policy untrained needs --seed K, the training seed whose initial network to evaluate")
    if args.seed is not None and args.seed < 0:
        parser.error(f"--seed must be a training seed >= 0, got {args.seed}")
    density = args.density
    if args.checkpoint:
        try:
            q_net, cfg = load_network(args.checkpoint)
        except CheckpointError as err:
            parser.error(str(err))
        base, density = {"env_config": cfg.env_config}, density or cfg.density
        policy, name = greedy_policy(q_net), f"{cfg.algo} ({args.checkpoint})"
    elif args.policy == "untrained":
        base, density = PRESETS[args.preset or "default"], density or "low"
        cfg = TrainConfig.from_dict(merge(base, {"seed": args.seed, "algo": args.algo or TrainConfig.algo}))
        policy = greedy_policy(untrained_network(cfg))
        name = f"untrained {cfg.algo} network of training seed {cfg.seed}"
    else:
        base, density = PRESETS[args.preset or "default"], density or "low"
        policy = planner_policy() if args.policy == "planner" else reference_policy(args.policy)
        name = f"planner (horizon {PlannerBudget().horizon})" if args.policy == "planner" else args.policy
    env_config = merge(base, {"env_config": extra})["env_config"]
    try:
        metrics = evaluate(policy, density, args.seeds, env_config)
    except (KeyError, ValueError, TypeError) as err:
        parser.error(str(err.args[0] if isinstance(err, KeyError) else err))
    if args.json:
        print(json.dumps(metrics))
    else:
        print(f"{name}, density {density}, {len(args.seeds)} episodes:")
        for k, v in metrics.items():
            print(f"  {k:24s} {v:.3f}" if isinstance(v, float) else f"  {k:24s} {v}")
    return 0


def main_diagnose(argv: list[str] | None = None) -> int:
    """``python -m platoon diagnose --checkpoint results/compare-default-before-screen/low/noisynet/seed0/network.pt
    [--seeds 200-204]``"""
    from platoon import diagnostics

    parser = Parser(prog="python -m platoon diagnose", description="Step 6's diagnostics of a trained network: its "
                    "Q-values and action gaps in the canonical scenes beside its untrained network's, and how its "
                    "greedy actions relate on held-out episodes (the checkpoint's density and scene).")
    parser.add_argument("--checkpoint", type=Path, required=True, help="a run's network.pt or checkpoint.pt")
    parser.add_argument("--seeds", type=parse_seeds, default=parse_seeds("200-204"), help="env seeds (default 200-204)")
    args = parser.parse_args(argv)
    try:
        q_net, cfg = load_network(args.checkpoint)
    except CheckpointError as err:
        parser.error(str(err))
    untrained = untrained_network(cfg)
    print(f"{cfg.algo}, {cfg.density} density, training seed {cfg.seed} ({args.checkpoint}); Q in reward_scale units")
    print(diagnostics.format_scenes(diagnostics.q_in_scenes({"trained": q_net, "untrained": untrained}, cfg.density,
                                                            cfg.env_config)))
    for label, net, other in (("trained", q_net, untrained), ("untrained", untrained, q_net)):
        a = diagnostics.agreement(net, other, cfg.density, args.seeds, cfg.env_config)
        shares = ", ".join(f"{k} {v:.2f}" for k, v in a["action_share"].items())
        print(f"{label}: {a['steps']} steps on env seeds {args.seeds[0]}-{args.seeds[-1]}; agents' greedy actions "
              f"differ on {a['agents_differ']:.2f} of the steps; the {'untrained' if label == 'trained' else 'trained'}"
              f" network would act otherwise on {a['differs_from']:.2f} of the agent-steps; median action gap "
              f"{a['median_gap']:.4f}; actions: {shares}")
    return 0


def sweep_parser(prog: str, description: str, seeds: str, out: str, algos: str = ", ".join(ALGOS)) -> Parser:
    """The options that `study`, `explore` and `compare` share: which seeds, how long, where, and on what. `seeds`:
    the default training seeds ("0-4"), or the words that say what they are where they depend on other options;
    `algos`: the learners `--algos` takes, and its default."""
    from platoon.sweep import BACKENDS

    parser = Parser(prog=prog, description=description)
    parser.add_argument("--densities", default=None, help="comma-separated, of " + ", ".join(DENSITIES))
    parser.add_argument("--algos", default=None, help="comma-separated, of " + algos)
    parser.add_argument("--seeds", type=parse_seeds, default=None, help=f"training seeds (default {seeds}; study "
                        "--report: every seed on disk)")
    parser.set_defaults(default_seeds=parse_seeds(seeds) if seeds[:1].isdigit() else None)
    parser.add_argument("--episodes", type=int, default=None, help="training episodes of every run")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="TrainConfig fields applied to every run; an env_config merges into each run's")
    parser.add_argument("--workers", type=workers_count, default=None, help="parallel runs (default: one per core)")
    parser.add_argument("--backend", choices=BACKENDS, default="process")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: start a local one); Ray "
                        "sends pickles: join only a cluster you trust")
    parser.add_argument("--out", type=Path, default=None, help=f"results folder (default {out})")
    parser.add_argument("--report", action="store_true", help="only report the finished runs; train nothing")
    parser.add_argument("--force", action="store_true", help="let the report replace one that read more finished "
                        "runs")
    return parser


def check_sweep_args(parser: Parser, args, out: Path, *folders: Path) -> None:
    """What a sweep's options need before anything runs: Ray, for --backend ray; --out and the other output
    `folders` writable folders; with --report, a results folder that exists."""
    if args.episodes is not None and args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            parser.error("--backend ray needs Ray: pip install -r requirements-ray.txt")
    if args.report and not out.is_dir():
        parser.error(f"no finished runs in {out}: no such folder; run the sweep first (without --report) or give "
                     "its --out")
    for folder, what in ((out, "--out"), *((f, "--figures") for f in folders)):
        try:
            writable_folder(folder, what)
        except ValueError as err:
            parser.error(str(err))


def parse_choices(parser: Parser, text: str | None, valid, what: str, default) -> list[str]:
    """"a,b" -> ["a", "b"], each checked against `valid`; None -> `default`."""
    if text is None:
        return list(default)
    chosen = [t for t in text.split(",") if t]
    bad = [t for t in chosen if t not in valid]
    if bad or not chosen:
        parser.error(f"unknown {what} {bad or text!r}; valid: {', '.join(valid)}")
    return chosen


def main_study(argv: list[str] | None = None) -> int:
    """``python -m platoon study [--densities low] [--algos noisynet] [--cells ...] [--seeds 0-2] [--out DIR]``"""
    from platoon import evaluation, learned, study, study_cells, sweep

    parser = sweep_parser("python -m platoon study", "Step 6: train every study cell for every seed (resumable: "
                          "run it again to go on), then summarise the held-out evaluations.", "0-2", "results/study")
    parser.add_argument("--cells", default=None, help="comma-separated, of " + ", ".join(study_cells.STUDY_CELLS))
    parser.add_argument("--learner", choices=["platoon", "sb3-dqn"], default="platoon",
                        help="platoon: this repo's (NoisyNet-)MADQN; sb3-dqn: Stable-Baselines3's DQN on the same "
                             "scene (pip install -r requirements-sb3.txt), its runs in cells <density>-sb3-dqn-<cell>; "
                             "without --cells, the reference-learner cell")
    args = parser.parse_args(argv)
    out = args.out or Path("results/study")
    check_sweep_args(parser, args, out)
    sb3 = args.learner == "sb3-dqn"
    # the whole study of a learner: every cell for ours, the reference-learner cell for SB3's
    cells = study_cells.STUDY_CELLS
    names = parse_choices(parser, args.cells, cells, "cell(s)", ["reference-learner"] if sb3 else cells)
    if sb3 and args.algos is not None and args.algos != "madqn":
        parser.error("the sb3-dqn learner is ε-greedy DQN: give --algos madqn or leave it out")
    if sb3:
        try:
            import stable_baselines3  # noqa: F401
            import supersuit  # noqa: F401
        except ImportError:
            parser.error("the sb3-dqn learner needs Stable-Baselines3 and SuperSuit: "
                         "pip install -r requirements-sb3.txt")
    algos = parse_choices(parser, args.algos, ALGOS, "algo", ["madqn"] if sb3 else ["noisynet"])
    if args.densities is None and not sb3:  # low density, and every other density a cell has runs of
        grid = study.whole_study({name: study_cells.STUDY_CELLS[name] for name in names}, out, algos)
    else:
        grid = study.grid({name: study_cells.STUDY_CELLS[name] for name in names},
                          parse_choices(parser, args.densities, DENSITIES, "density", ["low"]), algos)
    if sb3:  # SB3's DQN is ε-greedy: the madqn cells, named for their learner
        grid = {name.replace("-madqn-", "-sb3-dqn-", 1): v for name, v in grid.items() if v["algo"] == "madqn"}
    overrides = parse_set(parser, args.set) | ({"episodes": args.episodes} if args.episodes is not None else {})
    try:
        if args.seeds is None:  # a sweep trains the default seeds; the report reads every seed on disk
            args.seeds = (args.report and study.seeds_on_disk(grid, out)) or args.default_seeds
        runs = sweep.plan(grid, args.seeds, out, overrides, args.learner)
    except (KeyError, ValueError, TypeError) as err:
        parser.error(str(err.args[0] if isinstance(err, KeyError) else err))
    whole = args.cells is None and args.densities is None and args.algos is None  # the whole study, no selection
    summary = out / ("summary.md" if not sb3 else "summary-sb3-dqn.md")
    stamp = summary.with_suffix(".runs.json")
    if args.report and whole:
        check_not_fewer(stamp, [str(r.folder.relative_to(out)) for r in runs if sweep.is_done(r)], args.force)
    if not args.report:
        sweep.sweep(runs, args.workers, args.backend, args.address)
    sweep.complete(runs, args.workers)
    refs = learned.references({name: merge(values, overrides) for name, values in grid.items()}, out,
                            workers=args.workers)
    tests = {cell: learned.learned_row([r for r in runs if r.cell == cell and sweep.is_done(r)], refs[cell])
               for cell in refs if any(r.cell == cell and sweep.is_done(r) for r in runs)}
    text = study.format_summary(study.summarise(runs)) + "\n\nReference policies in the same scenes:\n\n" + \
        study.format_references(refs) + "\n\nHas each cell learned? Its held-out return against the best constant " \
        "platoon of its scene and against its start (the better of its own seeds' untrained and pre-trained " \
        "networks); means over seeds, Student-t 95% intervals of the per-seed paired differences (learned: both " \
        "above 0):\n\n" + learned.format_learned(tests) + \
        "\n\nShorter budgets, from the periodic greedy evaluations (evals.csv, " \
        "eval_seeds; mean over the evaluations of the last 40 episodes before each budget; median over seeds):\n\n" \
        + study.format_budget(study.budget(runs)) + "\n\nThe learner target (study.LearnerTarget; " \
        "medians over seeds), per cell: the frontier, the cells that meet the most clauses first\n\n" + \
        study.format_target_check(study.frontier(runs, refs))
    print(text)
    if whole:
        finished = [str(r.folder.relative_to(out)) for r in runs if sweep.is_done(r)]
        check_not_fewer(stamp, finished, args.force)
        seeds = evaluation.HELD_OUT_SEEDS
        summary.write_text(f"Held-out evaluation on env seeds {seeds[0]}-{seeds[-1]}: median [95% bootstrap CI] over "
                           f"seeds (a screen's summary; the learned test below uses t intervals).\n\n{text}\n")
        write_stamp(stamp, finished)
    else:
        print(f"\n(a selection of the study: {summary} is written only for the whole of it)")
    return 0


def main_compare(argv: list[str] | None = None) -> int:
    """``python -m platoon compare [--preset default|paper] [--seeds 0-4] [--scenes 200-219] [--report] [--out DIR]
    [--figures DIR]``"""
    from platoon import compare, sweep, tables

    parser = sweep_parser("python -m platoon compare", "Step 7: NoisyNet-MADQN vs MADQN at three densities "
                          "(resumable: run it again to go on), then the report: Table 2, Fig. 4, the held-out "
                          "metrics, the verdict, Fig. 5.", "the preset's: " + "; ".join(
                              f"{p} {plan.seeds[0]}-{plan.seeds[-1]}" for p, plan in compare.PLANS.items()),
                          "results/compare[-<preset>]", ", ".join(tables.LEARNERS) + " (default: the preset's, " +
                          "; ".join(f"{p} {','.join(plan.learners)}" for p, plan in compare.PLANS.items()) + ")")
    parser.add_argument("--scenes", type=parse_seeds, default=None,
                        help="env seeds of the held-out evaluation (default: the preset's, 200-219 for a record, "
                             "300-349 for the paper's confirmation and default-before-shield, 400-449 for the "
                             "default's)")
    parser.add_argument("--preset", choices=list(PRESETS), default="default",
                        help="the setting compared (paper: the paper-literal one; paper-before-screen: it with the "
                             "exploration before step 6's exploration screen, its record; default-before-screen: the "
                             "default with that exploration, its record; dqfd-20: the default before step 6's "
                             "second choice; default-before-shield: the default before the safety screen chose, its "
                             "first confirmation)")
    parser.add_argument("--figures", type=Path, default=None,
                        help="where the report goes (default figures/, or figures/<preset>/)")
    parser.add_argument("--no-gif", action="store_true", help="skip the animated Fig. 5 (faster report)")
    args = parser.parse_args(argv)
    out = args.out or compare.default_out(args.preset)
    figures = args.figures or compare.default_figures(args.preset)
    check_sweep_args(parser, args, out, figures)
    overrides = parse_set(parser, args.set) | ({"episodes": args.episodes} if args.episodes is not None else {})
    try:
        runs = compare.comparison(args.preset, parse_choices(parser, args.densities, DENSITIES, "density", DENSITIES),
                                  parse_choices(parser, args.algos, tables.LEARNERS, "algo",
                                                compare.PLANS[args.preset].learners),
                                  args.seeds, out, overrides, args.scenes)
    except (KeyError, ValueError, TypeError) as err:
        parser.error(str(err.args[0] if isinstance(err, KeyError) else err))
    stamp = figures / "report.runs.json"
    if args.report:
        check_not_fewer(stamp, [str(r.folder.relative_to(out)) for r in runs if sweep.is_done(r)], args.force)
    else:
        sweep.sweep(runs, args.workers, args.backend, args.address)
    finished = [str(r.folder.relative_to(out)) for r in runs if sweep.is_done(r)]
    check_not_fewer(stamp, finished, args.force)
    result = compare.report(runs, figures, gifs=not args.no_gif, workers=args.workers)
    write_stamp(stamp, finished)
    print(compare.summary(result, figures))
    return 0


if __name__ == "__main__":
    sys.exit(main_train())
