"""Step 7, the comparison's tables and verdicts: Table 2, the held-out metrics, what the safety layers do, the
learner target, the learned test per cell, what the demonstrations, RL and the safety layers each did, and
NoisyNet-MADQN vs MADQN per density (paper §4, Table 2).

Every function reads finished runs of the comparison (`platoon.sweep.Run`, grouped by `finished`) and returns
markdown or the rows behind it; `platoon.compare.report` writes them. The training seed is the unit of
replication: Student's t for a mean and for the learned test, Welch's t for the difference of two algorithms
(`platoon.stats`). rliable's stratified bootstrap gives the IQM and the probability of improvement; a probability
near 0.5 means "no detectable difference", not "equal". Our reward scale is not the paper's (its simulator details
differ), so only orderings and ratios compare with its Table 2.
"""
from __future__ import annotations

import csv
import json
import os
import warnings
from pathlib import Path

import numpy as np

from platoon.evaluation import EVAL_METRICS, LABELS, summarise_episodes, training_seeds
from platoon.learned import best_constant, format_learned, learned_row
from platoon.madqn import ALGOS
from platoon.runs import write_json
from platoon.scenes import DENSITIES
from platoon.stats import format_interval, scene_paired, t_interval, welch_interval
from platoon.study import format_target_check, target_check
from platoon.sweep import Job, Run, final_eval, is_done, play_all, pretrained_eval, untrained_eval

# A comparison's learners: the paper's two algorithms and, where a confirmation asks whether the noise is what helps,
# NoisyNet-MADQN's network without its noise (σ0 = 0, `madqn.q_network`); a run's learner is its cell's last part.
LEARNERS = (*ALGOS, "noisefree")
ALGO_NAMES = {"noisynet": "NoisyNet-MADQN", "madqn": "MADQN", "noisefree": "noise-free (σ0 = 0)"}
SHORT_NAMES = {"noisynet": "NoisyNet", "madqn": "MADQN", "noisefree": "noise-free"}
# The paper's Table 2 (training reward per 40-episode interval; 2 seeds; its own reward scale).
PAPER_TABLE2 = {
    ("low", "noisynet"): (-14.31, 28.11, 36.03, 44.32, 52.51), ("low", "madqn"): (-5.02, 23.47, 28.02, 27.95, 33.48),
    ("middle", "noisynet"): (-6.13, 12.33, 34.38, 45.61, 50.53),
    ("middle", "madqn"): (-15.75, 28.51, 19.77, 17.48, 29.01),
    ("high", "noisynet"): (-4.48, 19.28, 33.52, 51.58, 52.34), ("high", "madqn"): (-19.13, 28.62, 26.60, 31.72, 31.29),
}
INTERVALS = 5


def read_csv(path: Path) -> list[dict]:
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
    rows = read_csv(run.folder / name)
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


def learner(run: Run) -> str:
    """A run's learner (`LEARNERS`): its cell's last part ("<density>/<learner>"), else its algorithm."""
    name = run.cell.rsplit("/", 1)[-1]
    return name if name in LEARNERS else run.config.algo


def finished(runs: list[Run]) -> dict[tuple[str, str], list[Run]]:
    """The finished runs per (density, learner), in the runs' order."""
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in runs:
        if is_done(run):
            groups.setdefault((run.config.density, learner(run)), []).append(run)
    return groups


def final_evals(group: list[Run]) -> list[dict]:
    return [final_eval(r) for r in group]


