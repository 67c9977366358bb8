"""The package's shape: importing one step never imports a later one, and concept modules hold no benchmarks."""
import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# step module -> modules it must not load (later steps, and highway-env for the steps before the env)
LATER = {
    "platoon.noisy": ["highway_env", "platoon.rewards", "platoon.env", "platoon.replay", "platoon.madqn"],
    "platoon.rewards": ["torch", "highway_env", "platoon.env", "platoon.replay", "platoon.madqn"],
    "platoon.env": ["torch", "platoon.replay", "platoon.madqn"],
    "platoon.replay": ["highway_env", "platoon.env", "platoon.madqn"],
    "platoon.madqn": ["platoon.bench", "platoon.cli"],
}


@pytest.mark.parametrize("module", LATER)
def test_importing_a_step_loads_no_later_step(module):
    code = f"import sys, {module}; print(' '.join(m for m in {LATER[module]!r} if m in sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert not loaded, f"import {module} also imported {loaded}"


@pytest.mark.parametrize("name", ["noisy", "rewards", "env", "replay", "madqn"])
def test_concept_modules_hold_no_benchmark_code(name):
    tree = ast.parse((ROOT / "platoon" / f"{name}.py").read_text())
    names = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    imports = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))
               for a in n.names} | {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
                                     and n.module}
    assert not {n for n in names if "bench" in n or "profile" in n or n.startswith("time_")}
    assert not imports & {"timeit", "cProfile", "pstats", "argparse"}
