"""The notebooks: stored without outputs, one per step, each importing (never redefining) its module."""
import ast
import importlib
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STEPS = {"01": "noisy", "02": "rewards", "03": "env", "04": "replay", "05": "madqn"}
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def code_cells(path):
    return [c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]


def test_one_notebook_per_step_so_far():
    prefixes = {p.name[:2] for p in NOTEBOOKS}
    assert prefixes <= set(STEPS) | {"06"}
    assert {"01", "02", "04"} <= prefixes


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_stored_without_outputs(path):
    dirty = [i for i, c in enumerate(code_cells(path)) if c.get("outputs") or c.get("execution_count") is not None]
    assert not dirty, f"{path.name}: code cells {dirty} have stored outputs; clear them before committing"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_reads_quick_mode_and_imports_its_module_without_redefining_it(path):
    source = "\n".join("".join(c["source"]) for c in code_cells(path))
    assert "PLATOON_QUICK" in source
    module_name = STEPS.get(path.name[:2])
    if module_name is None:
        return
    assert f"platoon.{module_name}" in source or f"from platoon import {module_name}" in source
    module = importlib.import_module(f"platoon.{module_name}")
    public = {n for n, v in vars(module).items() if callable(v) and getattr(v, "__module__", "") == module.__name__}
    tree = ast.parse("\n".join(line for line in source.splitlines() if not line.lstrip().startswith(("%", "!"))))
    defined = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    assert not (defined & public), f"{path.name} redefines {sorted(defined & public)} from platoon.{module_name}"


def test_cli_dispatch_errors(capsys):
    from platoon.__main__ import main

    assert main(["fly"]) == 2 and "unknown command 'fly'" in capsys.readouterr().err
    assert main(["bench", "gpu"]) == 2 and "noise" in capsys.readouterr().err
    assert main([]) == 0 and "bench noise" in capsys.readouterr().out
