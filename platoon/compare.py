"""Step 7: the three-density comparison of NoisyNet-MADQN with plain MADQN (paper §4: Table 2, Fig. 4, Fig. 5).

The paper trains both algorithms at the low, middle and high density of its Table 1 for 200 episodes with 2 seeds,
and reports the training reward averaged over five 40-episode intervals (Table 2), evaluation curves (Fig. 4) and
snapshots of the platoon overtaking (Fig. 5). Here every (density, algo) is a cell of step 6's sweep runner, run
for several seeds into `<out>/<density>/<algo>/seed<k>/`, and this module turns the runs on disk into the report:

    table2.md        Table 2: the return per interval, mean [95% CI] over seeds, beside the paper's own values; once
                     for the training episodes and once for the greedy evaluations during training
    metrics.md       the held-out evaluation of every run (return, collision, passes in any lane and own-lane
                     overtakes, cohesion, speed, headway, the safety layers' interventions) beside the reference
                     platoons in the same scene: the scripted platoon, random actions, each constant platoon, and
                     the runs' untrained and pre-trained (DQfD, imitation alone) networks; then what the safety
                     layers do: every policy with the layers on and unshielded (both off) on the same scenes
    verdict.md       per density and algorithm: has it learned (the learned test of step 6: above the best
                     constant platoon and its start, the better of its untrained and pre-trained networks, scene-
                     paired, Student-t intervals over seeds above 0), imitated or neither? Then NoisyNet-MADQN vs
                     MADQN: the difference of means with Welch's t interval, rliable's interquartile mean (IQM)
                     with stratified-bootstrap CIs, and the probability of improvement P(NoisyNet-MADQN > MADQN)
                     [Agarwal et al., NeurIPS 2021], and whether that compares two learners; both end with the
                     ceiling (`platoon.ceiling`): the look-ahead planner, shielded and unshielded, on the scenes it
                     has played, and each learner's share of the headroom above the best constant platoon
    eval_curves.png  Fig. 4: the greedy evaluation return during training, mean and 95% CI band over seeds
    metrics.png      the held-out metrics per density, learners beside the reference policies
    overtaking_<density>.png / .gif   Fig. 5: the best NoisyNet-MADQN seed's greedy platoon (most own-lane
                     overtakes) on the held-out env seed where it passes the most HDVs

Table 2 gets a reference row: the best constant platoon (by held-out return) driven on the same training
episodes' env seeds, so the paper's own metric can be read against a platoon that presses one button. The tables
and verdicts are `platoon.tables`', the figures `platoon.figures`'; the statistics `platoon.stats`'.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

from platoon.ceiling import (CACHE, budget_check, format_budget_check, format_ceiling, planner_summary, read_ceiling,
                             unshielded_budget)
from platoon.evaluation import HELD_OUT_SEEDS
from platoon.goals import format_goals, goal_row
from platoon.figures import best_run, plot_eval_curves, plot_metrics, render_key, render_overtaking
from platoon.learned import references
from platoon.madqn import ALGOS
from platoon.scenes import DENSITIES, unshielded
from platoon.settings import PRESETS, merge
from platoon.stats import format_interval
from platoon.sweep import Run, complete, is_done, plan
from platoon.tables import (ALGO_NAMES, LEARNERS, contributions, final_evals, finished, format_contributions,
                            format_cost, format_learned_tests, format_metrics, format_shields, format_table2,
                            format_target, format_verdicts, learned_tests, scene_range, training_references, verdicts)

# The confirmations: training seeds and held-out scenes that no screen and no choice has used (the screens and the
# earlier comparisons trained seeds 0-4 and were read on scenes 200-219). A setting's comparison is its
# confirmation once the screens have chosen its values; the earlier comparisons are its record. The first
# confirmation (the paper setting's, and the default's before the safety screen chose) trained seeds 5-12 on
# scenes 300-349; the default's after the safety screen, seeds 13-20 on scenes 400-449.
CONFIRMATION_SEEDS = range(5, 13)
CONFIRMATION_SCENES = tuple(range(300, 350))
SAFETY_CONFIRMATION_SEEDS = range(13, 21)
SAFETY_CONFIRMATION_SCENES = tuple(range(400, 450))
RECORD_SEEDS = range(5)


class Plan(NamedTuple):
    """What a preset's comparison trains and reads: its training seeds, held-out scenes and learners."""
    seeds: range
    scenes: tuple
    learners: tuple = ALGOS