def scene_range(runs: list[Run]) -> str:
    """The held-out env seeds of the runs, as "first-last" (they share them: `plan` gives every run the same)."""
    return f"{runs[0].scenes[0]}-{runs[0].scenes[-1]}"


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
        for algo in LEARNERS:
            group = groups.get((density, algo), [])
            if not group:
                continue
            seeds += [r.seed for r in group if r.seed not in seeds]
            per_seed = np.array([interval_returns(r, source) for r in group])  # (seeds, INTERVALS)
            cells = []
            for column in per_seed.T:
                m, lo, hi = t_interval(column)
                cells.append(f"{m:.0f} [{lo:.0f}, {hi:.0f}]")
            paper = PAPER_TABLE2.get((density, algo), ("",))[-1]  # the paper has no noise-free learner
            lines.append(f"| {density} | {ALGO_NAMES[algo]} | {len(group)} | " + " | ".join(cells)
                         + (f" | {paper:.2f} |" if paper != "" else " | |"))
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
    lines = ["| density | policy | seeds | " + " | ".join(LABELS.get(m, m) for m in EVAL_METRICS) + " |",
             "|" + "---|" * (len(EVAL_METRICS) + 3)]

    def cell(key, values):
        m, lo, hi = t_interval(values)
        return _number(key, m) if np.isnan(lo) else f"{_number(key, m)} [{_number(key, lo)}, {_number(key, hi)}]"

    def row(density, name, evals):
        cells = [cell(k, [e.get(k, np.nan) for e in evals]) for k in EVAL_METRICS]
        return f"| {density} | {name} | {len(evals)} | " + " | ".join(cells) + " |"

    for density in DENSITIES:
        present = [a for a in LEARNERS if (density, a) in groups]
        lines += [row(density, ALGO_NAMES[a], final_evals(groups[(density, a)])) for a in present]
        lines += [row(density, f"untrained {ALGO_NAMES[a]} networks", [untrained_eval(r) for r in groups[(density, a)]])
                  for a in present]
        lines += [row(density, f"{ALGO_NAMES[a]} after pre-training", pretrained) for a in present
                  if all(pretrained := [pretrained_eval(r) for r in groups[(density, a)]])]
        policies = refs.get(density, {})
        best = best_constant(policies) if policies else None
        for policy, m in policies.items():
            name = f"{policy} (best constant)" if policy == best else policy
            values = " | ".join(_number(k, m.get(k, np.nan)) for k in EVAL_METRICS)
            lines.append(f"| {density} | {name} | | {values} |")
    return "\n".join(lines)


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
        for a in (a for a in LEARNERS if (density, a) in groups):
            group = groups[(density, a)]
            lines.append(row(density, ALGO_NAMES[a], final_evals(group)))
            lines.append(row(density, f"untrained {ALGO_NAMES[a]} networks", [untrained_eval(r) for r in group]))
            if all(pretrained := [pretrained_eval(r) for r in group]):
                lines.append(row(density, f"{ALGO_NAMES[a]} after pre-training", pretrained))
        for policy, metrics in refs.get(density, {}).items():
            twin = unshielded_refs.get(density, {}).get(policy)
            lines.append(row(density, policy, [metrics | ({"unshielded": twin} if twin else {})]))
    return "\n".join(lines)


def format_cost(runs: list[Run]) -> str:
    """What the comparison cost, per cell with finished runs: the mean over its runs of the training wall time
    (`train_wall_s`: Alg. 1's episodes, summed over resumes) and of the whole run (`this_call_s`: demonstrations,
    pre-training, training and every held-out evaluation, in the call that finished it), and the sum of the latter
    in hours; the last row sums every cell."""
    def row(name: str, evals: list[dict]) -> str:
        train, whole = ([e[k] for e in evals] for k in ("train_wall_s", "this_call_s"))
        return f"| {name} | {len(evals)} | {np.mean(train):.0f} | {np.mean(whole):.0f} | {sum(whole) / 3600:.2f} |"

    groups = finished(runs)
    cells = {f"{d} / {ALGO_NAMES[a]}": final_evals(groups[(d, a)]) for d in DENSITIES for a in LEARNERS
             if (d, a) in groups}
    lines = ["| cell | runs | training s per run | whole run s per run | whole runs, hours |", "|---|---|---|---|---|"]
    lines += [row(name, evals) for name, evals in cells.items()]
    every = [e for evals in cells.values() for e in evals]
    return "\n".join(lines + ([row("all", every)] if every else []))


