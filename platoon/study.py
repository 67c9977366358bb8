"""Step 6: what makes a platoon learn to overtake: the study's cells, their summaries, and the choice among them.

A *cell* is a named dict of `TrainConfig` fields (`platoon.study_cells`); `grid` spreads cells over densities and
algorithms, the sweep runner (`platoon.sweep`) trains every cell for every seed, and this module reads the finished
runs: `summarise` (median and bootstrap CI per metric, a screen's summary), `budget` (what fewer episodes would
have given), the first choice (`TARGET`, `choose`) and the learner target with the frontier of the cells that miss
it (`LearnerTarget`, `target_check`, `frontier`). A screen only chooses; its runs are never reported as results.
"""
from __future__ import annotations

import csv
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.stats import bootstrap

from platoon.evaluation import LABELS
from platoon.learned import best_constant
from platoon.runs import EVAL_FIELDS
from platoon.scenes import DENSITIES
from platoon.stats import t_interval
from platoon.sweep import Run, final_eval, is_done

# The metrics of a screen's summary, in its columns' order
SUMMARY_METRICS = ("collision_rate", "overtake_rate", "mean_overtakes", "own_lane_overtake_rate",
                   "mean_own_lane_overtakes", "cohesion", "mean_speed", "mean_return")


def grid(cells: dict[str, dict], densities=("low",), algos=("noisynet",)) -> dict[str, dict]:
    """Every cell at every density with every algorithm (a cell that names its algo: with that one only), named
    `<density>-<algo>-<cell>`."""
    return {f"{d}-{a}-{name}": {**values, "density": d, "algo": a}
            for name, values in cells.items() for d in densities for a in ([values["algo"]] if "algo" in values
                                                                             else algos)}


def whole_study(cells: dict[str, dict], out: str | os.PathLike, algos=("noisynet",)) -> dict[str, dict]:
    """The whole study's grid: every cell at low density (the screen's), and at every other density where the cell
    has a run folder in `out` (the finalists at high density, a probe there)."""
    return {name: values for name, values in grid(cells, tuple(DENSITIES), algos).items()
            if values["density"] == "low" or (Path(out) / name).is_dir()}


def seeds_on_disk(cells: dict[str, dict], out: str | os.PathLike) -> list[int]:
    """Every training seed with a run folder (`<out>/<cell>/seed<k>/`) of any of the cells, in order."""
    found = {int(p.name[4:]) for name in cells for p in (Path(out) / name).glob("seed*") if p.name[4:].isdigit()}
    return sorted(found)


def summarise(runs: list[Run]) -> list[dict]:
    """Per cell, over its finished seeds: median and 95% percentile-bootstrap CI of each metric, wall time."""
    rows = []
    for cell in dict.fromkeys(r.cell for r in runs):
        finals = [final_eval(r) for r in runs if r.cell == cell and is_done(r)]
        config = next(r.config for r in runs if r.cell == cell)
        row = {"cell": cell, "seeds": len(finals), "episodes": config.episodes,
               "deviations": sum(k != "reward" for k in config.env_config) + len(config.env_config.get("reward", {}))}
        for metric in SUMMARY_METRICS:
            values = np.array([f[metric] for f in finals], dtype=float)
            row[metric] = float(np.median(values)) if len(values) else float("nan")
            if len(values) > 1 and np.ptp(values) > 0:
                ci = bootstrap((values,), np.median, method="percentile", random_state=0).confidence_interval
                row[f"{metric}_ci"] = (float(ci.low), float(ci.high))
            else:
                row[f"{metric}_ci"] = (row[metric], row[metric])
        row["wall_s"] = float(np.median([f["train_wall_s"] for f in finals])) if finals else float("nan")
        rows.append(row)
    return rows


def format_summary(rows: list[dict]) -> str:
    """The summary as a markdown table: median [95% CI] per metric."""
    head = "| cell | seeds | " + " | ".join(LABELS.get(m, m) for m in SUMMARY_METRICS) + " | wall s per run |"
    lines = [head, "|" + "---|" * (len(SUMMARY_METRICS) + 3)]
    for r in rows:
        if not r["seeds"]:
            lines.append(f"| {r['cell']} | 0 | " + " | ".join("not run yet" for _ in SUMMARY_METRICS) + " | |")
            continue
        cells = [f"{r[m]:.2f} [{r[m + '_ci'][0]:.2f}, {r[m + '_ci'][1]:.2f}]" if m != "mean_return"
                 else f"{r[m]:.0f} [{r[m + '_ci'][0]:.0f}, {r[m + '_ci'][1]:.0f}]" for m in SUMMARY_METRICS]
        lines.append(f"| {r['cell']} | {r['seeds']} | " + " | ".join(cells) + f" | {r['wall_s']:.0f} |")
    return "\n".join(lines)


