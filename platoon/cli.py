"""Command line of step 5: `python -m platoon train` and `python -m platoon evaluate` (run bookkeeping, not Alg. 1).

Every error is one line on stderr that says what is wrong and what to do, with exit status 2; nothing in an output
folder changes unless the run goes ahead.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from platoon.env import DENSITIES
from platoon.madqn import (ALGOS, PRESETS, CheckpointError, TrainConfig, evaluate, greedy_policy, load_network,
                           merge, random_policy, scripted_policy, train)


class Parser(argparse.ArgumentParser):
    """argparse, with its errors on one line (no usage block): `prog: error: what is wrong`."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def parse_seeds(text: str) -> list[int]:
    """"100-119" -> [100, ..., 119]; "1,5,9" -> [1, 5, 9]."""
    try:
        if "-" in text:
            lo, hi = (int(t) for t in text.split("-"))
            if hi < lo:
                raise ValueError
            return list(range(lo, hi + 1))
        return [int(t) for t in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"seeds must look like 100-119 or 1,5,9; got {text!r}") from None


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
    except CheckpointError as err:
        parser.error(str(err))
    last = result["episodes"][-1]
    print(f"done: {len(result['episodes'])} episodes, last return {last['return']:.1f}; logs in {args.out}")
    return 0


def main_evaluate(argv: list[str] | None = None) -> int:
    """``python -m platoon evaluate --checkpoint runs/x/checkpoint.pt --seeds 100-119 --json``"""
    parser = Parser(prog="python -m platoon evaluate", description="Greedy evaluation on held-out seeds of a "
                    "checkpoint, the scripted platoon or a random policy. With a checkpoint, its own density and "
                    "env_config are the defaults.")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path)
    source.add_argument("--policy", choices=["scripted", "random"])
    parser.add_argument("--density", choices=list(DENSITIES), default=None,
                        help="default: the checkpoint's, or low for a reference policy")
    parser.add_argument("--seeds", type=parse_seeds, default=parse_seeds("100-119"))
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help='env_config={...}: platoon.env keys, merged into the checkpoint\'s env_config')
    parser.add_argument("--preset", choices=list(PRESETS), default=None,
                        help="with --policy: the scene of a named setting (paper: the paper-literal scene)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)
    env_config = parse_set(parser, args.set, valid=["env_config"]).get("env_config", {})
    if not isinstance(env_config, dict):
        parser.error(f"env_config must be a JSON object such as {{\"duration\": 20}}, got {env_config!r}")
    if args.preset and args.checkpoint:
        parser.error("--preset is for --policy; a checkpoint brings its own settings")
    if args.preset:
        env_config = merge(PRESETS[args.preset], {"env_config": env_config})["env_config"]
    density = args.density
    if args.checkpoint:
        try:
            q_net, cfg = load_network(args.checkpoint)
        except CheckpointError as err:
            parser.error(str(err))
        env_config = {**cfg.env_config, **env_config}
        density = density or cfg.density
        policy, name = greedy_policy(q_net), f"{cfg.algo} ({args.checkpoint})"
    else:
        policy = scripted_policy if args.policy == "scripted" else random_policy(0)
        density, name = density or "low", args.policy
    try:
        metrics = evaluate(policy, density, args.seeds, env_config)
    except (KeyError, ValueError, TypeError) as err:
        parser.error(str(err.args[0] if isinstance(err, KeyError) else err))
    if args.json:
        print(json.dumps(metrics))
    else:
        print(f"{name}, density {density}, {len(args.seeds)} episodes:")
        for k, v in metrics.items():
            print(f"  {k:15s} {v:.3f}" if isinstance(v, float) else f"  {k:15s} {v}")
    return 0


def main_study(argv: list[str] | None = None) -> int:
    """``python -m platoon study [--densities low] [--algos noisynet] [--cells ...] [--seeds 0-2] [--out DIR]``"""
    from platoon import compare

    parser = Parser(prog="python -m platoon study", description="Step 6: train every study cell for every seed "
                    "(resumable: run it again to go on), then summarise the held-out evaluations.")
    parser.add_argument("--densities", default="low", help="comma-separated, of " + ", ".join(DENSITIES))
    parser.add_argument("--algos", default="noisynet", help="comma-separated, of " + ", ".join(ALGOS))
    parser.add_argument("--cells", default=",".join(compare.STUDY_CELLS),
                        help="comma-separated, of " + ", ".join(compare.STUDY_CELLS))
    parser.add_argument("--seeds", type=parse_seeds, default=parse_seeds("0-2"))
    parser.add_argument("--episodes", type=int, default=None, help="training episodes of every run")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="TrainConfig fields applied to every cell; an env_config merges into each cell's")
    parser.add_argument("--workers", type=int, default=None, help="parallel runs (default: one per core)")
    parser.add_argument("--backend", choices=compare.BACKENDS, default="process")
    parser.add_argument("--address", default=None, help="Ray cluster address (default: start a local one)")
    parser.add_argument("--out", type=Path, default=Path("results/study"))
    parser.add_argument("--report", action="store_true", help="only summarise the finished runs; train nothing")
    parser.add_argument("--preset", choices=list(PRESETS), default="default",
                        help="named settings every cell starts from (paper: the paper-literal setting)")
    args = parser.parse_args(argv)

    def pick(text: str, valid, what: str) -> list[str]:
        chosen = [t for t in text.split(",") if t]
        bad = [t for t in chosen if t not in valid]
        if bad or not chosen:
            parser.error(f"unknown {what} {bad or text!r}; valid: {', '.join(valid)}")
        return chosen

    cells = {name: merge(PRESETS[args.preset], compare.STUDY_CELLS[name])
             for name in pick(args.cells, compare.STUDY_CELLS, "cell(s)")}
    overrides = parse_set(parser, args.set) | ({"episodes": args.episodes} if args.episodes else {})
    try:
        runs = compare.plan(compare.grid(cells, pick(args.densities, DENSITIES, "density"),
                                         pick(args.algos, ALGOS, "algo")), args.seeds, args.out, overrides)
    except (KeyError, ValueError, TypeError) as err:
        parser.error(str(err.args[0] if isinstance(err, KeyError) else err))
    grid = compare.grid(cells, pick(args.densities, DENSITIES, "density"), pick(args.algos, ALGOS, "algo"))
    if args.report and not args.out.is_dir():
        parser.error(f"no study at {args.out}; run it first (without --report) or give its --out")
    if not args.report:
        compare.sweep(runs, args.workers, args.backend, args.address)
    refs = compare.references({name: merge(values, overrides) for name, values in grid.items()}, args.out)
    text = compare.format_summary(compare.summarise(runs)) + "\n\nReference policies in the same scenes:\n\n" + \
        compare.format_references(refs)
    print(text)
    (args.out / "summary.md").write_text(f"Held-out evaluation on env seeds {compare.FINAL_EVAL_SEEDS[0]}-"
                                         f"{compare.FINAL_EVAL_SEEDS[-1]}: median [95% bootstrap CI] over "
                                         f"seeds.\n\n{text}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main_train())