PLANS = {
    # the noise-free network is a third learner where the safety screen could not tell σ0 = 0 from the chosen σ0
    "default": Plan(SAFETY_CONFIRMATION_SEEDS, SAFETY_CONFIRMATION_SCENES, ALGOS + ("noisefree",)),
    "paper": Plan(CONFIRMATION_SEEDS, CONFIRMATION_SCENES),
    "paper-before-screen": Plan(RECORD_SEEDS, HELD_OUT_SEEDS),
    "default-before-screen": Plan(RECORD_SEEDS, HELD_OUT_SEEDS),
    "dqfd-20": Plan(RECORD_SEEDS, HELD_OUT_SEEDS),
    "default-before-shield": Plan(CONFIRMATION_SEEDS, CONFIRMATION_SCENES),
}


# A learner's fields on top of the preset: the paper's two algorithms, and NoisyNet-MADQN's network without noise
# (σ0 = 0: σ held at 0, greedy on μ; `madqn.q_network`), the control that says whether the noise is what helps.
LEARNER_FIELDS = {"noisynet": {"algo": "noisynet"}, "madqn": {"algo": "madqn"},
                  "noisefree": {"algo": "noisynet", "sigma0": 0.0}}


def default_out(preset: str) -> Path:
    """results/compare for the default setting, results/compare-<preset> for another preset."""
    return Path("results") / ("compare" if preset == "default" else f"compare-{preset}")



def default_figures(preset: str) -> Path:
    """figures/ for the default setting's report, figures/<preset>/ for another preset's."""
    return Path("figures") if preset == "default" else Path("figures") / preset



