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
                     [Agarwal et al., NeurIPS 2021], and whether that compares two learners
    eval_curves.png  Fig. 4: the greedy evaluation return during training, mean and 95% CI band over seeds
    metrics.png      the held-out metrics per density, learners beside the reference policies
    overtaking_<density>.png / .gif   Fig. 5: the best NoisyNet-MADQN seed's greedy platoon (most own-lane
                     overtakes) on the held-out env seed where it passes the most HDVs

Table 2 gets a reference row: the best constant platoon (by held-out return) driven on the same training
episodes' env seeds, so the paper's own metric can be read against a platoon that presses one button.

Statistics. The training seed is the unit of replication: a run's held-out episodes are averaged first (scene by
scene against a reference on the same scenes), then every interval is over seeds: Student's t for a mean and for
the learned test, Welch's t for the difference of two algorithms (study.t_interval, study.welch_interval); a
percentile bootstrap covers only about 84% at 5 seeds. rliable's stratified bootstrap is kept for the IQM and the
probability of improvement; a probability near 0.5 means "no detectable difference", not "equal".
Our reward scale is not the paper's (its simulator details differ), so only orderings and ratios compare.
"""
from __future__ import annotations

import csv
import json
import os
import warnings
from pathlib import Path

import numpy as np

from platoon.env import DENSITIES
from platoon.evaluation import EVAL_METRICS, HELD_OUT_SEEDS, summarise_episodes, training_seeds
from platoon.madqn import ALGOS
from platoon.runs import PRESETS, merge, write_json
from platoon.study import (LABELS, Job, Run, best_constant, complete, final_eval, format_interval, is_done, learned_row,
                           plan, play_all, pretrained_eval, references, t_interval, unshielded, untrained_eval,
                           welch_interval)

ALGO_NAMES = {"noisynet": "NoisyNet-MADQN", "madqn": "MADQN"}
# The paper's Table 2 (training reward per 40-episode interval; 2 seeds; its own reward scale).
PAPER_TABLE2 = {
    ("low", "noisynet"): (-14.31, 28.11, 36.03, 44.32, 52.51), ("low", "madqn"): (-5.02, 23.47, 28.02, 27.95, 33.48),
    ("middle", "noisynet"): (-6.13, 12.33, 34.38, 45.61, 50.53),
    ("middle", "madqn"): (-15.75, 28.51, 19.77, 17.48, 29.01),
    ("high", "noisynet"): (-4.48, 19.28, 33.52, 51.58, 52.34), ("high", "madqn"): (-19.13, 28.62, 26.60, 31.72, 31.29),
}
METRICS = EVAL_METRICS
INTERVALS = 5
# The confirmation: training seeds and held-out scenes that no screen and no choice has used (the exploration
# screen and the earlier comparisons trained seeds 0-4 and were read on scenes 200-219). A setting's comparison is
# its confirmation once the exploration screen has chosen its values; the earlier comparisons are its record.
CONFIRMATION_SEEDS = range(5, 13)
CONFIRMATION_SCENES = tuple(range(300, 350))
RECORD_SEEDS = range(5)
PLANS = {  # preset -> (training seeds, held-out scenes) of its comparison
    "default": (CONFIRMATION_SEEDS, CONFIRMATION_SCENES),
    "paper": (CONFIRMATION_SEEDS, CONFIRMATION_SCENES),
    "paper-before-screen": (RECORD_SEEDS, HELD_OUT_SEEDS),
    "default-before-screen": (RECORD_SEEDS, HELD_OUT_SEEDS),
    "dqfd-20": (RECORD_SEEDS, HELD_OUT_SEEDS),
}


def default_out(preset: str) -> Path:
    """results/compare for the default setting, results/compare-<preset> for another preset."""
    return Path("results") / ("compare" if preset == "default" else f"compare-{preset}")


def default_figures(preset: str) -> Path:
    """figures/ for the default setting's report, figures/<preset>/ for another preset's."""
    return Path("figures") if preset == "default" else Path("figures") / preset


def comparison(preset: str = "default", densities=tuple(DENSITIES), algos=ALGOS, seeds=None,
               out: str | os.PathLike | None = None, overrides: dict | None = None, scenes=None) -> list[Run]:
    """The comparison's runs, every input checked first (step 6's `plan`): cell `<density>/<algo>`, training
    seeds `seeds`, held out on env seeds `scenes` (None: the preset's, `PLANS`)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; valid: {', '.join(PRESETS)}")
    seeds, scenes = PLANS[preset][0] if seeds is None else seeds, PLANS[preset][1] if scenes is None else scenes
    for what, given, valid in (("density", densities, DENSITIES), ("algo", algos, ALGOS)):
        bad = [g for g in given if g not in valid]
        if bad or not given:
            raise ValueError(f"unknown {what} {bad or list(given)}; valid: {', '.join(valid)}")
    cells = {f"{d}/{a}": merge(PRESETS[preset], {"density": d, "algo": a}) for d in densities for a in algos}
    return plan(cells, seeds, default_out(preset) if out is None else out, overrides, scenes=scenes)


# ----- reading the runs ---------------------------------------------------------------------------------------
def _csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def interval_edges(episodes: int, n: int = INTERVALS) -> list[tuple[int, int]]:
    """Episodes 1..episodes in n equal intervals, (first, last) inclusive: 200 -> (1, 40), ..., (161, 200)."""
    if episodes % n:
        raise ValueError(f"episodes ({episodes}) must split into {n} equal intervals")
    k = episodes // n
    return [(i * k + 1, (i + 1) * k) for i in range(n)]


def interval_returns(run: Run, source: str = "training") -> np.ndarray:
    """(INTERVALS,) mean return per interval: of the training episodes (episodes.csv), or of the periodic greedy
    evaluations (evals.csv) that fall in the interval."""
    name, column = {"training": ("episodes.csv", "return"), "eval": ("evals.csv", "mean_return")}[source]
    rows = _csv(run.folder / name)
    out = []
    for first, last in interval_edges(run.config.episodes):
        values = [float(r[column]) for r in rows if first <= int(r["episode"]) <= last]
        out.append(np.mean(values) if values else np.nan)
    return np.array(out)


def rliable_scores(x, y, reps: int = 2000, seed: int = 0) -> dict:
    """rliable: the IQM of each group with its stratified-bootstrap 95% CI, and P(x > y) with its CI."""
    from rliable import library as rly
    from rliable import metrics

    scores = {"x": np.asarray(x, dtype=float)[:, None], "y": np.asarray(y, dtype=float)[:, None]}  # (seeds, 1 task)
    # rliable 1.2's StratifiedBootstrap draws from numpy's global generator whatever random_state says: seed it for
    # the call and put its state back, so the same runs give the same CIs and nothing else is disturbed
    global_state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # rliable 1.2 hands arch a RandomState, which arch 7.2 calls deprecated
            warnings.simplefilter("ignore", FutureWarning)
            iqm, iqm_ci = rly.get_interval_estimates(scores, lambda s: np.array([metrics.aggregate_iqm(s)]),
                                                     reps=reps, random_state=np.random.RandomState(seed))
            poi, poi_ci = rly.get_interval_estimates({"x,y": (scores["x"], scores["y"])},
                                                     metrics.probability_of_improvement, reps=reps,
                                                     random_state=np.random.RandomState(seed))
    finally:
        np.random.set_state(global_state)
    return {"iqm_x": float(iqm["x"][0]), "iqm_x_ci": tuple(float(v) for v in iqm_ci["x"][:, 0]),
            "iqm_y": float(iqm["y"][0]), "iqm_y_ci": tuple(float(v) for v in iqm_ci["y"][:, 0]),
            "poi": float(poi["x,y"]), "poi_ci": tuple(float(v) for v in np.ravel(poi_ci["x,y"]))}


def finished(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    """The finished runs per (density, algo), in the runs' order."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        if is_done(run):
            groups.setdefault((run.config.density, run.config.algo), []).append(run)
    return groups


def final_evals(group: list[Run]) -> list[dict]:
    return [final_eval(r) for r in group]


# ----- the tables ---------------------------------------------------------------------------------------------
def training_references(runs: list[Run], refs: dict[str, dict], out: str | os.PathLike, workers: int | None = None,
                        progress: bool = True) -> dict[str, dict]:
    """Table 2's reference row: per density, the best constant platoon (by held-out return, `refs`) driven on every
    training episode's env seed of every training seed there -> {density: {"policy", "returns": {seed: [R per
    episode]}, "eval": R on the periodic evaluation's eval_seeds}}. Cached in `<out>/references_training.json`."""
    path = Path(out) / "references_training.json"
    saved = json.loads(path.read_text()) if path.exists() else {}
    jobs, todo = [], []
    for (density, _), group in finished(runs).items():
        config = group[0].config
        policy = best_constant(refs[density])
        scene = {"policy": policy, "env_config": config.env_config, "eval_seeds": list(config.eval_seeds)}
        entry = saved.get(density, {})
        if {k: entry.get(k) for k in scene} != json.loads(json.dumps(scene)):
            entry = saved[density] = scene | {"returns": {}}
        if "eval" not in entry:
            jobs.append(Job(policy, density, config.env_config, tuple(config.eval_seeds)))
            todo.append((density, "eval"))
        for run in group:
            key = str(run.seed)
            seeds = tuple(training_seeds(run.config.seed, run.config.episodes))
            if key not in entry["returns"] and (density, key) not in todo:
                jobs.append(Job(policy, density, config.env_config, seeds))
                todo.append((density, key))
    path.parent.mkdir(parents=True, exist_ok=True)
    for (density, key), rows in zip(todo, play_all(jobs, workers, progress)):
        if key == "eval":
            saved[density]["eval"] = summarise_episodes(rows)["mean_return"]
        else:
            saved[density]["returns"][key] = [r["return"] for r in rows]
        write_json(path, saved)  # as each job finishes: a crash keeps the finished ones
    return saved


