"""Step 7, the ceiling: the look-ahead planner (`platoon.planner`) on a comparison's scenes, the check of its budget,
and each learner's share of the headroom above the trivial platoons.

The planner takes about a second per decision, a minute or more per episode, so a report never plays it:
`python -m platoon ceiling` does, one episode per job, saving each in `results/ceiling.json` as it finishes
(resumable: run it again to go on), and a report reads what is there and says how many of its scenes that is.

The headroom at a density, on the scenes the planner has played: the planner's return P above the best constant
platoon's C is what looking ahead could add to pressing one button. A learner's share of it, per training seed k,

    share_k = (L_k - C) / (P - C),    L_k: seed k's mean held-out return on the same scenes,

with the Student-t 95% interval over seeds (C and P are the same for every seed). 0: no better than the best
constant platoon; 1: as good as the planner. The planner reads the simulator, the HDVs' future included, which a
deployed platoon cannot: it is an upper reference, not a competitor, and only a lower bound on the best possible
platoon (it searches one AV's action per decision over a finite horizon).

With the safety layers off (a scene's unshielded twin) the planner's bases gain every AV on SLOWER
(`unshielded_budget`): the AVs' slowest target speed is 20 m/s and the default scene's HDVs drive 15-20 m/s, so
without gap keeping only SLOWER slows an AV behind a slower HDV, and a base that holds every AV on it is one the
two others are not (FASTER never presses it, the scripted platoon only by its gap rules). On middle-density
scene 402 the planner with the two bases rear-ends an HDV at step 7 (return -14.6); with SLOWER as a third it
drives the 100 steps (+189.8). On scenes 403 and 404 it still crashes within 8 steps: HDVs slower than 20 m/s
close ahead in both lanes leave an AV that cannot drive slower than 20 m/s nowhere to go, so there the collision
goal of the unshielded platoon is out of reach of these meta-actions, not only of a learner.

The budget check: `PlannerBudget()`'s defaults are the budget, kept only if doubling its horizon changes the mean
return on the screen's scenes (`evaluation.HELD_OUT_SEEDS`, the default scene) by less than `TOLERANCE` at every
density, the change read relative to the mean's size, |mean at twice the horizon - mean| / |mean|; the unshielded
twin's budget gets the same check on the twins of those scenes.
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from platoon.evaluation import HELD_OUT_SEEDS, summarise_episodes
from platoon.learned import best_constant
from platoon.planner import PlannerBudget
from platoon.runs import RunFileError, read_json, write_json
from platoon.scenes import DEFAULT_ENV_CONFIG, DENSITIES, unshielded
from platoon.stats import format_interval, t_interval
from platoon.sweep import Job, Run, play_all

CACHE = Path("results") / "ceiling.json"  # every planner episode played, by scene and budget
# an episode's row as `evaluation.play` writes it: the fields `summarise_episodes` reads
ROW_FIELDS = ("seed", "return", "crashed", "steps", "hdvs_to_pass", "overtakes", "own_lane_to_pass",
              "own_lane_overtakes", "cohesion", "mean_speed", "vetoes", "gap_keeping", "headway_violations")
TOLERANCE = 0.02  # the budget check: |mean return at twice the horizon / mean return - 1| below it


def scene_key(density: str, env_config: dict, budget: PlannerBudget) -> str:
    """The cache's key of a scene and budget: what determines the planner's episodes besides the env seed."""
    return json.dumps({"density": density, "env_config": env_config, "budget": asdict(budget)}, sort_keys=True)


def read_ceiling(path: str | os.PathLike = CACHE) -> dict[str, dict]:
    """The cache -> {scene_key: {str(env seed): the episode's row (`evaluation.play`'s)}} ({} if there is none);
    RunFileError naming the file where it is not that."""
    path = Path(path)
    if not path.exists():
        return {}
    saved = read_json(path)
    number = lambda v: isinstance(v, (int, float)) and np.isfinite(v)  # noqa: E731  (a bool is an int: crashed)
    for key, episodes in saved.items():
        ok = isinstance(episodes, dict) and all(
            isinstance(row, dict) and all(number(row.get(field)) for field in ROW_FIELDS) for row in episodes.values())
        if not ok:
            raise RunFileError(f"{path}: the entry {key[:60]!r} is not episodes by env seed; delete the file to "
                               "have the planner's episodes played again")
    return saved


def planner_summary(cache: dict, density: str, env_config: dict, seeds, budget: PlannerBudget = PlannerBudget()
                    ) -> dict | None:
    """The planner's metrics (`summarise_episodes`) on the seeds among `seeds` it has played, in their order; None
    if it has played none of them."""
    episodes = cache.get(scene_key(density, env_config, budget), {})
    rows = [episodes[str(s)] for s in seeds if str(s) in episodes]
    return summarise_episodes(rows) if rows else None


def play_ceiling(groups: list[tuple[str, dict, PlannerBudget, tuple]], path: str | os.PathLike = CACHE,
                 workers: int | None = None, progress: bool = True) -> int:
    """Play the planner on every (density, env_config, budget, seeds) group's seeds it has not played yet, scene by
    scene across the groups (every group grows evenly), saving each episode as it finishes -> episodes played."""
    path = Path(path)
    cache = read_ceiling(path)
    todo = []
    for i in range(max((len(g[3]) for g in groups), default=0)):
        for density, env_config, budget, seeds in groups:
            key = scene_key(density, env_config, budget)
            if i < len(seeds) and str(seeds[i]) not in cache.get(key, {}) and (key, seeds[i]) not in todo:
                todo.append((key, seeds[i]))
    jobs = [Job("planner", json.loads(key)["density"], json.loads(key)["env_config"], (seed,),
                config=json.loads(key)["budget"]) for key, seed in todo]
    path.parent.mkdir(parents=True, exist_ok=True)
    for (key, seed), rows in zip(todo, play_all(jobs, workers, progress)):
        cache.setdefault(key, {})[str(seed)] = rows[0]
        write_json(path, cache)  # as each episode finishes: a crash or Ctrl-C keeps the finished ones
    return len(todo)


def checked_budgets(budget: PlannerBudget = PlannerBudget()) -> dict[str, tuple[dict, PlannerBudget]]:
    """What the budget check doubles, by safety layers: {"on": (the default scene, `budget`), "off": (its unshielded
    twin, `unshielded_budget`)}."""
    return {"on": (DEFAULT_ENV_CONFIG, budget), "off": (unshielded(DEFAULT_ENV_CONFIG), unshielded_budget(budget))}


def check_groups(budget: PlannerBudget = PlannerBudget(), seeds=HELD_OUT_SEEDS) -> list[tuple]:
    """The budget check's groups for `play_ceiling`: each of `checked_budgets` and its double on the screen's
    scenes (the unshielded one on their unshielded twins)."""
    return [(d, env_config, b, tuple(seeds)) for env_config, one in checked_budgets(budget).values()
            for d in DENSITIES for b in (one, one.doubled())]


def unshielded_budget(budget: PlannerBudget = PlannerBudget()) -> PlannerBudget:
    """The planner's budget on a scene's unshielded twin: `budget` with every AV on SLOWER as one more base."""
    return budget if "SLOWER" in budget.bases else replace(budget, bases=(*budget.bases, "SLOWER"))


def row_groups(runs: list[Run], budget: PlannerBudget = PlannerBudget()) -> list[tuple]:
    """A comparison's planner rows as groups for `play_ceiling`: per density, its runs' scene with the safety
    layers on (at `budget`) and unshielded (at `unshielded_budget`; one group where the scene has no layer), on
    the runs' held-out scenes."""
    groups = []
    for density in DENSITIES:
        env_config = next((r.config.env_config for r in runs if r.config.density == density), None)
        if env_config is None:
            continue
        groups.append((density, env_config, budget, tuple(runs[0].scenes)))
        if unshielded(env_config) is not None:
            groups.append((density, unshielded(env_config), unshielded_budget(budget), tuple(runs[0].scenes)))
    return groups


