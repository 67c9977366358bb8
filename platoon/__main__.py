"""Command line: `python -m platoon <command> [args]`.

Each command is the `main(argv)` of the module that owns it, so every module stays usable on its own.

    bench noise     time reset_noise() + forward, factorised vs independent noise (platoon.noisy)
    bench env       env steps/s with the numpy vs highway-env observation, and where a step's time goes
    bench train     a training run's wall time vs the same env steps with random actions (platoon.madqn)
    train           train NoisyNet-MADQN or MADQN; resumes from --out (platoon.madqn)
    evaluate        greedy evaluation of a checkpoint, the scripted platoon or a random policy (platoon.madqn)
"""
from __future__ import annotations

import importlib
import sys

# command -> (module, function); the bench sub-command picks the module by its first argument
COMMANDS = {
    "bench": None,
    "train": ("platoon.madqn", "main_train"),
    "evaluate": ("platoon.madqn", "main_evaluate"),
}
BENCHES = {
    "noise": "platoon.noisy",
    "env": "platoon.env",
    "train": "platoon.madqn",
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
    if command == "bench":
        if not rest or rest[0] not in BENCHES:
            got = repr(rest[0]) if rest else "nothing"
            print(f"bench needs one of {', '.join(sorted(BENCHES))}; got {got}", file=sys.stderr)
            return 2
        module = importlib.import_module(BENCHES[rest[0]])
        return int(module.bench(rest[1:]) or 0)
    module_name, function = COMMANDS[command]
    return int(getattr(importlib.import_module(module_name), function)(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
