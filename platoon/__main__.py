"""Command line: `python -m platoon <command> [args]`.

Each command is the `main(argv)` of the module that owns it, so every module stays usable on its own.

    bench noise     time reset_noise() + forward, factorised vs independent noise (platoon.bench_noise)
    bench env       env steps/s with the numpy vs highway-env observation, and where a step's time goes
    bench train     Alg. 1's loop vs the same env steps with random actions, and where its time goes
    bench acting    each agent's noise sample agent by agent vs in one pass
    bench learn     a gradient step's parts, and what torch.compile or fewer operations would save
    train           train NoisyNet-MADQN or MADQN; resumes from --out (platoon.cli)
    evaluate        greedy evaluation of a checkpoint, the scripted platoon or a random policy (platoon.cli)
    study           step 6: train every study cell x seed in parallel (resumable), summarise (platoon.study)
    diagnose        step 6: a trained network's Q-values in canonical scenes, its action gaps (platoon.diagnostics)
    explore         the exploration screen: sigma0 and the epsilon schedule, tuned equally (platoon.exploration)
    safety-screen   step 6: the shield-aware options, then exploration down to none (platoon.safety_screen)
    compare         step 7: NoisyNet-MADQN vs MADQN at three densities, then its report (platoon.compare)
    ceiling         step 7: the look-ahead planner's episodes for the report's ceiling rows (platoon.ceiling)
"""
from __future__ import annotations

import importlib
import sys

# command -> (module, function): the function takes the remaining arguments
COMMANDS = {
    "bench": ("platoon.bench", "main"),
    "train": ("platoon.cli", "main_train"),
    "evaluate": ("platoon.cli", "main_evaluate"),
    "study": ("platoon.cli", "main_study"),
    "diagnose": ("platoon.cli", "main_diagnose"),
    "compare": ("platoon.cli", "main_compare"),
    "explore": ("platoon.cli_screens", "main_explore"),
    "safety-screen": ("platoon.cli_screens", "main_safety"),
    "ceiling": ("platoon.cli_screens", "main_ceiling"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    usage = f"usage: python -m platoon <command> [args]; commands: {', '.join(sorted(COMMANDS))}"
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__.strip())
        return 0
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        print(f"unknown command {command!r}; {usage}", file=sys.stderr)
        return 2
    module_name, function = COMMANDS[command]
    from platoon.runs import RunFileError

    try:
        return int(getattr(importlib.import_module(module_name), function)(rest) or 0)
    except RunFileError as err:  # a file a command read is not what it should be: one line, exit 2
        print(f"python -m platoon {command}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


if __name__ == "__main__":
    sys.exit(main())