def budget_check(cache: dict, budget: PlannerBudget = PlannerBudget(), seeds=HELD_OUT_SEEDS) -> list[dict]:
    """Per density, with the safety layers on (at `budget`) and then unshielded (at `unshielded_budget`), the
    planner's mean return at that budget and at twice its horizon on the scenes both have played -> rows {"layers":
    "on" or "off", "density", "scenes", "of", "mean", "doubled", "change", "passes"} (None values before any scene)."""
    rows = []
    for layers, (env_config, one) in checked_budgets(budget).items():
        for density in DENSITIES:
            at, twice = (cache.get(scene_key(density, env_config, b), {}) for b in (one, one.doubled()))
            both = [str(s) for s in seeds if str(s) in at and str(s) in twice]
            row = {"layers": layers, "density": density, "scenes": len(both), "of": len(seeds), "mean": None,
                   "doubled": None, "change": None, "passes": None}
            if both:
                mean, doubled = (float(np.mean([e[s]["return"] for s in both])) for e in (at, twice))
                # relative to the mean's size: a negative mean (an unshielded twin's crashes) that rises reads +
                change = (doubled - mean) / abs(mean) if mean else (np.inf if doubled else 0.0)
                row.update(mean=mean, doubled=doubled, change=change, passes=abs(change) < TOLERANCE)
            rows.append(row)
    return rows