def format_table2(runs: list[Run], source: str = "training", training_refs: dict | None = None) -> str:
    """Table 2 for our runs: mean [95% CI] per interval and the last-interval ratio, beside the paper's values;
    with `training_refs` (`training_references`), the best constant platoon on the same env seeds below each
    density (training: on the training episodes' seeds; eval: on the periodic evaluation's seeds)."""
    groups = finished(runs)
    if not groups:
        return "No finished runs yet."
    episodes = next(iter(groups.values()))[0].config.episodes
    edges = interval_edges(episodes)
    head = "| density | method | seeds | " + " | ".join(f"{a}-{b}" for a, b in edges) + " | paper, last interval |"
    lines = [head, "|" + "---|" * (len(edges) + 4)]
    for density in DENSITIES:
        seeds = []
        for algo in ALGOS:
            group = groups.get((density, algo), [])
            if not group:
                continue
            seeds += [r.seed for r in group if r.seed not in seeds]
            per_seed = np.array([interval_returns(r, source) for r in group])  # (seeds, INTERVALS)
            cells = []
            for column in per_seed.T:
                m, lo, hi = t_interval(column)
                cells.append(f"{m:.0f} [{lo:.0f}, {hi:.0f}]")
            paper = PAPER_TABLE2[(density, algo)][-1]
            lines.append(f"| {density} | {ALGO_NAMES[algo]} | {len(group)} | " + " | ".join(cells)
                         + f" | {paper:.2f} |")
        ref = (training_refs or {}).get(density) if seeds else None  # no reference row before a run is done
        if ref and source == "training" and all(str(k) in ref["returns"] for k in seeds):
            returns = np.array([ref["returns"][str(k)] for k in seeds])  # (seeds, episodes)
            cells = []
            for first, last in edges:
                m, lo, hi = t_interval(returns[:, first - 1 : last].mean(axis=1))
                cells.append(f"{m:.0f} [{lo:.0f}, {hi:.0f}]")
            lines.append(f"| {density} | {ref['policy']}, the same env seeds | {len(seeds)} | " + " | ".join(cells)
                         + " | |")
        elif ref and source == "eval" and "eval" in ref:
            lines.append(f"| {density} | {ref['policy']}, the same eval seeds | | "
                         + " | ".join(f"{ref['eval']:.0f}" for _ in edges) + " | |")
    lines += ["", "Last-interval ratio NoisyNet-MADQN / MADQN (ours: means over seeds; paper: its Table 2):", "",
              "| density | ours | paper |", "|---|---|---|"]
    for density in DENSITIES:
        pair = [groups.get((density, a), []) for a in ALGOS]
        if all(pair):
            ours = [np.mean([interval_returns(r, source)[-1] for r in g]) for g in pair]
            paper = PAPER_TABLE2[(density, "noisynet")][-1] / PAPER_TABLE2[(density, "madqn")][-1]
            lines.append(f"| {density} | {ours[0] / ours[1]:.2f} | {paper:.2f} |")
    return "\n".join(lines)