def comparison(preset: str = "default", densities=tuple(DENSITIES), algos=None, seeds=None,
               out: str | os.PathLike | None = None, overrides: dict | None = None, scenes=None) -> list[Run]:
    """The comparison's runs, every input checked first (step 6's `plan`): cell `<density>/<learner>` (`algos`, of
    `tables.LEARNERS`: an algorithm, or "noisefree", `LEARNER_FIELDS`), training seeds `seeds`, held out on env
    seeds `scenes` (None: the preset's `Plan`, `PLANS`)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    plan_of = PLANS[preset]
    seeds = plan_of.seeds if seeds is None else seeds
    scenes = plan_of.scenes if scenes is None else scenes
    algos = plan_of.learners if algos is None else algos
    for what, given, valid in (("density", densities, DENSITIES), ("algo", algos, LEARNERS)):
        bad = [g for g in given if g not in valid]
        if bad or not given:
            raise ValueError(f"unknown {what} {bad or list(given)}; valid: {', '.join(valid)}")
    cells = {f"{d}/{a}": merge(PRESETS[preset], {"density": d, **LEARNER_FIELDS[a]}) for d in densities for a in algos}
    return plan(cells, seeds, default_out(preset) if out is None else out, overrides, scenes=scenes)


def scenes_of(runs: list[Run]) -> tuple[dict, dict]:
    """The finished runs' scenes per density ({density: {"density", "env_config"}}), and the same scenes with both
    safety layers off where a layer is on (`sweep.unshielded`)."""
    scenes, unshielded_scenes = {}, {}
    for (density, _), group in finished(runs).items():
        env_config = group[0].config.env_config
        scenes.setdefault(density, {"density": density, "env_config": env_config})
        if unshielded(env_config) is not None:
            unshielded_scenes.setdefault(density, {"density": density, "env_config": unshielded(env_config)})
    return scenes, unshielded_scenes


def report(runs: list[Run], figures: str | os.PathLike, gifs: bool = True, reps: int = 2000,
           workers: int | None = None, progress: bool = True, ceiling: str | os.PathLike = CACHE) -> dict:
    """Every table and figure of the comparison from the finished runs on disk, written to `<figures>/` ->
    {"sections": {file name: markdown}, "tests": the learned tests per (density, algo), "verdicts": the rows of
    NoisyNet-MADQN vs MADQN, "progress": `progress_line`}. Evaluations the runs lack (untrained networks, metrics
    added since they ran, the unshielded twins) and the reference platoons are computed first and cached beside
    them. The planner's episodes are read from `ceiling` (`platoon.ceiling.CACHE`), never played here."""
    figures = Path(figures)
    groups = finished(runs)
    if not groups:
        raise ValueError(f"no finished runs under {runs[0].folder.parents[2]}; run the comparison first "
                         "(without --report)")
    out = runs[0].folder.parents[2]
    complete(runs, workers, progress, shields=True)
    scenes, unshielded_scenes = scenes_of(runs)
    # cached in <out>/references.json, the unshielded scenes as <density>/unshielded
    both = references(scenes | {f"{d}/unshielded": v for d, v in unshielded_scenes.items()}, out, runs[0].scenes,
                      workers=workers, progress=progress)
    refs = {d: both[d] for d in scenes}
    unshielded_refs = {d: both[f"{d}/unshielded"] for d in unshielded_scenes}
    training_refs = training_references(runs, refs, out, workers, progress)  # <out>/references_training.json
    tests = learned_tests(runs, refs)
    rows, progress = verdicts(runs, reps, tests), progress_line(runs)
    noise = verdicts(runs, reps, tests, ("noisynet", "noisefree"))  # only where the noise-free learner ran
    planners, planners_off = the_planner(runs, scenes, unshielded_scenes, read_ceiling(ceiling))
    ceiling_table = the_ceiling(runs, refs, planners, planners_off)
    goals = the_goals(runs, refs, tests, planners, planners_off)
    sections = {"table2.md": TABLE2_TEXT.format(training=format_table2(runs, "training", training_refs),
                                                eval=format_table2(runs, "eval", training_refs)),
                "metrics.md": METRICS_TEXT.format(held_out=scene_range(runs), metrics=format_metrics(runs, refs),
                                                  shields=format_shields(runs, refs, unshielded_refs),
                                                  target=format_target(runs, refs), ceiling=ceiling_table,
                                                  check=format_budget_check(budget_check(read_ceiling(ceiling))),
                                                  cost=format_cost(runs)),
                "verdict.md": progress + VERDICT_TEXT.format(learned=format_learned_tests(tests),
                                                             goals=format_goals(goals, ALGO_NAMES),
                                                             contributions=format_contributions(contributions(runs)),
                                                             verdicts=format_verdicts(rows), ceiling=ceiling_table,
                                                             noise=NOISE_TEXT.format(noise=format_verdicts(noise))
                                                             if noise else "")}
    figures.mkdir(parents=True, exist_ok=True)
    for name, text in sections.items():
        (figures / name).write_text(text + "\n")
    plot_eval_curves(runs, figures / "eval_curves.png")
    plot_metrics(runs, refs, figures / "metrics.png")
    for density in DENSITIES:
        if (density, "noisynet") in groups:
            draw_overtaking(best_run(groups[(density, "noisynet")]), figures, density, gifs)
    return {"sections": sections, "tests": tests, "verdicts": rows + noise, "progress": progress}