def format_budget_check(rows: list[dict], budget: PlannerBudget = PlannerBudget(), seeds=HELD_OUT_SEEDS) -> str:
    """The budget check's rows (`budget_check`) as a captioned table."""
    lines = [f"The planner's budget check: its mean return at its budget and at twice its horizon on the screen's "
             f"scenes (env seeds {seeds[0]}-{seeds[-1]}, the default scene), with the safety layers on (at {budget}) "
             f"and unshielded (at {unshielded_budget(budget)}), on the scenes both have played; a budget is kept "
             f"where the change, (the mean at twice the horizon - the mean) / |the mean|, is below {TOLERANCE:.0%}",
             "",
             f"| safety layers | density | scenes | horizon {budget.horizon} | horizon {budget.doubled().horizon} | "
             f"change | below {TOLERANCE:.0%} |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["scenes"]:
            lines.append(f"| {r['layers']} | {r['density']} | {r['scenes']} of {r['of']} | {r['mean']:.1f} | "
                         f"{r['doubled']:.1f} | {r['change']:+.1%} | {'yes' if r['passes'] else 'no'} |")
        else:
            lines.append(f"| {r['layers']} | {r['density']} | 0 of {r['of']} | | | | not checked yet |")
    return "\n".join(lines)


def on_seeds(evaluation: dict, seeds) -> np.ndarray:
    """An evaluation's per-episode returns on `seeds` (a subset of its own), in that order."""
    where = {int(s): i for i, s in enumerate(evaluation["seeds"])}
    return np.array([evaluation["returns"][where[int(s)]] for s in seeds])


def headroom(learner: list[dict], planner: dict, constant: dict) -> tuple[float, float, float] | None:
    """A learner's share of the headroom (the module docstring) from its seeds' held-out evaluations, the
    planner's and the best constant platoon's, on the scenes the planner has played -> (mean, low, high) over
    seeds; None where the planner is not above the constant platoon (no headroom to share)."""
    seeds = planner["seeds"]
    c, p = on_seeds(constant, seeds).mean(), float(np.mean(planner["returns"]))
    if p - c <= 0:
        return None
    # share_k = (L_k - C) / (P - C)
    return t_interval([(on_seeds(e, seeds).mean() - c) / (p - c) for e in learner])


def format_ceiling(learners: dict[str, list[dict]], refs: dict[str, dict], planners: dict[str, dict | None],
                   unshielded: dict[str, dict | None], scenes: int) -> str:
    """The ceiling per density: the planner with the safety layers on and unshielded, how far above the best
    constant platoon and the scripted platoon it gets on the scenes it has played (scene by scene), and each
    learner's share of that headroom. `learners`: {"<density> / <name>": its seeds' held-out evaluations};
    `planners`, `unshielded`: {density: `planner_summary`}; `scenes`: how many the report holds out."""
    lines = ["| density | scenes played | planner | unshielded | collision rate (unshielded) | - best constant | "
             "- scripted | learner: share of the headroom [95% CI over seeds] |", "|" + "---|" * 8]
    for density in DENSITIES:
        planner, policies = planners.get(density), refs.get(density)
        if not policies:
            continue
        if planner is None:
            lines.append(f"| {density} | 0 of {scenes} | | | | | | `python -m platoon ceiling` plays them |")
            continue
        seeds, best = planner["seeds"], best_constant(policies)
        above_best = planner["mean_return"] - on_seeds(policies[best], seeds).mean()
        above_scripted = planner["mean_return"] - on_seeds(policies["scripted"], seeds).mean()
        off = unshielded.get(density)
        off_text = (f"{off['mean_return']:.1f} ({off['episodes']} scenes)", f"{planner['collision_rate']:.2f} "
                    f"({off['collision_rate']:.2f})") if off else ("", f"{planner['collision_rate']:.2f}")
        shares = []
        for name, evals in learners.items():
            if name.startswith(f"{density} / "):
                share = headroom(evals, planner, policies[best])
                shares.append(f"{name.split(' / ')[1]} {'no headroom' if share is None else format_interval(share, 2)}")
        lines.append(f"| {density} | {len(seeds)} of {scenes} | {planner['mean_return']:.1f} | {off_text[0]} | "
                     f"{off_text[1]} | {above_best:+.1f} ({best}) | {above_scripted:+.1f} | "
                     f"{'; '.join(shares)} |")
    return "\n".join(lines)