def budget(runs: list[Run], budgets=(200, 400, 600), window: int = 40) -> list[dict]:
    """What a shorter training budget would have given, read off the periodic greedy evaluations (evals.csv, on
    `eval_seeds`, not the held-out seeds): per cell and budget B, the median over seeds of each run's mean over its
    evaluations at episodes B - window < e <= B. A budget beyond a run's episodes is skipped."""
    logged = [m for m in SUMMARY_METRICS if m in EVAL_FIELDS]  # evals.csv has no own-lane counts
    rows = []
    for cell in dict.fromkeys(r.cell for r in runs):
        done = [r for r in runs if r.cell == cell and is_done(r)]
        done = [r for r in done if (r.folder / "evals.csv").exists()]  # SB3's runs have no periodic evaluations
        for b in budgets:
            per_seed = []
            for run in done:
                with open(run.folder / "evals.csv", newline="") as f:
                    window_rows = [e for e in csv.DictReader(f) if b - window < int(e["episode"]) <= b]
                if window_rows and b <= run.config.episodes:
                    per_seed.append({m: np.mean([float(e[m]) for e in window_rows]) for m in logged})
            if per_seed:
                rows.append({"cell": cell, "budget": b, "seeds": len(per_seed)}
                            | {m: float(np.median([p[m] for p in per_seed])) for m in logged})
    return rows


def format_budget(rows: list[dict]) -> str:
    logged = [m for m in SUMMARY_METRICS if m in EVAL_FIELDS]
    lines = ["| cell | episodes | seeds | " + " | ".join(LABELS.get(m, m) for m in logged) + " |",
             "|" + "---|" * (len(logged) + 3)]
    for r in rows:
        lines.append(f"| {r['cell']} | {r['budget']} | {r['seeds']} | " + " | ".join(
            f"{r[m]:.2f}" if m != "mean_return" else f"{r[m]:.0f}" for m in logged) + " |")
    return "\n".join(lines)


def format_references(refs: dict[str, dict]) -> str:
    """The reference policies' held-out metrics per cell, as a markdown table; the best constant platoon marked."""
    lines = ["| cell | policy | " + " | ".join(LABELS.get(m, m) for m in SUMMARY_METRICS) + " |",
             "|" + "---|" * (len(SUMMARY_METRICS) + 2)]
    for cell, policies in refs.items():
        best = best_constant(policies)
        for policy, m in policies.items():
            lines.append(f"| {cell} | {policy}{' (best constant)' if policy == best else ''} | " + " | ".join(
                f"{m[k]:.2f}" if k != "mean_return" else f"{m[k]:.0f}" for k in SUMMARY_METRICS) + " |")
    return "\n".join(lines)


# The first choice's target, and its rule, stated before the study's results: the cheapest cell (fewest training
# episodes, then fewest departures from the paper's scene) whose medians over seeds meet every target; if none does,
# the cell that meets the most targets, then the smallest total shortfall, then the cheaper cell.
TARGET = {"collision_rate": ("<=", 0.10), "overtake_rate": (">=", 0.6), "cohesion": (">=", 0.5)}


def shortfalls(row: dict, target: dict = TARGET) -> dict[str, float]:
    """How far each median misses its target (0 where it is met)."""
    return {k: max(0.0, (row[k] - bound) if op == "<=" else (bound - row[k])) for k, (op, bound) in target.items()}


def choose(rows: list[dict], target: dict = TARGET) -> tuple[dict, bool]:
    """The chosen cell's summary row by the rule above, and whether it meets the target."""
    if not rows:
        raise ValueError("no finished cells to choose from")
    met = [r for r in rows if not any(shortfalls(r, target).values())]
    if met:
        return min(met, key=lambda r: (r["episodes"], r["deviations"])), True
    best = min(rows, key=lambda r: (sum(v > 0 for v in shortfalls(r, target).values()),
                                    round(sum(shortfalls(r, target).values()), 9), r["episodes"], r["deviations"]))
    return best, False


# ----- the learner target, and the frontier of the cells that miss it ---------------------------------
@dataclass(frozen=True)
class LearnerTarget:
    """The learner target, stated before the second screen: medians over training seeds of the held-out
    evaluation, at low and high density."""

    over_best_constant: float = 30.0
    """return - the best constant platoon's return, at least, with the Student-t 95% interval of the mean above 0"""
    collision_rate: float = 0.05
    """at most, judged with the safety layers off (the evaluation's unshielded twin, where it has one)"""
    own_lane_overtake_rate: tuple[tuple[str, float], ...] = (("low", 0.5), ("high", 0.3))
    """at least, per density; the target sets none at middle density"""
    cohesion: float = 0.5
    """at least"""
    of_scripted: float = 0.85
    """return / the scripted platoon's return, at least (and the return above the two-phase plan's)"""
    train_wall_s: float = 900.0
    """the slowest run's training time in seconds, at most (15 min on one core)"""


