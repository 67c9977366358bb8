"""The notebooks: stored without outputs, one per step, each importing (never redefining) its module.

"Never redefining" has two parts. A notebook defines no function or class of the same name as one of its module,
and it does not re-implement a module's computation under another name: an expression of at least
`MIN_NODES` nodes that computes something (`_computes`: not only selects) and whose normalised shape (`_shapes`)
also occurs in a function body of a step's module (every
module of STEPS that exists), of the platoon modules those build on, or of any platoon module the notebook
imports, counts as a re-implementation. It is allowed only where the same cell compares it with the module's own
result (an assert, np.testing.*, torch.testing.*, pytest.approx, allclose, isclose, array_equal, equal), as when a
notebook shows that the module computes the formula it prints.
"""
import ast
import importlib
import json
import re
from functools import lru_cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
STEPS = {"01": "noisy", "02": "rewards", "03": "env", "04": "replay", "05": "madqn", "06": "study", "07": "compare"}
REQUIRED = tuple(STEPS)  # every step has landed: each must have its notebook
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
MIN_NODES = 8  # smallest normalised expression that counts as a re-implementation (TD target 9, clipped r_os 10)


def code_cells(path):
    return [c for c in json.loads(path.read_text())["cells"] if c["cell_type"] == "code"]


def cell_sources(path):
    # IPython magics and shell lines are not Python
    return ["\n".join(line for line in "".join(c["source"]).splitlines() if not line.lstrip().startswith(("%", "!")))
            for c in code_cells(path)]


def test_every_notebook_belongs_to_a_step_and_every_step_has_its_notebook():
    unknown = [p.name for p in NOTEBOOKS if p.name[:2] not in STEPS]
    assert not unknown, f"notebooks without a known step prefix {sorted(STEPS)}: {unknown}"
    prefixes = {p.name[:2] for p in NOTEBOOKS}
    missing = [f"{s} ({STEPS[s]})" for s in REQUIRED if s not in prefixes]
    assert not missing, f"steps without a notebook: {missing}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_stored_without_outputs(path):
    dirty = [i for i, c in enumerate(code_cells(path)) if c.get("outputs") or c.get("execution_count") is not None]
    assert not dirty, f"{path.name}: code cells {dirty} have stored outputs; clear them before committing"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_every_cell_has_an_id(path):
    """nbformat 4.5 cells carry an id; without one nbformat warns now (MissingIDFieldWarning) and errors later."""
    missing = [i for i, c in enumerate(json.loads(path.read_text())["cells"]) if not c.get("id")]
    assert not missing, f"{path.name}: cells {missing} have no id; run nbformat.validator.normalize on it"


# ----- "never redefines": normalised expression shapes -----------------------------------------------------------
_ARITHMETIC = (ast.BinOp, ast.UnaryOp, ast.BoolOp, ast.Compare, ast.IfExp)
_OPERATORS = (ast.operator, ast.unaryop, ast.boolop, ast.cmpop)
_CONTEXTS = (ast.expr_context,)


def _callee(func):
    # the last name of a call's function (np.clip -> "clip"), the one name a shape keeps
    return func.attr if isinstance(func, ast.Attribute) else func.id if isinstance(func, ast.Name) else "?"