def format_target(runs: list[Run], refs: dict[str, dict]) -> str:
    """The learner target (`study.LearnerTarget`) per density and algorithm with finished runs: each clause's median
    over seeds of the held-out evaluation against the density's reference platoons, and whether it is met."""
    groups = finished(runs)
    return format_target_check({f"{d} / {ALGO_NAMES[a]}": (len(groups[(d, a)]), target_check(
        final_evals(groups[(d, a)]), refs[d], d)) for d in DENSITIES for a in LEARNERS
        if (d, a) in groups and d in refs})


def learned_tests(runs: list[Run], refs: dict[str, dict]) -> dict[tuple[str, str], dict]:
    """Step 6's learned test per (density, algo) with finished runs: `learned.learned_row` against the density's
    reference platoons."""
    return {key: learned_row(group, refs[key[0]]) for key, group in finished(runs).items() if key[0] in refs}


def format_learned_tests(tests: dict[tuple[str, str], dict]) -> str:
    """The learned test per (density, algo) as `learned.format_learned`'s table, rows named "<density> / <algo>"."""
    return format_learned({f"{d} / {ALGO_NAMES[a]}": tests[(d, a)]
                           for d in DENSITIES for a in LEARNERS if (d, a) in tests})


def contributions(runs: list[Run]) -> dict[tuple[str, str], dict]:
    """What each part did, per (density, learner) with finished runs, held out. Per training seed k, scene-paired
    (`stats.scene_paired`), with U, P, L the untrained, pre-trained and trained networks and L' the trained one
    unshielded:
        demonstrations_k = R_k(P) - R_k(U),   RL_k = R_k(L) - R_k(P or U),   layers_k = R_k(L) - R_k(L'),
    so demonstrations_k + RL_k = R_k(L) - R_k(U); each the mean with its Student-t interval over seeds
    (`stats.t_interval`). A run without P (no demonstrations, or trained before P was saved: "demos" says which)
    has demonstrations None and RL from U; a scene without safety layers has no L' (layers None)."""
    rows = {}
    for key, group in finished(runs).items():
        trained, untrained = final_evals(group), [untrained_eval(r) for r in group]
        pretrained = [pretrained_eval(r) for r in group]
        pretrained = pretrained if all(pretrained) else None
        off = [e.get("unshielded") for e in trained]
        off = off if all(off) else None
        mean = lambda evals, k="mean_return": float(np.mean([e[k] for e in evals]))  # noqa: E731
        rows[key] = {
            "seeds": len(group), "demos": group[0].config.demo_episodes > 0, "untrained": mean(untrained),
            "pretrained": mean(pretrained) if pretrained else None, "learner": mean(trained),
            "unshielded": mean(off) if off else None,
            "demonstrations": t_interval([scene_paired(p, u) for p, u in zip(pretrained, untrained)])
            if pretrained else None,
            "rl": t_interval([scene_paired(e, s) for e, s in zip(trained, pretrained or untrained)]),
            "layers": t_interval([scene_paired(e, o) for e, o in zip(trained, off)]) if off else None,
            "collision_rate": mean(trained, "collision_rate"),
            "collision_rate_unshielded": mean(off, "collision_rate") if off else None}
    return rows


def format_contributions(rows: dict[tuple[str, str], dict]) -> str:
    """`contributions` as a table, one row per (density, learner) in the course's order."""
    lines = ["| cell | seeds | untrained | after pre-training | learner | learner, unshielded | demonstrations: "
             "pre-trained - untrained [95% t] | RL: learner - where RL started [95% t] | the layers: learner - "
             "unshielded [95% t] | collision rate, unshielded -> with the layers |", "|" + "---|" * 10]
    for d, a in ((d, a) for d in DENSITIES for a in LEARNERS if (d, a) in rows):
        r = rows[(d, a)]
        saved = r["pretrained"] is not None
        pretrained, demonstrations = ((f"{r['pretrained']:.1f}", format_interval(r["demonstrations"])) if saved else
                                      ("not saved", "in RL's column") if r["demos"] else ("no demonstrations", "-"))
        unshielded, layers, collisions = ((f"{r['unshielded']:.1f}", format_interval(r["layers"]),
                                           f"{r['collision_rate_unshielded']:.2f} -> {r['collision_rate']:.2f}")
                                          if r["layers"] is not None else ("no layers", "-",
                                                                           f"{r['collision_rate']:.2f}"))
        start = "pre-trained" if saved else "untrained, with the demonstrations" if r["demos"] else "untrained"
        lines.append(f"| {d} / {ALGO_NAMES[a]} | {r['seeds']} | {r['untrained']:.1f} | {pretrained} | "
                     f"{r['learner']:.1f} | {unshielded} | {demonstrations} | {format_interval(r['rl'])} ({start}) | "
                     f"{layers} | {collisions} |")
    return "\n".join(lines)