CLAUSES = ("return - best constant", "collision rate", "own-lane overtake rate", "cohesion", "return / scripted",
           "return - two-phase plan", "slowest run s")


def target_check(evals: list[dict], policies: dict[str, dict], density: str,
                 target: LearnerTarget = LearnerTarget()) -> dict[str, tuple[float, bool | None]]:
    """The learner target for one cell: its runs' held-out evaluations (final_eval.json, one per training seed)
    against its scene's reference platoons -> {clause: (value, met)}, in the order of CLAUSES; met is None where
    the target sets no bound (the own-lane overtake rate at middle density)."""
    median = lambda key: float(np.median([e[key] for e in evals]))  # noqa: E731
    returns = np.array([e["mean_return"] for e in evals], dtype=float)
    ret, constant = float(np.median(returns)), policies[best_constant(policies)]["mean_return"]
    ci_low = t_interval(returns - constant)[1]  # nan with one seed: not met
    lane = dict(target.own_lane_overtake_rate).get(density)
    # judged without the safety layers where the evaluation has its unshielded twin (`complete(shields=True)`)
    collisions = float(np.median([e.get("unshielded", e)["collision_rate"] for e in evals]))
    wall = max(e["train_wall_s"] for e in evals)
    return {"return - best constant": (ret - constant, ret - constant >= target.over_best_constant and ci_low > 0),
            "collision rate": (collisions, collisions <= target.collision_rate),
            "own-lane overtake rate": (median("own_lane_overtake_rate"),
                                       None if lane is None else median("own_lane_overtake_rate") >= lane),
            "cohesion": (median("cohesion"), median("cohesion") >= target.cohesion),
            "return / scripted": (ret / policies["scripted"]["mean_return"],
                                  ret >= target.of_scripted * policies["scripted"]["mean_return"]),
            "return - two-phase plan": (ret - policies["two-phase"]["mean_return"],
                                        ret > policies["two-phase"]["mean_return"]),
            "slowest run s": (wall, wall <= target.train_wall_s)}


def format_target_check(checks: dict[str, dict], target: LearnerTarget = LearnerTarget()) -> str:
    """{name: (seeds, target_check)} -> a markdown table, one row per name, each clause's value and yes/no."""
    lanes = ", ".join(f"{b} {d}" for d, b in target.own_lane_overtake_rate)
    bounds = (f">= +{target.over_best_constant:.0f}, CI > 0", f"<= {target.collision_rate}", f">= {lanes}",
              f">= {target.cohesion}", f">= {target.of_scripted}", "> 0", f"<= {target.train_wall_s:.0f}")
    lines = ["| cell | seeds | " + " | ".join(f"{c} ({b})" for c, b in zip(CLAUSES, bounds)) + " | clauses met |",
             "|" + "---|" * (len(CLAUSES) + 3)]
    formats = ("{:+.1f}", "{:.2f}", "{:.2f}", "{:.2f}", "{:.2f}", "{:+.1f}", "{:.0f}")
    for name, (seeds, check) in checks.items():
        cells = [fmt.format(check[c][0]) + ("" if check[c][1] is None else " yes" if check[c][1] else " no")
                 for c, fmt in zip(CLAUSES, formats)]
        met = [v[1] for v in check.values() if v[1] is not None]
        lines.append(f"| {name} | {seeds} | " + " | ".join(cells) + f" | {sum(met)} of {len(met)} |")
    return "\n".join(lines)


def frontier(runs: list[Run], refs: dict[str, dict]) -> dict[str, tuple[int, dict]]:
    """The learner target for every finished cell with reference platoons -> {cell: (seeds, target_check)}, the
    cells that meet the most clauses first, then by return over the best constant platoon."""
    checks = {}
    for cell in dict.fromkeys(r.cell for r in runs):
        group = [r for r in runs if r.cell == cell and is_done(r)]
        if group and cell in refs:
            checks[cell] = (len(group), target_check([final_eval(r) for r in group], refs[cell],
                                                     group[0].config.density))
    met = lambda check: sum(bool(v[1]) for v in check.values())  # noqa: E731
    return dict(sorted(checks.items(), key=lambda kv: (-met(kv[1][1]), -kv[1][1]["return - best constant"][0])))


def pareto(checks: dict[str, tuple[int, dict]]) -> list[str]:
    """The cells no other cell beats on both cohesion and return - best constant (at least as good on both, better
    on one), by cohesion."""
    point = {c: (check["cohesion"][0], check["return - best constant"][0]) for c, (_, check) in checks.items()}
    beaten = lambda a, b: b[0] >= a[0] and b[1] >= a[1] and b != a  # noqa: E731
    return sorted((c for c in point if not any(beaten(point[c], point[o]) for o in point)), key=lambda c: point[c])