def the_planner(runs: list[Run], scenes: dict, unshielded_scenes: dict, cache: dict) -> tuple[dict, dict]:
    """The planner's summaries (`ceiling.planner_summary`, None where it has played none) per density on the runs'
    held-out scenes, with the safety layers on and unshielded, from its episodes (`ceiling.read_ceiling`)."""
    seeds = runs[0].scenes
    planners = {d: planner_summary(cache, d, v["env_config"], seeds) for d, v in scenes.items()}
    # a scene without safety layers is its own unshielded twin
    off = {d: planner_summary(cache, d, unshielded_scenes[d]["env_config"], seeds, unshielded_budget())
           if d in unshielded_scenes
           else planners[d] for d in scenes}
    return planners, off


def the_goals(runs: list[Run], refs: dict, tests: dict, planners: dict, planners_off: dict) -> dict:
    """The confirmation's goals (`goals.goal_row`) per (density, learner) with a learned test."""
    return {key: goal_row(final_evals(group), refs[key[0]], tests[key], key[0], planners[key[0]],
                          planners_off[key[0]]) for key, group in finished(runs).items() if key in tests}


def the_ceiling(runs: list[Run], refs: dict, planners: dict, planners_off: dict) -> str:
    """The ceiling's table (`ceiling.format_ceiling`) from the planner's summaries (`the_planner`)."""
    learners = {f"{d} / {ALGO_NAMES[a]}": final_evals(g) for (d, a), g in finished(runs).items()}
    return format_ceiling(learners, refs, planners, planners_off, len(runs[0].scenes))


def draw_overtaking(run: Run, figures: Path, density: str, gifs: bool) -> None:
    """Fig. 5 of a density into `<figures>/overtaking_<density>.png` (and .gif), redrawn only when what it shows
    could differ: its `render_key` is kept beside it in `overtaking_<density>.json`."""
    png, gif = figures / f"overtaking_{density}.png", figures / f"overtaking_{density}.gif"
    stamp, key = figures / f"overtaking_{density}.json", render_key(run)
    drawn = png.exists() and (gif.exists() or not gifs) and stamp.exists() and json.loads(stamp.read_text()) == key
    if not drawn:
        render_overtaking(run, png, gif if gifs else None)
        stamp.write_text(json.dumps(key, indent=2) + "\n")


CEILING_TEXT = (
    "The ceiling: the look-ahead planner (`platoon.planner`; it reads the simulator, so it is an upper reference, "
    "not a competitor) with the safety layers on and unshielded (there with every AV on SLOWER as one more base), "
    "on the held-out scenes it has played (`python -m platoon ceiling` plays the rest); how far above the best "
    "constant platoon and the scripted platoon it gets, scene by scene; and each learner's share of that headroom, "
    "(learner - best constant) / (planner - best constant) per seed, with its Student-t 95% interval over seeds"
    "\n\n{ceiling}")
TABLE2_TEXT = (
    "Training return per interval (episodes.csv), mean [Student-t 95% interval] over seeds; below each density the "
    "best constant platoon (by held-out return) on the same training episodes' env seeds\n\n{training}\n\n"
    "Greedy evaluation return during training (evals.csv, the paper's Fig. 4 curves) per interval; below each "
    "density the best constant platoon on the same eval seeds\n\n{eval}")
METRICS_TEXT = (
    "Held-out greedy evaluation (env seeds {held_out}), mean [Student-t 95% interval] over seeds; the runs' "
    "untrained networks, their networks after DQfD pre-training (imitation alone, before any RL) and the reference "
    "platoons on the same seeds. Passed-all rate: every HDV that started ahead of the rear AV ends behind every AV, "
    "in either lane; own-lane overtakes: only the HDVs that started in the platoon's lane (a pass that takes a lane "
    "change); own-lane overtake rate: the share of the episodes with such an HDV in which the platoon passed them "
    "all; vetoes: lane changes the safety supervisor replaced by IDLE; gap keeping: AV-steps on which it lowered an "
    "AV's acceleration\n\n{metrics}\n\nWhat the safety layers do: the same policies on the same scenes with the "
    "layers on (the setting's scene) and unshielded (safety_supervisor and av_gap_keeping off); means over seeds"
    "\n\n{shields}\n\nThe learner target (`study.LearnerTarget`), medians over seeds, the collision clause judged "
    "unshielded; the scripted platoon and the two-phase plan (LANE_LEFT once, then FASTER) are in the first table"
    "\n\n{target}\n\n" + CEILING_TEXT + "\n\n{check}\n\nWhat the runs cost, in wall-clock seconds of the "
    "machine that ran them (several runs at a time share its cores, so these are not CPU seconds)\n\n{cost}")