def _number(metric: str, value: float) -> str:
    return f"{value:.0f}" if metric == "mean_return" else f"{value:.2f}"


def format_metrics(runs: list[Run], refs: dict[str, dict]) -> str:
    """The held-out evaluation per (density, algo): mean [95% CI] over seeds (the mean alone with one seed); below
    each density the runs' untrained networks (mean [CI] over the same seeds) and the reference platoons, the best
    constant one marked."""
    groups = finished(runs)
    lines = ["| density | policy | seeds | " + " | ".join(LABELS.get(m, m) for m in METRICS) + " |",
             "|" + "---|" * (len(METRICS) + 3)]

    def cell(key, values):
        m, lo, hi = t_interval(values)
        return _number(key, m) if np.isnan(lo) else f"{_number(key, m)} [{_number(key, lo)}, {_number(key, hi)}]"

    def row(density, name, evals):
        cells = [cell(k, [e.get(k, np.nan) for e in evals]) for k in METRICS]
        return f"| {density} | {name} | {len(evals)} | " + " | ".join(cells) + " |"

    for density in DENSITIES:
        present = [a for a in ALGOS if (density, a) in groups]
        lines += [row(density, ALGO_NAMES[a], final_evals(groups[(density, a)])) for a in present]
        lines += [row(density, f"untrained {ALGO_NAMES[a]} networks", [untrained_eval(r) for r in groups[(density, a)]])
                  for a in present]
        lines += [row(density, f"{ALGO_NAMES[a]} after pre-training", pretrained) for a in present
                  if all(pretrained := [pretrained_eval(r) for r in groups[(density, a)]])]
        policies = refs.get(density, {})
        best = best_constant(policies) if policies else None
        for policy, m in policies.items():
            name = f"{policy} (best constant)" if policy == best else policy
            values = " | ".join(_number(k, m.get(k, np.nan)) for k in METRICS)
            lines.append(f"| {density} | {name} | | {values} |")
    return "\n".join(lines)


