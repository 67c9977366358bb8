"""Every committed figure is current by what it was drawn from. A notebook's figure records its inputs beside it
(`platoon.provenance.record`: the notebook and its step's defaults); a report's figures record the runs they read
(`report.runs.json`). Each is recomputed here from today's code and committed results: a figure whose inputs
changed fails, naming the command that redraws it."""
import json
from pathlib import Path

import pytest

from platoon import compare, provenance, tables
from platoon.madqn import TrainConfig
from platoon.noisy import DEFAULTS as NOISY_DEFAULTS
from platoon.replay import DEFAULTS as REPLAY_DEFAULTS
from platoon.rewards import RewardConfig
from platoon.scenes import DEFAULT_ENV_CONFIG, DENSITIES, PAPER_ENV_CONFIG
from platoon.settings import PRESETS

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ROOT / "figures"
# notebook prefix -> the inputs its figures are drawn from today (what the notebook records as INPUTS)
TODAY = {
    "01": lambda: {"noisy.DEFAULTS": NOISY_DEFAULTS},
    "02": lambda: {"RewardConfig": RewardConfig()},
    "03": lambda: {"DEFAULT_ENV_CONFIG": DEFAULT_ENV_CONFIG, "PAPER_ENV_CONFIG": PAPER_ENV_CONFIG,
                   "DENSITIES": DENSITIES},
    "04": lambda: {"replay.DEFAULTS": REPLAY_DEFAULTS},
    "05": lambda: {"TrainConfig": TrainConfig()},
    "06": lambda: {"TrainConfig": TrainConfig(), "study_runs": sorted(
        p.parent.relative_to(ROOT).as_posix() for p in (ROOT / "results" / "study").glob("*/seed*/final_eval.json"))},
}
# Figures drawn before they recorded their inputs; each leaves this list when its notebook's full mode redraws it.
NOT_YET_RECORDED = set()
NOTEBOOK_FIGURES = sorted(p.name for p in FIGURES.glob("0*.png"))


@pytest.mark.parametrize("name", NOTEBOOK_FIGURES)
def test_a_notebook_figure_was_drawn_from_todays_defaults(name):
    notebook = next((ROOT / "notebooks").glob(f"{name[:2]}_*.ipynb"))
    redraw = f"redraw it: run {notebook.relative_to(ROOT)} in full mode (PLATOON_QUICK unset)"
    saved = provenance.recorded(FIGURES / name)
    if name in NOT_YET_RECORDED:
        assert saved is None, f"{name} records its inputs now: take it off NOT_YET_RECORDED"
        return
    assert saved is not None, f"figures/{name} records no inputs; {redraw}"
    assert saved["notebook"] == notebook.stem
    assert saved["inputs"] == provenance.plain(TODAY[name[:2]]()), f"figures/{name} is stale; {redraw}"


def test_every_recorded_input_file_belongs_to_a_figure():
    orphans = [p.name for p in FIGURES.rglob("*.inputs.json") if not p.with_name(p.name[:-12] + ".png").exists()]
    assert not orphans


@pytest.mark.parametrize("preset", [p for p in compare.PLANS if (ROOT / compare.default_out(p)).is_dir()])
def test_a_report_was_drawn_from_every_finished_run(preset):
    """`<figures>/report.runs.json` lists the runs the report read; it must be every finished run on disk."""
    out, figures = ROOT / compare.default_out(preset), ROOT / compare.default_figures(preset)
    runs = compare.comparison(preset, out=out)
    finished = sorted(str(r.folder.relative_to(out)) for g in tables.finished(runs).values() for r in g)
    stamp = figures / "report.runs.json"
    redraw = f"run python -m platoon compare --preset {preset} --report"
    assert stamp.exists(), f"{stamp.relative_to(ROOT)} is missing; {redraw}"
    read = sorted(json.loads(stamp.read_text())["finished_runs"])
    assert read == finished, (f"{figures.relative_to(ROOT)} was drawn from {len(read)} runs, {len(finished)} are "
                              f"finished: run python -m platoon compare --preset {preset} --report")


def test_figures_of_todays_default_are_the_default_presets():
    """TODAY reads TrainConfig() for notebook 05: the default preset is TrainConfig() itself."""
    assert PRESETS["default"] == {}


def test_the_exploration_figure_was_drawn_from_every_finished_screen_run(monkeypatch):
    """`results/exploration/summary.runs.json` lists the screen's runs that `explore --report` read for its summary
    and figures/exploration.png; it must be every finished run of the screen on disk."""
    from platoon import exploration

    monkeypatch.chdir(ROOT)  # the screen's folders are named from the repo's root
    _, diffs, _ = exploration.screen()
    finished = sorted(f"{'/'.join(cell)}/seed{k}" for cell, per_seed in diffs.items() for k in per_seed)
    read = sorted(json.loads((ROOT / "results" / "exploration" / "summary.runs.json").read_text())["finished_runs"])
    assert read == finished, "run python -m platoon explore --report to redraw figures/exploration.png"


def test_the_safety_screen_figure_was_drawn_from_every_finished_screen_run():
    """`results/safety-screen/summary.runs.json` lists the runs `safety-screen --report` read for its summary and
    figures/safety_screen.png: every run of the screen with its unshielded evaluation on disk (none before the
    first has finished: then neither file is committed)."""
    from platoon import safety_screen

    out = ROOT / safety_screen.OUT
    finished = sorted(f.parent.relative_to(out).as_posix() for f in out.glob("*/*/*/*/seed*/final_eval.json")
                      if "unshielded" in json.loads(f.read_text()))
    stamp = out / "summary.runs.json"
    read = sorted(json.loads(stamp.read_text())["finished_runs"]) if stamp.exists() else []
    assert read == finished, "run python -m platoon safety-screen --report to redraw figures/safety_screen.png"
    assert (FIGURES / "safety_screen.png").exists() == bool(finished)
