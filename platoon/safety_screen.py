"""Step 6, the safety screen: does the shield teach (step 5c), and does NoisyNet's noise do anything at all?

The default platoon drives inside two safety layers that its learner never feels (step 5c): with the layers off
the learned networks crash in most dense episodes. This screen tries the shield-aware options of `platoon.shield`
and, on the shield it chooses, the exploration below today's, down to none. Training seeds 0-4 (`SEEDS`), the
screen's scenes 200-219 (`evaluation.HELD_OUT_SEEDS`), all three densities, both algorithms with equal grids; every
run is evaluated with the layers on and unshielded (`sweep.complete(..., shields=True)`). Every cell spells out the
fields it tries, so the screen stays what it was when the defaults change.

Stage 1, the shield (`SHIELD`, at the exploration the last screen chose): "layers" (today's: the layers correct,
nothing teaches), "teach" (the proposed action stored, a penalty of 10 per veto and 1 per gap-keeping AV-step) and
"teach-curriculum" (also the last 50 of the 200 episodes unshielded). One choice for both algorithms: the default
is one setting. Stage 2, the exploration (`EXPLORATION`, on stage 1's choice): NoisyNet-MADQN's σ0 in 0, 0.02,
0.05 and MADQN's ε floor in 0, 0.05, 0.1; a choice per algorithm. σ0 = 0 is the same noisy network without noise,
acting greedily on μ: the control that says whether the noise itself does anything (ε floor 0 is MADQN's
counterpart).

The rule (`choose`, committed before the first run): per option, the mean over its runs (densities, seeds and,
in stage 1, both algorithms) of (1) the unshielded collision rate on the scenes, (2) learner - the best constant
platoon of the scene and (3) learner - the teacher (the scripted platoon), both with the layers on. First the
collision rate: the options within `COLLISION_TOLERANCE` of the lowest are eligible; of those, the one with the
highest (2), ties to the earlier option (today's first). (3) ranks the options as (2) does, since both subtract a
score fixed per scene; it is printed for the reader. Where the interval over seeds of σ0 = 0's difference to the
chosen σ0 contains 0 (`noise_control`), the noise-free network is a third learner of the confirmation. The screen
chooses; it reports nothing (its runs and scenes are never a result).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from platoon.evaluation import HELD_OUT_SEEDS
from platoon.learned import best_constant, references
from platoon.scenes import DENSITIES
from platoon.settings import NO_TEACHING, PRESETS, merge
from platoon.stats import format_interval, t_interval
from platoon.sweep import read_eval

OUT = Path("results/safety-screen")
SEEDS = range(5)
SCENES = HELD_OUT_SEEDS
ALGOS = ("noisynet", "madqn")
EPISODES = 200  # training episodes of every run (the curriculum's 50 unshielded ones are its last quarter)
OFF = NO_TEACHING  # the shield's fields, none teaching
SHIELD = {  # stage 1: option -> TrainConfig fields, today's first
    "layers": OFF,
    "teach": {**OFF, "store_proposed": True, "veto_penalty": 10.0, "gap_keeping_penalty": 1.0},
    "teach-curriculum": {**OFF, "store_proposed": True, "veto_penalty": 10.0, "gap_keeping_penalty": 1.0,
                         "unshielded_episodes": 50},
}
EXPLORATION = {  # stage 2: algo -> {value: TrainConfig fields}, today's (the last screen's choice) first
    "noisynet": {"sigma0-0.05": {"sigma0": 0.05}, "sigma0-0.02": {"sigma0": 0.02}, "sigma0-0": {"sigma0": 0.0}},
    "madqn": {"eps-0.1": {"eps_end": 0.1, "eps_decay_episodes": 100}, "eps-0.05": {"eps_end": 0.05,
              "eps_decay_episodes": 100}, "eps-0": {"eps_end": 0.0, "eps_decay_episodes": 100}},
}
CURRENT = {algo: next(iter(values)) for algo, values in EXPLORATION.items()}  # stage 1 explores as today
COLLISION_TOLERANCE = 0.05  # unshielded collision rate within this of the lowest: as safe, return decides
METRICS = ("collision", "vs_constant", "vs_teacher")


def cell_name(density: str, algo: str, shield: str, value: str) -> str:
    return f"{density}/{algo}/{shield}/{value}"


def cells(shields=SHIELD, values: dict[str, list[str]] | None = None) -> dict[str, dict]:
    """The screen's cells, `<density>/<algo>/<shield>/<exploration value>` -> TrainConfig fields on the default
    preset: every shield option at today's exploration (stage 1), or with `values` {algo: [values]} those. Every
    field the screen chooses (`chosen_fields`) is spelled out, so its runs resume when training's defaults change."""
    values = values or {algo: [CURRENT[algo]] for algo in ALGOS}
    today = {k: v for a in ALGOS for k, v in EXPLORATION[a][CURRENT[a]].items()}  # both algorithms' fields held
    return {cell_name(d, a, s, v): merge(PRESETS["default"], {"density": d, "algo": a, "episodes": EPISODES,
                                                               **today, **shields[s], **EXPLORATION[a][v]})
            for d in DENSITIES for a in ALGOS for s in shields for v in values[a]}