def format_target(runs: list[Run], refs: dict[str, dict]) -> str:
    """The learner target (`study.LearnerTarget`) per density and algorithm with finished runs: each clause's median
    over seeds of the held-out evaluation against the density's reference platoons, and whether it is met."""
    from platoon.study import format_target_check, target_check

    groups = finished(runs)
    return format_target_check({f"{d} / {ALGO_NAMES[a]}": (len(groups[(d, a)]), target_check(
        final_evals(groups[(d, a)]), refs[d], d)) for d in DENSITIES for a in ALGOS if (d, a) in groups and d in refs})


def learned(runs: list[Run], refs: dict[str, dict]) -> dict[tuple[str, str], dict]:
    """Step 6's learned test per (density, algo) with finished runs: `study.learned_row` against the density's
    reference platoons."""
    return {key: learned_row(group, refs[key[0]]) for key, group in finished(runs).items() if key[0] in refs}


def format_learned(tests: dict[tuple[str, str], dict]) -> str:
    from platoon.study import format_learned as table

    return table({f"{d} / {ALGO_NAMES[a]}": tests[(d, a)] for d in DENSITIES for a in ALGOS if (d, a) in tests})


def compares(tests: dict[tuple[str, str], dict], density: str) -> str:
    """What the NoisyNet-MADQN vs MADQN verdict at a density compares: two learners, a learner and a
    non-learner, or two non-learners (by the learned test; "untested" without it)."""
    if not all((density, a) in tests for a in ALGOS):
        return "untested"
    winners = [ALGO_NAMES[a] for a in ALGOS if tests[(density, a)]["learned"]]
    if len(winners) == 1:
        return f"a learner ({winners[0]}) and a non-learner"
    return "two learners" if winners else "two non-learners"


def verdicts(runs: list[Run], reps: int = 2000, tests: dict | None = None) -> list[dict]:
    """Per density with both algorithms finished: NoisyNet-MADQN vs MADQN on the last-interval training return
    and on the held-out evaluation return; with `tests` (`learned`), what the comparison compares."""
    groups, rows = finished(runs), []
    for density in DENSITIES:
        x, y = groups.get((density, "noisynet")), groups.get((density, "madqn"))
        if not (x and y):
            continue
        for score, get in (("last-interval training return", lambda g: [interval_returns(r)[-1] for r in g]),
                           ("held-out evaluation return", lambda g: [e["mean_return"] for e in final_evals(g)])):
            sx, sy = get(x), get(y)
            diff, lo, hi = welch_interval(sx, sy)
            verdict = ("undecided (1 seed)" if np.isnan(lo) else "NoisyNet-MADQN better" if lo > 0 else
                       "MADQN better" if hi < 0 else "no clear difference")
            rows.append({"density": density, "score": score, "seeds": (len(sx), len(sy)),
                         "noisynet": float(np.mean(sx)), "madqn": float(np.mean(sy)), "diff": diff,
                         "diff_ci": (lo, hi), "verdict": verdict,
                         "compares": compares(tests or {}, density)} | rliable_scores(sx, sy, reps))
    return rows


def format_verdicts(rows: list[dict]) -> str:
    lines = ["| density | score | seeds | NoisyNet-MADQN mean (IQM [CI]) | MADQN mean (IQM [CI]) | difference [95% CI] "
             "| P(NoisyNet > MADQN) [CI] | verdict | compares |", "|" + "---|" * 9]
    for r in rows:
        lo, hi = r["diff_ci"]
        lines.append(
            f"| {r['density']} | {r['score']} | {r['seeds'][0]}+{r['seeds'][1]} | {r['noisynet']:.0f} "
            f"({r['iqm_x']:.0f} [{r['iqm_x_ci'][0]:.0f}, {r['iqm_x_ci'][1]:.0f}]) | {r['madqn']:.0f} "
            f"({r['iqm_y']:.0f} [{r['iqm_y_ci'][0]:.0f}, {r['iqm_y_ci'][1]:.0f}]) | "
            f"{format_interval((r['diff'], lo, hi), 0)} "
            f"| {r['poi']:.2f} [{r['poi_ci'][0]:.2f}, {r['poi_ci'][1]:.2f}] | {r['verdict']} | "
            f"{r.get('compares', 'untested')} |")
    return "\n".join(lines)