def _shapes(tree):
    """{id(expr node): (shape, size)} for every expression node of `tree`.

    The shape keeps the arithmetic (operators, calls of functions whose arguments compute something, their
    callee's last name, subscripts, comprehensions) and replaces every name, attribute, constant, f-string and
    any subexpression that computes nothing (no arithmetic inside: `x`, `cfg.v_min`, `q.max(dim=1).values`,
    `target_net(next_obs)`) by one placeholder of size 1. Size: the number of nodes of the shape.
    """
    out = {}

    def visit(node):
        if isinstance(node, ast.keyword):  # f(x, k=v): the keyword's name is dropped, its value kept
            return visit(node.value)
        children = [c for c in ast.iter_child_nodes(node) if not isinstance(c, _OPERATORS + _CONTEXTS)]
        results = [visit(c) for c in children]
        if isinstance(node, ast.JoinedStr):  # an f-string formats, it computes nothing itself
            out[id(node)] = ("_", 1)
            return "_", 1, False
        arithmetic = isinstance(node, _ARITHMETIC) or any(r[2] for r in results)
        if isinstance(node, ast.expr) and not arithmetic:
            shape, size = "_", 1
        else:
            label = type(node).__name__
            if isinstance(node, (ast.BinOp, ast.UnaryOp, ast.BoolOp)):
                label += ":" + type(node.op).__name__
            elif isinstance(node, ast.Compare):
                label += ":" + ",".join(type(op).__name__ for op in node.ops)
            elif isinstance(node, ast.Call):
                label += ":" + _callee(node.func)
                if not results[0][2]:
                    results = results[1:]  # a callee that computes nothing is in the label
            shape, size = (label, *(r[0] for r in results)), 1 + sum(r[1] for r in results)
        if isinstance(node, ast.expr):
            out[id(node)] = (shape, size)
        return shape, size, arithmetic

    visit(tree)
    return out


@lru_cache(maxsize=None)
def _module_tree(name):
    return ast.parse((ROOT / "platoon" / f"{name}.py").read_text())


def _platoon_imports(tree):
    """Names of the platoon modules `tree` imports (platoon.x -> "x"), and the local names they bind."""
    modules, names = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "platoon":
                modules |= {a.name for a in node.names}
                names |= {a.asname or a.name for a in node.names}
            elif node.module.startswith("platoon."):
                modules.add(node.module.split(".")[1])
                names |= {a.asname or a.name for a in node.names}
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("platoon."):
                    modules.add(a.name.split(".")[1])
                    names.add(a.asname or "platoon")
    return {m for m in modules if (ROOT / "platoon" / f"{m}.py").exists()}, names


def _builds_on(modules):
    """`modules` and every platoon module they import, transitively."""
    todo, seen = list(modules), set()
    while todo:
        name = todo.pop()
        if name not in seen:
            seen.add(name)
            todo += _platoon_imports(_module_tree(name))[0]
    return seen


def _computes(shape) -> bool:
    """Whether a shape does arithmetic or calls something on computed arguments, beyond comparisons and boolean
    logic: `[r for r in runs if r.seed > 0]` only selects, so it is no one's computation to re-implement."""
    if not isinstance(shape, tuple):
        return False
    label = shape[0]
    if label.startswith(("BinOp", "Call:", "IfExp")) or (label.startswith("UnaryOp") and label != "UnaryOp:Not"):
        return True
    return any(_computes(child) for child in shape[1:])


@lru_cache(maxsize=None)
def _module_shapes(name):
    """{shape: "module.function"} of every expression of at least MIN_NODES nodes in a function body of `name`."""
    tree = _module_tree(name)
    shapes = _shapes(tree)
    found = {}
    for fn in ast.walk(tree):
        if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for stmt in fn.body:
                for node in ast.walk(stmt):
                    shape, size = shapes.get(id(node), (None, 0))
                    if size >= MIN_NODES and _computes(shape):
                        found.setdefault(shape, f"platoon.{name}.{fn.name}")
    return found


_COMPARISONS = re.compile(r"(^|\.)testing\.\w+$|^pytest\.approx$|(^|\.)(allclose|isclose|array_equal|equal)$")


def _dotted(func):
    parts = []
    while isinstance(func, ast.Attribute):
        parts.append(func.attr)
        func = func.value
    return ".".join([func.id, *reversed(parts)]) if isinstance(func, ast.Name) else ""


def _comparisons(cell):
    for node in ast.walk(cell):
        if isinstance(node, ast.Assert):
            yield node.test
        elif isinstance(node, ast.Call) and _COMPARISONS.search(_dotted(node.func)):
            yield node


def _stored_names(targets):
    return {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}