def seed_metrics(out: str | os.PathLike, names, refs: dict) -> dict[str, dict[int, dict]]:
    """{cell: {seed: {"collision": unshielded collision rate, "vs_constant", "vs_teacher": the means over the
    scenes of learner - the best constant / the scripted platoon, layers on}}} for the runs finished on disk."""
    metrics = {}
    for name in names:
        policies = refs[name.split("/")[0]]  # its density's reference platoons
        constant, teacher = policies[best_constant(policies)]["mean_return"], policies["scripted"]["mean_return"]
        for folder in sorted((Path(out) / name).glob("seed*")):
            if (folder / "final_eval.json").exists() and "unshielded" in read_eval(folder / "final_eval.json"):
                final = read_eval(folder / "final_eval.json")
                metrics.setdefault(name, {})[int(folder.name[4:])] = {
                    "collision": final["unshielded"]["collision_rate"],
                    "vs_constant": final["mean_return"] - constant, "vs_teacher": final["mean_return"] - teacher}
    return metrics


def choose(options: dict[str, list[str]], metrics: dict, seeds=SEEDS) -> dict:
    """The rule of the module docstring. `options`: {option: the cells it pools}, in grid order, today's first.
    -> {"scores": {option: {metric: mean} or None while a run is missing}, "runs": {option: (finished, of)},
    "eligible": [options] or None, "chosen": option or None}."""
    seeds, scores, done = list(seeds), {}, {}
    for option, names in options.items():
        runs = [metrics.get(n, {}) for n in names]
        done[option] = (sum(len(set(seeds) & set(r)) for r in runs), len(runs) * len(seeds))
        scores[option] = ({k: float(np.mean([r[s][k] for r in runs for s in seeds])) for k in METRICS}
                          if all(set(seeds) <= set(r) for r in runs) else None)
    if any(s is None for s in scores.values()):
        return {"scores": scores, "runs": done, "eligible": None, "chosen": None}
    lowest = min(s["collision"] for s in scores.values())
    eligible = [o for o, s in scores.items() if s["collision"] <= lowest + COLLISION_TOLERANCE]
    best = max(scores[o]["vs_constant"] for o in eligible)
    return {"scores": scores, "runs": done, "eligible": eligible,
            "chosen": next(o for o in eligible if scores[o]["vs_constant"] >= best - 1e-9)}


