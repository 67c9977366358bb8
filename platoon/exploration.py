"""Step 6, the exploration screen: NoisyNet-MADQN's σ0 and MADQN's ε schedule, tuned with equal effort.

Three values per algorithm (`EXPLORATION`), in the paper-literal and the default setting, at low and high density,
training seeds 0-4, held-out scenes `evaluation.HELD_OUT_SEEDS`. The values before the screen (`CURRENT`) were run
by the earlier comparisons (`SCREEN_SETTINGS`), so they are not trained again. The rule (`choose_exploration`) was
committed before the runs; a choice at an edge of its grid grows both algorithms' grids of that setting one step
(`EXTENSION`). A screen only chooses: its runs are never reported as results (`python -m platoon explore`).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from platoon.learned import best_constant, read_references
from platoon.settings import PRESETS, merge
from platoon.stats import format_interval, t_interval
from platoon.sweep import read_eval

SCREEN_SETTINGS = {  # setting -> (the preset of its values before the screen, the comparison that ran them)
    "default": ("default-before-screen", "results/compare-default-before-screen"),
    "paper": ("paper-before-screen", "results/compare-paper-before-screen"),
}
SCREEN_DENSITIES = ("low", "high")
EXPLORATION = {  # algo -> {value name: TrainConfig fields}, from less exploration to more
    "noisynet": {"sigma0-0.1": {"sigma0": 0.1}, "sigma0-0.25": {"sigma0": 0.25}, "sigma0-0.5": {"sigma0": 0.5}},
    "madqn": {"eps-0.01-100": {"eps_end": 0.01, "eps_decay_episodes": 100},
              "eps-0.05-100": {"eps_end": 0.05, "eps_decay_episodes": 100},
              "eps-0.1-100": {"eps_end": 0.1, "eps_decay_episodes": 100}},
}
CURRENT = {"noisynet": "sigma0-0.5", "madqn": "eps-0.05-100"}  # the values before the screen (settings.BEFORE_SCREEN)
# If a choice is at an edge of its grid, both algorithms' grids of that setting grow one step past that side.
EXTENSION = {"less": {"noisynet": ("sigma0-0.05", {"sigma0": 0.05}),
                      "madqn": ("eps-0.005-100", {"eps_end": 0.005, "eps_decay_episodes": 100})},
             "more": {"noisynet": ("sigma0-1", {"sigma0": 1.0}),
                      "madqn": ("eps-0.2-100", {"eps_end": 0.2, "eps_decay_episodes": 100})}}


def exploration_cells(values: dict[str, dict[str, dict]] = EXPLORATION) -> dict[str, dict]:
    """The screen's cells to train, `<setting>/<density>/<algo>/<value>`, without the current values (their runs
    are the comparisons')."""
    return {f"{s}/{d}/{a}/{name}": merge(PRESETS[preset], {"density": d, "algo": a, **fields})
            for s, (preset, _) in SCREEN_SETTINGS.items() for d in SCREEN_DENSITIES for a, algo_grid in values.items()
            for name, fields in algo_grid.items() if name != CURRENT[a]}


def screen_folder(setting: str, density: str, algo: str, value: str, out: str | os.PathLike) -> Path:
    """Where one screen value's seeds live: its comparison's folder for the current value, else `out`'s."""
    if value == CURRENT[algo]:
        return Path(SCREEN_SETTINGS[setting][1]) / density / algo
    return Path(out) / setting / density / algo / value


def screen_differences(out: str | os.PathLike = "results/exploration", seeds=range(5),
                       values: dict[str, dict[str, dict]] = EXPLORATION) -> dict[tuple[str, str, str, str], dict]:
    """Per (setting, density, algo, value): {seed: the mean over scenes of (learner - the best constant platoon of
    the scene)} for the seeds whose final_eval.json is on disk (a mean of differences on the same scenes is the
    difference of the means)."""
    diffs = {}
    for setting, (_, compare_out) in SCREEN_SETTINGS.items():
        refs = read_references(compare_out)
        for density in SCREEN_DENSITIES:
            if density not in refs:
                continue
            constant = refs[density][best_constant(refs[density])]["mean_return"]
            for algo, algo_grid in values.items():
                for value in algo_grid:
                    folder = screen_folder(setting, density, algo, value, out)
                    files = {k: folder / f"seed{k}" / "final_eval.json" for k in seeds}
                    diffs[setting, density, algo, value] = {k: read_eval(f)["mean_return"] - constant
                                                            for k, f in files.items() if f.exists()}
    return diffs


def choose_exploration(out: str | os.PathLike = "results/exploration", seeds=range(5),
                       values: dict[str, dict[str, dict]] = EXPLORATION) -> dict[tuple[str, str], dict]:
    """The screen's choice rule, stated before its runs. For each (setting, algo): the value with the highest mean,
    over low and high density, of the per-seed mean over scenes of (learner - the best constant platoon of the
    scene); a tie goes to the current value. -> {(setting, algo): {"scores": {value: score or None if a seed is
    missing}, "chosen": value or None (not every score known), "edge": "less" | "more" | None}}; "edge" says the
    chosen value is at that end of the grid, so both algorithms' grids of the setting grow one step (EXTENSION)."""
    diffs, seeds = screen_differences(out, seeds, values), list(seeds)
    choice = {}
    for setting in SCREEN_SETTINGS:
        for algo, algo_grid in values.items():
            scores = {}
            for value in algo_grid:
                per_seed = [diffs.get((setting, d, algo, value), {}) for d in SCREEN_DENSITIES]
                complete = all(sorted(p) == sorted(seeds) for p in per_seed)
                scores[value] = float(np.mean([np.mean(list(p.values())) for p in per_seed])) if complete else None
            chosen = edge = None
            if all(s is not None for s in scores.values()):
                best = max(scores.values())
                tied = [v for v, s in scores.items() if s == best]
                chosen = CURRENT[algo] if CURRENT[algo] in tied else tied[0]
                order = list(algo_grid)
                edge = "less" if chosen == order[0] else "more" if chosen == order[-1] else None
            choice[setting, algo] = {"scores": scores, "chosen": chosen, "edge": edge}
    return choice


