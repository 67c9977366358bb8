"""The package's shape: importing one step never imports a later one, concept modules hold no benchmarks, and
nothing tracked cites a file outside the repo (the paper notes are docs/paper.md)."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# step module -> modules it must not load (later steps, and highway-env for the steps before the env)
LATER = {
    "platoon.noisy": ["highway_env", "platoon.rewards", "platoon.env", "platoon.replay", "platoon.madqn"],
    "platoon.bench_noise": ["highway_env", "platoon.rewards", "platoon.env", "platoon.madqn", "platoon.cli"],
    "platoon.rewards": ["torch", "highway_env", "platoon.env", "platoon.replay", "platoon.madqn"],
    "platoon.env": ["torch", "platoon.scripted", "platoon.replay", "platoon.madqn"],
    "platoon.scripted": ["torch", "platoon.replay", "platoon.madqn"],
    "platoon.replay": ["highway_env", "platoon.env", "platoon.madqn"],
    "platoon.evaluation": ["platoon.replay", "platoon.dqfd", "platoon.runs", "platoon.madqn"],
    "platoon.dqfd": ["platoon.runs", "platoon.madqn", "platoon.sweep"],
    "platoon.runs": ["platoon.replay", "platoon.dqfd", "platoon.madqn"],
    "platoon.madqn": ["platoon.sweep", "platoon.study", "platoon.compare", "platoon.bench", "platoon.cli"],
    "platoon.stats": ["torch", "highway_env", "platoon.env", "platoon.madqn"],
    "platoon.sweep": ["platoon.learned", "platoon.study", "platoon.compare", "platoon.figures"],
    "platoon.learned": ["platoon.study", "platoon.tables", "platoon.compare", "platoon.figures"],
    "platoon.study": ["platoon.exploration", "platoon.tables", "platoon.compare", "platoon.figures"],
    "platoon.tables": ["platoon.figures", "platoon.compare"],
}
# Every module of the package in import order: a module may import (at the top or inside a function) only the
# ones before it, so no two modules import each other. Steps 1-7 in order; a step's benchmark right after it;
# provenance (what a figure was drawn from) first, so that every notebook can record its figures' inputs.
ORDER = ["provenance", "noisy", "bench_noise", "rewards", "observation", "vehicles", "scenes", "env", "scripted",
         "planner", "bench_env", "pettingzoo_env", "replay", "evaluation", "dqfd", "shield", "settings", "runs",
         "madqn", "diagnostics", "sb3_learner", "stats", "sweep", "learned", "study_cells", "study", "exploration",
         "safety_screen", "tables", "figures", "ceiling", "goals", "compare", "cli", "cli_screens", "bench", "__main__"]


def platoon_imports(path: Path) -> set[str]:
    """The platoon modules a file imports anywhere in it (`from platoon.x import`, `from platoon import x`)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("platoon."):
            found.add(node.module.split(".")[1])
        elif isinstance(node, ast.ImportFrom) and node.module == "platoon":
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[1] for a in node.names if a.name.startswith("platoon.")}
    return found


def test_every_module_imports_only_earlier_ones():
    assert sorted(p.stem for p in (ROOT / "platoon").glob("*.py") if p.stem != "__init__") == sorted(ORDER)
    later = {name: [m for m in platoon_imports(ROOT / "platoon" / f"{name}.py") if ORDER.index(m) >= ORDER.index(name)]
             for name in ORDER}
    assert not {k: v for k, v in later.items() if v}, "a module imports itself or a later one"


def test_step_5_tells_alg_1_in_at_most_350_lines():
    assert len((ROOT / "platoon" / "madqn.py").read_text().splitlines()) <= 350


@pytest.mark.parametrize("module", LATER)
def test_importing_a_step_loads_no_later_step(module):
    code = f"import sys, {module}; print(' '.join(m for m in {LATER[module]!r} if m in sys.modules))"
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert not loaded, f"import {module} also imported {loaded}"


CONCEPTS = [m for m in ORDER if not m.startswith("bench") and m not in ("cli", "__main__")]