def what_is_compared(tests: dict[tuple[str, str], dict], density: str, pair: tuple[str, str] = ALGOS) -> str:
    """What the verdict of `pair` (NoisyNet-MADQN vs MADQN) at a density compares: two learners, a learner and a
    non-learner, or two non-learners (by the learned test; "untested" without it)."""
    if not all((density, a) in tests for a in pair):
        return "untested"
    winners = [ALGO_NAMES[a] for a in pair if tests[(density, a)]["learned"]]
    if len(winners) == 1:
        return f"a learner ({winners[0]}) and a non-learner"
    return "two learners" if winners else "two non-learners"


def verdicts(runs: list[Run], reps: int = 2000, tests: dict | None = None, pair: tuple[str, str] = ALGOS
             ) -> list[dict]:
    """Per density with both learners of `pair` finished (NoisyNet-MADQN vs MADQN, or vs its noise-free network):
    the first against the second on the last-interval training return and on the held-out evaluation return; with
    `tests` (`learned`), what the comparison compares."""
    groups, rows = finished(runs), []
    for density in DENSITIES:
        x, y = groups.get((density, pair[0])), groups.get((density, pair[1]))
        if not (x and y):
            continue
        for score, get in (("last-interval training return", lambda g: [interval_returns(r)[-1] for r in g]),
                           ("held-out evaluation return", lambda g: [e["mean_return"] for e in final_evals(g)])):
            sx, sy = get(x), get(y)
            diff, lo, hi = welch_interval(sx, sy)
            verdict = ("undecided (1 seed)" if np.isnan(lo) else f"{ALGO_NAMES[pair[0]]} better" if lo > 0 else
                       f"{ALGO_NAMES[pair[1]]} better" if hi < 0 else "no clear difference")
            rows.append({"density": density, "score": score, "pair": tuple(pair), "seeds": (len(sx), len(sy)),
                         "x": float(np.mean(sx)), "y": float(np.mean(sy)), "diff": diff, "diff_ci": (lo, hi),
                         "verdict": verdict, "compares": what_is_compared(tests or {}, density, pair)}
                        | rliable_scores(sx, sy, reps))
    return rows


def format_verdicts(rows: list[dict]) -> str:
    """`verdicts`' rows (one pair) as a table."""
    x, y = rows[0]["pair"] if rows else ALGOS
    lines = [f"| density | score | seeds | {ALGO_NAMES[x]} mean (IQM [CI]) | {ALGO_NAMES[y]} mean (IQM [CI]) | "
             f"difference [95% CI] | P({SHORT_NAMES[x]} > {SHORT_NAMES[y]}) [CI] | verdict | compares |",
             "|" + "---|" * 9]
    for r in rows:
        lo, hi = r["diff_ci"]
        lines.append(
            f"| {r['density']} | {r['score']} | {r['seeds'][0]}+{r['seeds'][1]} | {r['x']:.0f} "
            f"({r['iqm_x']:.0f} [{r['iqm_x_ci'][0]:.0f}, {r['iqm_x_ci'][1]:.0f}]) | {r['y']:.0f} "
            f"({r['iqm_y']:.0f} [{r['iqm_y_ci'][0]:.0f}, {r['iqm_y_ci'][1]:.0f}]) | "
            f"{format_interval((r['diff'], lo, hi))} "
            f"| {r['poi']:.2f} [{r['poi_ci'][0]:.2f}, {r['poi_ci'][1]:.2f}] | {r['verdict']} | "
            f"{r.get('compares', 'untested')} |")
    return "\n".join(lines)