VERDICT_TEXT = (
    "Has each learner learned? Its held-out return against the best constant platoon of its scene and against its "
    "start, the better of its own training seeds' untrained and pre-trained networks: per seed the mean over scenes "
    "of the scene-paired difference, then the mean over seeds with its Student-t 95% interval (learned: both "
    "intervals above 0). Did: learned; imitated (below its teacher, the scripted platoon, and not above its own "
    "pre-trained network); or not learned\n\n{learned}\n\nThe goals (`platoon.goals`): with the safety layers "
    "off, a collision rate of at most the bound; with them on, learned, and at least the teacher where the goal says "
    "so. A goal missed says by how much, and whether the planner, on the scenes it has played, reaches it (it reads "
    "the simulator: yes says the scene allows it)\n\n{goals}\n\nWhat each part did, held out, per seed the mean over "
    "scenes of the scene-paired difference, then the mean over seeds with its Student-t 95% interval: the "
    "demonstrations (the network after DQfD pre-training - the untrained one: imitation alone), RL (the learner - "
    "the network RL started from: the pre-trained one, or the untrained one without demonstrations; the two add up "
    "to learner - untrained) and the safety layers (the learner with them - the same network unshielded, both "
    "layers off; and the collision rate without and with them). The layers are measured on a network trained with "
    "them\n\n{contributions}\n\nNoisyNet-MADQN vs MADQN per density: the difference of "
    "the means over seeds with Welch's t 95% interval (the verdict: better only if it excludes 0); rliable's IQM and "
    "probability of improvement with their stratified-bootstrap 95% CIs; compares: what the learned test says the "
    "two are\n\n{verdicts}{noise}\n\n" + CEILING_TEXT)


NOISE_TEXT = (
    "\n\nIs it the noise? NoisyNet-MADQN against the same network without its noise (σ0 = 0: σ held at 0, greedy "
    "on μ), trained alike; read as the verdict above\n\n{noise}")


def progress_line(runs: list[Run]) -> str:
    """"" when every run of the comparison is finished, else a line saying how many are, for a report drawn
    mid-sweep."""
    done = sum(is_done(r) for r in runs)
    return "" if done == len(runs) else (f"Runs finished: {done} of {len(runs)}; this report reads only those (the "
                                         "same command without --report trains the rest)\n\n")


def summary(result: dict, figures: str | os.PathLike) -> str:
    """The report (`report`'s result) in a few lines: each cell's learned test, one line per density with its
    held-out comparisons, and where the full report is."""
    lines = [result["progress"].strip()] if result["progress"] else []
    for (density, algo), test in result["tests"].items():
        lines.append(f"  {density} / {ALGO_NAMES[algo]}: {test['did']} (return {test['learner']:.1f}, - best "
                     f"constant {format_interval(test['vs_constant'])})")
    compared: dict[str, list[str]] = {}
    for row in (r for r in result["verdicts"] if r["score"] == "held-out evaluation return"):
        pair = " - ".join(ALGO_NAMES[a] for a in row["pair"])
        compared.setdefault(row["density"], []).append(
            f"{pair} {format_interval((row['diff'], *row['diff_ci']))}: {row['verdict']}")
    lines += [f"  {density}, held out: " + "; ".join(rows) for density, rows in compared.items()]
    return "\n".join(["Has each learner learned, and which is better held out (figures' verdict.md):", *lines,
                      f"The full report (Table 2, metrics, verdict, Fig. 4, Fig. 5) is in {Path(figures)}/"])