# ----- the figures --------------------------------------------------------------------------------------------
def plot_eval_curves(runs: list[Run], path: Path) -> None:
    """Fig. 4: the greedy evaluation return during training, per density, mean and 95% CI band over seeds."""
    import matplotlib.pyplot as plt

    groups = finished(runs)
    fig, axes = plt.subplots(1, len(DENSITIES), figsize=(4.2 * len(DENSITIES), 3.4), sharey=True)
    for ax, density in zip(axes, DENSITIES):
        for algo, colour in zip(ALGOS, ("tab:green", "tab:grey")):
            group = groups.get((density, algo), [])
            if not group:
                continue
            tables = [_csv(r.folder / "evals.csv") for r in group]
            n = min(len(t) for t in tables)
            episodes = [int(row["episode"]) for row in tables[0][:n]]
            values = np.array([[float(row["mean_return"]) for row in t[:n]] for t in tables])  # (seeds, evals)
            stats = np.array([t_interval(col) for col in values.T])  # (evals, 3)
            ax.plot(episodes, stats[:, 0], color=colour, label=f"{ALGO_NAMES[algo]} ({len(group)} seeds)")
            ax.fill_between(episodes, stats[:, 1], stats[:, 2], color=colour, alpha=0.25)
        ax.set(title=f"{density} density", xlabel="training episode")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    axes[0].set_ylabel("greedy evaluation return")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_metrics(runs: list[Run], refs: dict[str, dict], path: Path) -> None:
    """The held-out metrics: one panel per metric, per density the learners (mean, CI bars, seeds as dots), their
    untrained networks (rings), their networks after pre-training (diamonds) and the reference policies."""
    import matplotlib.pyplot as plt

    groups = finished(runs)
    untrained = {key: [untrained_eval(r) for r in group] for key, group in groups.items()}
    pretrained = {key: evals for key, group in groups.items() if all(evals := [pretrained_eval(r) for r in group])}
    fig, axes = plt.subplots(-(-len(METRICS) // 3), 3, figsize=(13, 3.2 * -(-len(METRICS) // 3)))
    x = np.arange(len(DENSITIES))
    for ax, metric in zip(axes.flat, METRICS):
        for k, (algo, colour) in enumerate(zip(ALGOS, ("tab:green", "tab:grey"))):
            for i, density in enumerate(DENSITIES):
                group = groups.get((density, algo), [])
                values = [e.get(metric, np.nan) for e in final_evals(group)]
                if not values:
                    continue
                m, lo, hi = t_interval(values)
                ax.errorbar(i - 0.3 + 0.2 * k, m, yerr=[[m - lo], [hi - m]], fmt="o", color=colour, capsize=3,
                            label=ALGO_NAMES[algo] if i == 0 else None)
                ax.scatter(np.full(len(values), i - 0.3 + 0.2 * k + 0.05), values, s=8, color=colour, alpha=0.5)
                ax.scatter(i - 0.3 + 0.2 * k, np.mean([e.get(metric, np.nan) for e in untrained[(density, algo)]]),
                           marker="o", facecolors="none", edgecolors=colour, s=40,
                           label=f"untrained {ALGO_NAMES[algo]} (mean)" if i == 0 else None)
                if evals := pretrained.get((density, algo)):
                    ax.scatter(i - 0.35 + 0.2 * k, np.mean([e.get(metric, np.nan) for e in evals]), marker="D",
                               facecolors="none", edgecolors=colour, s=30,
                               label=f"{ALGO_NAMES[algo]} after pre-training (mean)" if i == 0 else None)
        best = {d: best_constant(refs[d]) for d in DENSITIES if d in refs}
        for policy, marker in (("scripted", "x"), ("random", "+"), ("two-phase", "^"), ("best constant", "s")):
            ys = [refs.get(d, {}).get(best.get(d) if policy == "best constant" else policy, {}).get(metric, np.nan)
                  for d in DENSITIES]
            ax.scatter(x + 0.25, ys, marker=marker, color="tab:blue" if policy != "best constant" else "tab:red",
                       label=policy, facecolors="none" if marker in "s^" else None)
        ax.set(title=LABELS.get(metric, metric), xticks=x, xticklabels=DENSITIES)
    for ax in axes.flat[len(METRICS):]:
        ax.set_axis_off()
    fig.legend(*axes.flat[0].get_legend_handles_labels(), loc="lower center", ncol=7, fontsize=8, frameon=False)
    fig.suptitle(f"Held-out greedy evaluation (env seeds {scene_range(runs)}): learners (mean, Student-t 95% "
                 "interval over seeds, seeds as dots)\nbeside their untrained "
                 + ("and pre-trained " if pretrained else "")
                 + "networks and the reference platoons")
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def scene_range(runs: list[Run]) -> str:
    """The held-out env seeds of the runs, as "first-last" (they share them: `plan` gives every run the same)."""
    return f"{runs[0].scenes[0]}-{runs[0].scenes[-1]}"


def best_run(group: list[Run]) -> Run:
    """The seed whose held-out evaluation has the most own-lane overtakes (passes that take a lane change), then
    the most full-platoon passes in any lane, then the fewest collisions, then the highest return."""
    scores = [(e.get("mean_own_lane_overtakes", 0.0), e["overtake_rate"], -e["collision_rate"], e["mean_return"])
              for e in final_evals(group)]
    return group[max(range(len(group)), key=lambda i: scores[i])]


# The camera of Fig. 5: 2.5 px per m over the 900 px width (360 m), the leader at 60% of it, so all four AVs show
VIEW = {"scaling": 2.5, "centering_position": [0.6, 0.5], "screen_height": 80}


def render_overtaking(run: Run, png: Path, gif: Path | None, seed: int | None = None, frames: int = 6) -> int:
    """Fig. 5: the run's greedy platoon on a held-out seed, as a strip of `frames` snapshots (png) and an animation
    (gif) -> the env seed shown. Without `seed`: the held-out seed on which it passes the most HDVs (no crash,
    then the most own-lane overtakes, then a full pass, then the number passed in any lane)."""
    import matplotlib.pyplot as plt
    from matplotlib import animation

    from platoon.env import make_env
    from platoon.evaluation import greedy_policy
    from platoon.madqn import load_network

    q_net, config = load_network(run.folder / "network.pt")
    policy = greedy_policy(q_net)

    def episode(env, s):
        obs, info = env.reset(seed=s)
        images, passed = ([env.render()] if env.render_mode else []), [0]  # passed[t]: HDVs passed after t decisions
        lanes = [info["lanes"]]  # each AV's lane after every decision
        while True:
            obs, _, terminated, truncated, info = env.step(policy(env, obs))
            passed.append(info["overtakes"])
            lanes.append(info["lanes"])
            if env.render_mode:
                images.append(env.render())
            if terminated or truncated:
                return images, info, passed, np.array(lanes)

    if seed is None:
        plain = make_env(config.density, **config.env_config)
        infos = {s: episode(plain, s)[1] for s in run.scenes}
        seed = max(run.scenes, key=lambda s: (not infos[s]["crashed"], infos[s]["own_lane_overtakes"],
                                                    infos[s]["overtakes"] == infos[s]["hdvs_to_pass"] > 0,
                                                    infos[s]["overtakes"], -s))
    env = make_env(config.density, render_mode="rgb_array", **VIEW, **config.env_config)
    images, info, passed, lanes = episode(env, int(seed))
    last_pass = int(np.argmax(passed)) if max(passed) else len(images) - 1  # the decision of the last HDV passed
    changes = int((np.diff(lanes[: last_pass + 1], axis=0) != 0).sum())  # AV lane changes up to that decision
    s = int(seed)
    env.close()
    stack = np.stack(images)  # (T, H, W, 3): keep the rows where anything differs from the background colour
    rows = np.where((stack != stack[0, 0, 0]).any(axis=(0, 2, 3)))[0]
    if len(rows):
        images = list(stack[:, max(rows[0] - 12, 0): rows[-1] + 12])
    picks = np.linspace(0, min(last_pass + 3, len(images) - 1), frames).astype(int)  # the strip: up to the pass
    fig, axes = plt.subplots(frames, 1, figsize=(9, 0.9 * frames))
    for ax, i in zip(axes, picks):
        ax.imshow(images[i])
        ax.set_axis_off()
        ax.set_title(f"decision {i}", fontsize=8, loc="left")
    fig.suptitle(f"{ALGO_NAMES[config.algo]}, {config.density} density, training seed {config.seed}, env seed {s}\n"
                 f"HDVs passed: {info['overtakes']}/{info['hdvs_to_pass']} in any lane, {info['own_lane_overtakes']}/"
                 f"{info['own_lane_to_pass']} that started in its own lane; AV lane changes up to the last pass: "
                 f"{changes}; crashed: {info['crashed']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)
    if gif is not None:
        fig = plt.figure(figsize=(images[0].shape[1] / 100, images[0].shape[0] / 100), dpi=100)
        ax = fig.add_axes([0, 0, 1, 1])
        ax.set_axis_off()
        shown = ax.imshow(images[0])
        anim = animation.FuncAnimation(fig, lambda i: [shown.set_data(images[i])],
                                       frames=min(last_pass + 15, len(images)))
        anim.save(gif, writer=animation.PillowWriter(fps=5))
        plt.close(fig)
    return int(s)


def format_shields(runs: list[Run], refs: dict[str, dict], unshielded_refs: dict[str, dict]) -> str:
    """What the safety layers do, per density: every learner, its untrained and pre-trained networks (means over
    seeds) and every reference platoon, with the layers on (return, collision rate, the supervisor's vetoes and
    gap keeping's AV-steps per episode) and unshielded, on the same scenes (both layers off; `study.unshielded`)."""
    groups = finished(runs)
    lines = ["| density | policy | seeds | return | collision rate | vetoes per episode | gap-keeping AV-steps per "
             "episode | return, unshielded | collision rate, unshielded |", "|" + "---|" * 9]

    def row(density, name, evals):
        on = [np.mean([e[k] for e in evals]) for k in ("mean_return", "collision_rate", "mean_vetoes",
                                                         "mean_gap_keeping")]
        off = [e.get("unshielded", e) for e in evals]  # a scene without safety layers is its own unshielded twin
        off = [np.mean([e[k] for e in off]) for k in ("mean_return", "collision_rate")]
        seeds = len(evals) if name not in refs.get(density, {}) else ""
        return (f"| {density} | {name} | {seeds} | {on[0]:.0f} | {on[1]:.2f} | {on[2]:.2f} | {on[3]:.1f} | "
                f"{off[0]:.0f} | {off[1]:.2f} |")

    for density in DENSITIES:
        for a in (a for a in ALGOS if (density, a) in groups):
            group = groups[(density, a)]
            lines.append(row(density, ALGO_NAMES[a], final_evals(group)))
            lines.append(row(density, f"untrained {ALGO_NAMES[a]} networks", [untrained_eval(r) for r in group]))
            if all(pretrained := [pretrained_eval(r) for r in group]):
                lines.append(row(density, f"{ALGO_NAMES[a]} after pre-training", pretrained))
        for policy, metrics in refs.get(density, {}).items():
            twin = unshielded_refs.get(density, {}).get(policy)
            lines.append(row(density, policy, [metrics | ({"unshielded": twin} if twin else {})]))
    return "\n".join(lines)


def report(runs: list[Run], figures: str | os.PathLike, gifs: bool = True, reps: int = 2000,
           workers: int | None = None, progress: bool = True) -> str:
    """Every table and figure of the comparison from the finished runs on disk -> the markdown of the tables
    (also written to `<figures>/table2.md`, `metrics.md`, `verdict.md`). Evaluations the runs lack (untrained
    networks, metrics added since they ran, the unshielded twins) and the reference platoons are computed first
    and cached beside them."""
    figures = Path(figures)
    groups = finished(runs)
    if not groups:
        raise ValueError(f"no finished runs under {runs[0].folder.parents[2]}; run the comparison first "
                         "(without --report)")
    out = runs[0].folder.parents[2]
    complete(runs, workers, progress, shields=True)
    scenes, unshielded_scenes = {}, {}
    for (density, _), group in groups.items():
        scenes.setdefault(density, {"density": density, "env_config": group[0].config.env_config})
        if unshielded(group[0].config.env_config) is not None:
            unshielded_scenes.setdefault(density, {"density": density,
                                                   "env_config": unshielded(group[0].config.env_config)})
    # cached in <out>/references.json, the unshielded scenes as <density>/unshielded
    both = references(scenes | {f"{d}/unshielded": v for d, v in unshielded_scenes.items()}, out, runs[0].scenes,
                      workers=workers, progress=progress)
    refs = {d: both[d] for d in scenes}
    unshielded_refs = {d: both[f"{d}/unshielded"] for d in unshielded_scenes}
    training_refs = training_references(runs, refs, out, workers, progress)  # <out>/references_training.json
    tests = learned(runs, refs)
    held_out = scene_range(runs)
    sections = {
        "table2.md": "Training return per interval (episodes.csv), mean [Student-t 95% interval] over seeds; below "
                     "each density the best constant platoon (by held-out return) on the same training episodes' "
                     "env seeds\n\n" + format_table2(runs, "training", training_refs)
                     + "\n\nGreedy evaluation return during training (evals.csv, the paper's Fig. 4 curves) per "
                       "interval; below each density the best constant platoon on the same eval seeds\n\n"
                     + format_table2(runs, "eval", training_refs),
        "metrics.md": f"Held-out greedy evaluation (env seeds {held_out}), mean [Student-t 95% interval] over "
                      "seeds; the runs' untrained networks, their networks after DQfD pre-training (imitation "
                      "alone, before any RL) and the reference platoons on the same seeds. Passed-all rate: every "
                      "HDV that started ahead of the rear AV ends behind every AV, in either lane; own-lane "
                      "overtakes: only the HDVs that started in the platoon's lane (a pass that takes a lane "
                      "change); own-lane overtake rate: the share of the episodes with such an HDV in which the "
                      "platoon passed them all; vetoes: lane changes the safety supervisor replaced by IDLE; gap "
                      "keeping: AV-steps on which it lowered an AV's acceleration\n\n" + format_metrics(runs, refs)
                      + "\n\nWhat the safety layers do: the same policies on the same scenes with the layers on "
                        "(the setting's scene) and unshielded (safety_supervisor and av_gap_keeping off); means "
                        "over seeds\n\n" + format_shields(runs, refs, unshielded_refs)
                      + "\n\nThe learner target (`study.LearnerTarget`), medians over seeds, the collision clause "
                        "judged unshielded; the scripted platoon and the two-phase plan (LANE_LEFT once, then "
                        "FASTER) are in the first table\n\n" + format_target(runs, refs),
        "verdict.md": progress_line(runs)
                      + "Has each learner learned? Its held-out return against the best constant platoon of its "
                      "scene and against its start, the better of its own training seeds' untrained and pre-trained "
                      "networks: per seed the mean over scenes of the scene-paired difference, then the mean over "
                      "seeds with its Student-t 95% interval (learned: both intervals above 0). Did: learned; "
                      "imitated (below its teacher, the scripted platoon, and not above its own pre-trained "
                      "network); or not learned\n\n" + format_learned(tests)
                      + "\n\nNoisyNet-MADQN vs MADQN per density: the difference of the means over seeds with "
                        "Welch's t 95% interval (the verdict: better only if it excludes 0); rliable's IQM and "
                        "probability of improvement with their stratified-bootstrap 95% CIs; compares: what the "
                        "learned test says the two are\n\n" + format_verdicts(verdicts(runs, reps, tests)),
    }
    figures.mkdir(parents=True, exist_ok=True)
    for name, text in sections.items():
        (figures / name).write_text(text + "\n")
    plot_eval_curves(runs, figures / "eval_curves.png")
    plot_metrics(runs, refs, figures / "metrics.png")
    for density in DENSITIES:
        if (density, "noisynet") in groups:
            run = best_run(groups[(density, "noisynet")])
            png, gif = figures / f"overtaking_{density}.png", figures / f"overtaking_{density}.gif"
            stamp, key = figures / f"overtaking_{density}.json", render_key(run)
            drawn = png.exists() and (gif.exists() or not gifs) and stamp.exists() and \
                json.loads(stamp.read_text()) == key
            if not drawn:  # the snapshots are redrawn only when what they show could differ
                render_overtaking(run, png, gif if gifs else None)
                stamp.write_text(json.dumps(key, indent=2) + "\n")
    return "\n\n".join(sections.values())


def progress_line(runs: list[Run]) -> str:
    """"" when every run of the comparison is finished, else a line saying how many are, for a report drawn
    mid-sweep."""
    done = sum(is_done(r) for r in runs)
    return "" if done == len(runs) else (f"Runs finished: {done} of {len(runs)}; this report reads only those (the "
                                         "same command without --report trains the rest)\n\n")


def render_key(run: Run) -> dict:
    """What Fig. 5 of a run depends on: the network's bytes, its settings, the view and the simulator's version.
    Pixels of the same episode can differ across machines (fonts, SDL builds), so an unchanged key is not
    redrawn, and a report run leaves the committed snapshots as they are."""
    import hashlib
    from importlib.metadata import version

    return {"run": run.folder.as_posix(), "network_sha256": hashlib.sha256((run.folder / "network.pt").read_bytes())
            .hexdigest(), "view": VIEW, "highway_env": version("highway-env")}


def summary(figures: str | os.PathLike) -> str:
    """The report in a few lines, read from `<figures>/verdict.md`: each cell's learned test and each held-out
    comparison, and where the full report is."""
    text = (Path(figures) / "verdict.md").read_text()
    lines = [text.splitlines()[0]] if text.startswith("Runs finished") else []
    for row in (line for line in text.splitlines() if line.startswith("| ") and not line.startswith("| cell")
                and not line.startswith("| density")):
        cells = [c.strip() for c in row.strip("|").split("|")]
        if len(cells) == 10:  # the learned test: cell, seeds, ..., learned?, did
            lines.append(f"  {cells[0]}: {cells[9]} (return {cells[2]}, - best constant {cells[6]})")
        elif len(cells) == 9 and cells[1] == "held-out evaluation return":
            lines.append(f"  {cells[0]}, held out: {cells[7]} (NoisyNet-MADQN - MADQN {cells[5]})")
    return "\n".join(["Has each learner learned, and which is better held out (figures' verdict.md):", *lines,
                      f"The full report (Table 2, metrics, verdict, Fig. 4, Fig. 5) is in {Path(figures)}/"])