@pytest.mark.parametrize("name", CONCEPTS)
def test_concept_modules_hold_no_benchmark_code(name):
    tree = ast.parse((ROOT / "platoon" / f"{name}.py").read_text())
    names = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    imports = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))
               for a in n.names} | {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
                                     and n.module}
    assert not {n for n in names if "bench" in n or "profile" in n or n.startswith("time_")}
    assert not imports & {"timeit", "cProfile", "pstats", "argparse"}


# --- self-contained: nothing tracked points outside the repo -----------------------------------------------------
# The strings are split so that this file does not contain them itself.
OUTSIDE = ("PAPER_" + "NOTES", "../" + "shared")
TEXT_SUFFIXES = (".py", ".md", ".ipynb", ".txt", ".cfg", ".toml")


def tracked_text_files(notebooks: bool) -> list[Path]:
    """Tracked files with a text suffix (`git ls-files`): the notebooks, or everything else."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    paths = [ROOT / p for p in listed.decode().split("\0") if p.endswith(TEXT_SUFFIXES)]
    return [p for p in paths if p.is_file() and (p.suffix == ".ipynb") == notebooks]


def outside_citations(paths: list[Path]) -> list[str]:
    """'path:line: text' for every line that cites a file outside the repo."""
    return [f"{p.relative_to(ROOT)}:{n}: {line.strip()[:100]}" for p in paths
            for n, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1)
            if any(s in line for s in OUTSIDE)]


def test_no_tracked_file_points_outside_the_repo():
    files = tracked_text_files(notebooks=False)
    assert any(p.name == "README.md" for p in files) and any(p.parent.name == "platoon" for p in files)
    found = outside_citations(files)
    assert not found, "cite docs/paper.md §k instead of files a clone does not have:\n" + "\n".join(found)


def test_no_notebook_points_outside_the_repo():
    files = tracked_text_files(notebooks=True)
    assert files
    found = outside_citations(files)
    assert not found, "cite docs/paper.md §k instead of files a clone does not have:\n" + "\n".join(found)


def test_paper_notes_are_in_the_repo_with_full_references():
    text = (ROOT / "docs" / "paper.md").read_text(encoding="utf-8")
    headings = [line for line in text.splitlines() if line.startswith("## ")]
    # the seven sections that docstrings cite as "docs/paper.md §k", in order, then the references last
    numbered = [h.split()[1] for h in headings if h.split()[1].rstrip(".").isdigit()]
    assert numbered == [f"{k}." for k in range(1, 8)]
    assert headings[-1] == "## References"
    references = text.split("\n## References\n", 1)[1]
    for key in ("[paper]", "[chen2021]", "[fortunato2018]", "[mnih2015]", "[vanhasselt2016]", "[wang2016]",
                "[hester2018]", "[leurent2018]"):
        assert f"**{key}**" in references, key
    assert "2105.05701" in references and "On-Ramp Merging" in references
    # every [key] the code or the README cites is among them
    cited = {key for p in [ROOT / "README.md", *sorted((ROOT / "platoon").glob("*.py"))]
             for key in re.findall(r"\[([a-z]+\d{4})\]", p.read_text(encoding="utf-8"))}
    assert cited and not {k for k in cited if f"**[{k}]**" not in references}


# "issue" and a number: a student has no issue tracker; name the thing itself. Split so this file does not match.
ISSUE = re.compile(r"\b" + "iss" + r"ues?\s*#?\d+", re.IGNORECASE)


def test_no_tracked_file_outside_results_mentions_an_issue_number():
    paths = [p for p in tracked_text_files(notebooks=False) + tracked_text_files(notebooks=True)
             if p.relative_to(ROOT).parts[0] != "results"]
    found = [f"{p.relative_to(ROOT)}:{n}: {line.strip()[:100]}" for p in paths
             for n, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1)
             if ISSUE.search(line)]
    assert not found, "name the thing itself, not an issue number:\n" + "\n".join(found)


def test_the_readme_names_what_each_module_needs():
    """The README's table of modules lists every module in import order with exactly the modules it imports."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| `(\w+)\.py` \| (.*) \|$", text, re.M)
    assert [m for m, _ in rows] == [m for m in ORDER if m != "__main__"]
    for module, needs in rows:
        listed = set(re.findall(r"`(\w+)\.py`", needs))
        assert listed == platoon_imports(ROOT / "platoon" / f"{module}.py"), f"README: what {module}.py needs"