def _assignments(tree):
    """(stored names, value) of every assignment and for loop in `tree`."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign):
            yield _stored_names(node.targets), node.value
        elif isinstance(node, (ast.AugAssign, ast.AnnAssign)) and node.value is not None:
            yield _stored_names([node.target]), node.value
        elif isinstance(node, (ast.For, ast.comprehension)):
            yield _stored_names([node.target]), node.iter
        elif isinstance(node, ast.NamedExpr):
            yield _stored_names([node.target]), node.value


def _mentions(node, names, dumps=()):
    return any((isinstance(n, ast.Name) and n.id in names) or (dumps and ast.dump(n) in dumps) for n in ast.walk(node))


def _module_results(notebook, platoon_names):
    """Names that hold what platoon code computed, assigned anywhere in the notebook from a call of a platoon
    function or of a method of such a result: `r = agent_rewards(...)`, `env = make_env()`, `info = env.step(a)[4]`.
    A class (capitalised: `cfg = RewardConfig()`) does not count: its instance holds settings, not results."""
    functions = {n for n in platoon_names if not n[:1].isupper()}
    results, grew = set(), True
    while grew:
        grew = False
        for names, value in _assignments(notebook):
            if not names <= results and any(
                    isinstance(c, ast.Call) and _mentions(c.func, functions | results) for c in ast.walk(value)):
                results |= names
                grew = True
    return functions | results


def _compared_with_module(expr, cell, module_names):
    """True if a comparison in `cell` holds `expr` (or a name computed from it) and a module result."""
    dump = {ast.dump(expr)}
    derived, grew = set(), True
    while grew:  # names computed from expr, directly or through other such names
        grew = False
        for names, value in _assignments(cell):
            if not names <= derived and _mentions(value, derived, dump):
                derived |= names
                grew = True
    return any(_mentions(c, derived, dump) and _mentions(c, module_names - derived) for c in _comparisons(cell))


def reimplementations(path):
    """[(cell number, source of the expression, "platoon.module.function")] for `path`, one per outermost match."""
    cells = cell_sources(path)
    trees = [ast.parse(src) for src in cells]
    notebook = ast.Module(body=[s for t in trees for s in t.body], type_ignores=[])
    modules, platoon_names = _platoon_imports(notebook)
    steps = {m for m in STEPS.values() if (ROOT / "platoon" / f"{m}.py").exists()}
    pool = {}
    for name in sorted(_builds_on(modules | steps)):
        for shape, where in _module_shapes(name).items():
            pool.setdefault(shape, where)
    module_names = _module_results(notebook, platoon_names)
    found = []
    for k, (src, tree) in enumerate(zip(cells, trees)):
        shapes = _shapes(tree)
        inside = set()  # nodes below a match already reported
        for node in ast.walk(tree):  # breadth first: outer expressions come first
            shape, size = shapes.get(id(node), (None, 0))
            if id(node) in inside or size < MIN_NODES or shape not in pool:
                continue
            inside |= {id(n) for n in ast.walk(node)}
            if not _compared_with_module(node, tree, module_names):
                found.append((k, ast.get_source_segment(src, node), pool[shape]))
    return found


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_reads_quick_mode_and_imports_its_module_without_redefining_it(path):
    source = "\n".join(cell_sources(path))
    assert "PLATOON_QUICK" in source
    module_name = STEPS.get(path.name[:2])
    assert module_name, f"{path.name}: unknown step prefix"
    assert f"platoon.{module_name}" in source or f"from platoon import {module_name}" in source, (
        f"{path.name} does not import platoon.{module_name}")
    module = importlib.import_module(f"platoon.{module_name}")
    public = {n for n, v in vars(module).items() if callable(v) and getattr(v, "__module__", "") == module.__name__}
    tree = ast.parse(source)
    defined = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    assert not (defined & public), f"{path.name} redefines {sorted(defined & public)} from platoon.{module_name}"
    found = reimplementations(path)
    assert not found, f"{path.name} re-implements module code instead of calling it (or comparing with it): " + (
        "; ".join(f"code cell {k}: `{src}` has the shape of an expression in {where}" for k, src, where in found))


def test_cli_dispatch_errors(capsys):
    from platoon.__main__ import main

    assert main(["fly"]) == 2 and "unknown command 'fly'" in capsys.readouterr().err
    assert main(["bench", "gpu"]) == 2 and "noise" in capsys.readouterr().err
    assert main([]) == 0 and "bench noise" in capsys.readouterr().out