def noise_control(metrics: dict, shield: str, chosen: str, seeds=SEEDS) -> dict | None:
    """σ0 = 0 against the chosen σ0 (against the best other σ0 when 0 is the choice): per seed the mean over the
    densities of the difference in return (layers on), its Student-t 95% interval over seeds, and whether the
    interval contains 0 (the noise-free network then joins the confirmation). None while a run is missing."""
    other = chosen if chosen != "sigma0-0" else None
    if other is None:  # the best noisy value, by the same rule's return
        rest = {v: [cell_name(d, "noisynet", shield, v) for d in DENSITIES] for v in EXPLORATION["noisynet"]
                if v != "sigma0-0"}
        other = max(rest, key=lambda v: choose({v: rest[v]}, metrics, seeds)["scores"][v]["vs_constant"])
    try:
        diffs = [float(np.mean([metrics[cell_name(d, "noisynet", shield, "sigma0-0")][s]["vs_constant"]
                                - metrics[cell_name(d, "noisynet", shield, other)][s]["vs_constant"]
                                for d in DENSITIES])) for s in seeds]
    except KeyError:
        return None
    low, high = t_interval(diffs)[1:]
    return {"against": other, "per_seed": diffs, "interval": (low, high), "third_learner": low <= 0 <= high}


def screen(out: str | os.PathLike = OUT, seeds=SEEDS, workers: int | None = None, progress: bool = False) -> dict:
    """The screen as the rule reads the runs on disk (the reference platoons of its scenes computed and cached in
    `<out>/references.json` first) -> {"shield": stage 1's choice, "exploration": {algo: stage 2's choice},
    "noise": noise_control, "metrics": seed_metrics, "refs", "to_train": stage 2's cells once stage 1 has chosen}."""
    refs = references({d: cells()[cell_name(d, "noisynet", "layers", CURRENT["noisynet"])] for d in DENSITIES}, out,
                      SCENES, workers, progress)  # the scene of each density's cells
    names = list(cells()) + list(cells(values={a: list(EXPLORATION[a]) for a in ALGOS}))
    metrics = seed_metrics(out, dict.fromkeys(names), refs)
    stage1 = choose({s: [cell_name(d, a, s, CURRENT[a]) for d in DENSITIES for a in ALGOS] for s in SHIELD},
                    metrics, seeds)
    result = {"shield": stage1, "exploration": {}, "noise": None, "metrics": metrics, "refs": refs, "to_train": {}}
    if stage1["chosen"] is not None:
        chosen = stage1["chosen"]
        result["to_train"] = cells({chosen: SHIELD[chosen]}, {a: list(EXPLORATION[a])[1:] for a in ALGOS})
        result["exploration"] = {a: choose({v: [cell_name(d, a, chosen, v) for d in DENSITIES]
                                            for v in EXPLORATION[a]}, metrics, seeds) for a in ALGOS}
        picked = result["exploration"]["noisynet"]["chosen"]
        result["noise"] = noise_control(metrics, chosen, picked, seeds) if picked else None
    return result


def chosen_fields(result: dict) -> dict:
    """The TrainConfig fields the finished screen chose, stage 1's shield and each algorithm's stage-2 exploration
    (they set different fields), or today's ("layers" at `CURRENT`) while it has not chosen: training's defaults."""
    picks = {a: result["exploration"].get(a, {}).get("chosen") for a in ALGOS}
    shield = result["shield"]["chosen"]
    if shield is None or None in picks.values():
        shield, picks = "layers", CURRENT
    return {**SHIELD[shield], **{k: v for a in ALGOS for k, v in EXPLORATION[a][picks[a]].items()}}


def frontier(result: dict) -> dict[str, dict]:
    """Per density, over the screen's finished cells: the lowest unshielded collision rate reached (mean over seeds),
    its cell, and what it cost in return against today's cell of its algorithm ("layers" at today's exploration)."""
    rows, metrics = {}, result["metrics"]
    mean = lambda name, k: float(np.mean([m[k] for m in metrics[name].values()]))  # noqa: E731
    for d in DENSITIES:
        mine = [n for n in metrics if n.startswith(f"{d}/")]
        if not mine:
            continue
        safest = min(mine, key=lambda n: (mean(n, "collision"), -mean(n, "vs_constant")))
        algo = safest.split("/")[1]
        today = cell_name(d, algo, "layers", CURRENT[algo])
        rows[d] = {"cell": safest, "collision": mean(safest, "collision"), "vs_constant": mean(safest, "vs_constant"),
                   "today_collision": mean(today, "collision") if today in metrics else None,
                   "cost": mean(today, "vs_constant") - mean(safest, "vs_constant") if today in metrics else None}
    return rows