def extended_exploration(choice: dict[tuple[str, str], dict], values=EXPLORATION) -> dict[str, dict]:
    """The grids of every setting where a choice fell on an edge, grown by EXTENSION on that side for both
    algorithms -> {setting: {algo: {value: fields}}} (settings with no edge choice are left out)."""
    grown = {}
    for (setting, _), c in choice.items():
        if c["edge"]:
            grids = grown.setdefault(setting, {a: dict(v) for a, v in values.items()})
            for algo, (name, fields) in EXTENSION[c["edge"]].items():
                grids[algo] = ({name: fields, **grids[algo]} if c["edge"] == "less" else {**grids[algo], name: fields})
    return grown


def screen(out: str | os.PathLike = "results/exploration", seeds=range(5)) -> tuple[dict, dict, dict]:
    """The whole screen as the rule reads it: the first choice on EXPLORATION, then, in every setting where it fell
    on an edge, the choice again on that setting's grown grids. -> (choice, per-seed differences as
    screen_differences gives them, each setting's values in its grid's order, from less exploration to more; the
    cells still to train: the grown grids' new values); a choice made again on grown grids keeps the first one as
    "first_grid" ({"chosen", "edge"})."""
    choice = choose_exploration(out, seeds)
    first_grid = {k: {"chosen": c["chosen"], "edge": c["edge"]} for k, c in choice.items()}
    grown = extended_exploration(choice)
    diffs = {k: d for s in SCREEN_SETTINGS for k, d in screen_differences(out, seeds, grown.get(s, EXPLORATION)).items()
             if k[0] == s}
    to_train = {}
    for setting, grids in grown.items():
        choice.update({k: c | {"first_grid": first_grid[k]} for k, c in choose_exploration(out, seeds, grids).items()
                       if k[0] == setting})
        first = {f"/{v}" for algo_grid in EXPLORATION.values() for v in algo_grid}
        to_train.update({name: cell for name, cell in exploration_cells(grids).items()
                         if name.startswith(f"{setting}/") and not name.endswith(tuple(first))})
    return choice, diffs, to_train


def format_exploration(choice: dict[tuple[str, str], dict]) -> str:
    """The screen's scores as a markdown table: one row per (setting, algo), the chosen value marked, and, where the
    grids grew, the first grid's choice that grew them."""
    lines = ["| setting | algo | value: mean over low, high of (learner - best constant) | chosen | at an edge "
             "| the first grid's choice |", "|---|---|---|---|---|---|"]
    for (setting, algo), c in choice.items():
        scores = ", ".join(f"{v} {'not run yet' if s is None else f'{s:+.1f}'}" for v, s in c["scores"].items())
        first = c.get("first_grid")
        if first is None:  # a choice on the first grid: it grows the grids if it is at an edge
            grew = (f"{c['chosen']}, at the {c['edge']} edge: the grids grow" if c["edge"] else
                    f"{c['chosen']}: the grids do not grow" if c["chosen"] else "not yet")
        else:
            grew = (f"{first['chosen']}, at the {first['edge']} edge: the grids grew" if first["edge"] else
                    f"{first['chosen']}: the other algorithm's grew them" if first["chosen"] else
                    "not yet: the other algorithm's grew them")
        lines.append(f"| {setting} | {algo} | {scores} | {c['chosen'] or 'not yet'} | {c['edge'] or 'no'} | {grew} |")
    return "\n".join(lines)


def format_screen(choice: dict[tuple[str, str], dict], diffs: dict[tuple[str, str, str, str], dict]) -> str:
    """The screen's summary in markdown: the rule, its choice per (setting, algo), and every cell's per-seed
    (learner - best constant) with its mean and Student-t 95% interval over the seeds."""
    lines = ["# The exploration screen (it only chooses; its runs are never reported as results)", "",
             "Rule (`study.choose_exploration`, committed before the runs): for each setting and algorithm, the value "
             "with the highest mean, over low and high density, of the per-seed mean over the scenes of (learner - "
             "the best constant platoon of the scene); a tie goes to the current value. A choice at the edge of its "
             "grid grows both algorithms' grids of that setting one step on that side (`study.EXTENSION`).", "",
             format_exploration(choice), "",
             "| setting | density | algo | value | seeds | per seed: learner - best constant | mean [t 95%] |",
             "|---|---|---|---|---|---|---|"]
    for (setting, density, algo, value), per_seed in diffs.items():
        values = list(per_seed.values())
        ci = format_interval(t_interval(values)) if values else "n/a"
        shown = ", ".join(f"{k}: {v:+.1f}" for k, v in per_seed.items()) or "not run yet"
        lines.append(f"| {setting} | {density} | {algo} | {value} | {len(values)} | {shown} | {ci} |")
    return "\n".join(lines)