def format_screen(result: dict, seeds=SEEDS) -> str:
    """The screen's summary in markdown: the rule, each stage's scores and choice, the noise control, the frontier,
    and every cell's per-density means with Student-t 95% intervals over the seeds."""
    def stage(title: str, choice: dict) -> list[str]:
        lines = [f"**{title}**", "", "| option | unshielded collision rate | learner - best constant | learner - "
                 "teacher | eligible | chosen |", "|---|---|---|---|---|---|"]
        for option, s in choice["scores"].items():
            finished, of = choice["runs"][option]
            shown = [f"not scored yet: {finished} of {of} runs"] * 3 if s is None else [
                f"{s['collision']:.3f}", f"{s['vs_constant']:+.1f}", f"{s['vs_teacher']:+.1f}"]
            eligible = "" if choice["eligible"] is None else "yes" if option in choice["eligible"] else "no"
            mark = "**yes**" if option == choice["chosen"] else ""
            lines.append(f"| {option} | {' | '.join(shown)} | {eligible} | {mark} |")
        return lines + [""]

    lines = ["# The safety screen (it only chooses; its runs and scenes are never reported as results)", "",
             f"Training seeds {min(seeds)}-{max(seeds)}, scenes {SCENES[0]}-{SCENES[-1]}, every density, both "
             "algorithms. The rule (`safety_screen.choose`, committed before the first run): per option, the mean "
             "over its runs of the unshielded collision rate; the options within "
             f"{COLLISION_TOLERANCE} of the lowest are eligible; of those, the highest mean of learner - the best "
             "constant platoon (layers on); ties to the earlier option. Learner - teacher ranks the options the "
             "same way (both subtract a score fixed per scene).", ""]
    lines += stage("Stage 1, the shield (both algorithms, today's exploration)", result["shield"])
    for algo, choice in result["exploration"].items():
        lines += stage(f"Stage 2, {algo}'s exploration on {result['shield']['chosen']}", choice)
    noise = result["noise"]
    if noise is not None:
        low, high = noise["interval"]
        lines += [f"**The noise control**: σ0 = 0 - {noise['against']}, per seed the mean over densities of the "
                  f"difference in return: {', '.join(f'{d:+.1f}' for d in noise['per_seed'])}; t 95% "
                  f"[{low:+.1f}, {high:+.1f}]: "
                  + ("it contains 0, so the noise-free network is a third learner of the confirmation." if
                     noise["third_learner"] else "it excludes 0."), ""]
    lines += ["**The frontier**: per density, the lowest unshielded collision rate any cell reached (mean over "
              "seeds), and what it cost in return (layers on) against today's cell of its algorithm.", "",
              "| density | safest cell | its collision rate | today's | learner - best constant | cost in return |",
              "|---|---|---|---|---|---|"]
    for d, row in frontier(result).items():
        today = "n/a" if row["today_collision"] is None else f"{row['today_collision']:.3f}"
        cost = "n/a" if row["cost"] is None else f"{row['cost']:+.1f}"
        lines.append(f"| {d} | {row['cell']} | {row['collision']:.3f} | {today} | {row['vs_constant']:+.1f} | {cost} |")
    lines += ["", "| cell | seeds | unshielded collision rate | learner - best constant [t 95%] | learner - teacher "
              "[t 95%] |", "|---|---|---|---|---|"]
    for name, per_seed in result["metrics"].items():
        column = lambda k: [m[k] for m in per_seed.values()]  # noqa: E731
        ci = lambda k: format_interval(t_interval(column(k)))  # noqa: E731
        lines.append(f"| {name} | {len(per_seed)} | {np.mean(column('collision')):.3f} | {ci('vs_constant')} | "
                     f"{ci('vs_teacher')} |")
    return "\n".join(lines)
