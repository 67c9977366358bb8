"""Step 7, the figures: Fig. 4 (evaluation curves), the held-out metrics, Fig. 5 (a learned platoon overtaking),
and step 6's plots of the study's frontier and the exploration screen (paper §4, Fig. 4, Fig. 5).

Each function draws finished runs, or a screen's results, into one file and returns nothing; `platoon.compare.report`
and the `study` / `explore` commands call them. Fig. 5 is redrawn only when its `render_key` changes.
"""
from __future__ import annotations

import hashlib
import os
from importlib.metadata import version
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import animation

from platoon.env import make_env, rollout
from platoon.evaluation import EVAL_METRICS, LABELS, greedy_policy
from platoon.exploration import EXPLORATION, EXTENSION, SCREEN_DENSITIES, SCREEN_SETTINGS
from platoon.learned import best_constant
from platoon.madqn import ALGOS, load_network
from platoon.safety_screen import SHIELD, frontier
from platoon.scenes import DENSITIES
from platoon.stats import t_interval
from platoon.study import CLAUSES, LearnerTarget, pareto
from platoon.sweep import Run, pretrained_eval, untrained_eval
from platoon.tables import ALGO_NAMES, LEARNERS, final_evals, finished, read_csv, scene_range


def plot_eval_curves(runs: list[Run], path: Path) -> None:
    """Fig. 4: the greedy evaluation return during training, per density, mean and 95% CI band over seeds."""
    groups = finished(runs)
    fig, axes = plt.subplots(1, len(DENSITIES), figsize=(4.2 * len(DENSITIES), 3.4), sharey=True)
    for ax, density in zip(axes, DENSITIES):
        for algo, colour in zip(LEARNERS, ("tab:green", "tab:grey", "tab:purple")):
            group = groups.get((density, algo), [])
            if not group:
                continue
            tables = [read_csv(r.folder / "evals.csv") for r in group]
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
    groups = finished(runs)
    untrained = {key: [untrained_eval(r) for r in group] for key, group in groups.items()}
    pretrained = {key: evals for key, group in groups.items() if all(evals := [pretrained_eval(r) for r in group])}
    fig, axes = plt.subplots(-(-len(EVAL_METRICS) // 3), 3, figsize=(13, 3.2 * -(-len(EVAL_METRICS) // 3)))
    x = np.arange(len(DENSITIES))
    for ax, metric in zip(axes.flat, EVAL_METRICS):
        for k, (algo, colour) in enumerate(zip(LEARNERS, ("tab:green", "tab:grey", "tab:purple"))):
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
    for ax in axes.flat[len(EVAL_METRICS):]:
        ax.set_axis_off()
    fig.legend(*axes.flat[0].get_legend_handles_labels(), loc="lower center", ncol=7, fontsize=8, frameon=False)
    fig.suptitle(f"Held-out greedy evaluation (env seeds {scene_range(runs)}): learners (mean, Student-t 95% "
                 "interval over seeds, seeds as dots)\nbeside their untrained "
                 + ("and pre-trained " if pretrained else "")
                 + "networks and the reference platoons")
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
    q_net, config = load_network(run.folder / "network.pt")
    policy = greedy_policy(q_net)

    def episode(env, s):
        images, passed, lanes = [], [0], []  # passed[t]: HDVs passed after t decisions; lanes: each AV's lane

        def watched(env, obs):  # the scene before the first decision
            if not lanes:
                lanes.append(np.array([v.lane_index[2] for v in env.controlled_vehicles]))
                images.extend([env.render()] if env.render_mode else [])
            return policy(env, obs)

        for step in rollout(env, watched, s):
            passed.append(step.info["overtakes"])
            lanes.append(step.info["lanes"])
            images.extend([env.render()] if env.render_mode else [])
        return images, step.info, passed, np.array(lanes)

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


def render_key(run: Run) -> dict:
    """What Fig. 5 of a run depends on: the network's bytes, its settings, the view and the simulator's version.
    Pixels of the same episode can differ across machines (fonts, SDL builds), so an unchanged key is not
    redrawn, and a report run leaves the committed snapshots as they are."""
    return {"run": run.folder.as_posix(), "network_sha256": hashlib.sha256((run.folder / "network.pt").read_bytes())
            .hexdigest(), "view": VIEW, "highway_env": version("highway-env")}


# ----- step 6's plots ----------------------------------------------------------------------------------------
def plot_frontier(checks: dict[str, tuple[int, dict]], path: str | os.PathLike, title: str = "",
                  references: dict[str, dict] | None = None, target: LearnerTarget = LearnerTarget()) -> None:
    """The frontier as a scatter: per cell, cohesion against return - the best constant platoon's, coloured by
    the clauses of the target it meets, the Pareto front joined and named; the target's corner shaded; with
    `references` (a scene's reference platoons), the scripted platoon and the two-phase plan marked."""
    point = {c: (check["cohesion"][0], check["return - best constant"][0]) for c, (_, check) in checks.items()}
    marks = {}
    if references:
        constant = references[best_constant(references)]["mean_return"]
        marks = {p: (references[p]["cohesion"], references[p]["mean_return"] - constant)
                 for p in ("scripted", "two-phase")}
    ys = [y for _, y in [*point.values(), *marks.values()]] or [0.0]
    top = max(max(ys), target.over_best_constant) + 10
    fig, ax = plt.subplots(figsize=(9, 6))
    ax.fill_between([target.cohesion, 1.05], target.over_best_constant, top, color="tab:green", alpha=0.12,
                    label="the target's cohesion and return clauses")
    ax.axhline(0, color="grey", lw=0.8)
    met = [sum(bool(v[1]) for v in check.values()) for _, check in checks.values()]
    dots = ax.scatter([x for x, _ in point.values()], [y for _, y in point.values()], c=met, cmap="viridis", vmin=0,
                      vmax=len(CLAUSES), s=40, zorder=3)
    front = pareto(checks)
    ax.plot([point[c][0] for c in front], [point[c][1] for c in front], "--", color="tab:red", lw=1,
            label="Pareto front of the cells")
    for c in front:
        ax.annotate(c.split("-default+", 1)[-1], point[c], fontsize=7, xytext=(4, 3), textcoords="offset points")
    for (name, (x, y)), marker in zip(marks.items(), ("x", "^")):
        ax.scatter(x, y, marker=marker, color="tab:blue", s=60, zorder=4,
                   label={"scripted": "the scripted platoon", "two-phase": "the two-phase plan"}[name])
    fig.colorbar(dots, ax=ax, label="clauses of the target met")
    ax.set(xlim=(-0.05, 1.05), ylim=(min(ys) - 10, top), xlabel="cohesion (median over seeds)",
           ylabel="return - the best constant platoon's (median over seeds)", title=title)
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


EXPLORATION_AXES = {"noisynet": ("NoisyNet-MADQN", "σ0", "sigma0"),  # algo -> its name, axis label, field
                    "madqn": ("MADQN", "ε floor (decay over 100 episodes)", "eps_end")}


def plot_exploration(choice: dict[tuple[str, str], dict], diffs: dict[tuple[str, str, str, str], dict],
                     path: str | os.PathLike) -> None:
    """The screen as a figure: a row per setting, a panel per (algo, density); in each, per value of the
    exploration parameter, every training seed's mean over scenes of (learner - the best constant platoon) as a
    dot and their mean with its Student-t 95% interval; the value the rule chose in bold."""
    panels = [(a, d) for a in EXPLORATION for d in SCREEN_DENSITIES]
    settings = list(SCREEN_SETTINGS)
    fig, axes = plt.subplots(len(settings), len(panels), figsize=(3.6 * len(panels), 3.4 * len(settings)),
                             squeeze=False)
    for row, setting in zip(axes, settings):
        for ax, (algo, density) in zip(row, panels):
            values = [v for (s, d, a, v) in diffs if (s, d, a) == (setting, density, algo)]
            cells = {v: diffs[setting, density, algo, v] for v in values}
            name, label, field = EXPLORATION_AXES[algo]
            grids = {**EXPLORATION[algo], **{n: f for side in EXTENSION.values() for a, (n, f) in side.items()
                                             if a == algo}}
            ticks = [f"{grids[v][field]:g}" for v in values]
            for x, v in enumerate(values):
                per_seed = list(cells[v].values())
                ax.scatter(x + np.linspace(-0.12, 0.12, len(per_seed)), per_seed, s=14, color="tab:blue", alpha=0.7)
                if len(per_seed) >= 2:
                    mean, lo, hi = t_interval(per_seed)
                    ax.errorbar(x + 0.25, mean, yerr=[[mean - lo], [hi - mean]], fmt="o", color="black", capsize=3)
            ax.axhline(0, color="grey", lw=0.8)
            ax.set_xticks(range(len(values)), ticks)
            for tick, v in zip(ax.get_xticklabels(), values):
                if v == choice.get((setting, algo), {}).get("chosen"):
                    tick.set_fontweight("bold")
            ax.set(xlim=(-0.5, len(values) - 0.3), xlabel=label,
                   title=f"{setting} / {density} / {name}")
        row[0].set_ylabel("learner - best constant platoon")
    fig.suptitle("The exploration screen (training seeds as dots; mean and Student-t 95% interval in black; "
                 "the rule's choice in bold); it only chooses", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_safety_screen(result: dict, path: str | os.PathLike) -> None:
    """The safety screen as a figure, one panel per density: each finished cell at (its unshielded collision rate,
    learner - the best constant platoon with the layers on), means over its seeds with Student-t 95% intervals
    on both axes; colour: the algorithm, marker: the shield option; the frontier's safest cell circled."""
    colours, markers = dict(zip(ALGOS, ("tab:blue", "tab:orange"))), dict(zip(SHIELD, "osD"))
    safest = {d: row["cell"] for d, row in frontier(result).items()}
    fig, axes = plt.subplots(1, len(DENSITIES), figsize=(4.6 * len(DENSITIES), 4.0), squeeze=False)
    for ax, density in zip(axes[0], DENSITIES):
        for name, per_seed in result["metrics"].items():
            d, algo, shield, value = name.split("/")
            if d != density:
                continue
            (x, *xs), (y, *ys) = (t_interval([m[k] for m in per_seed.values()]) for k in ("collision", "vs_constant"))
            err = lambda mean, bounds: None if np.isnan(bounds[0]) else [[mean - bounds[0]], [bounds[1] - mean]]  # noqa
            ax.errorbar(x, y, xerr=err(x, xs), yerr=err(y, ys), fmt=markers[shield], color=colours[algo], ms=6,
                        capsize=2, alpha=0.8, label=f"{ALGO_NAMES[algo]}, {shield}, {value}")
            if name == safest.get(density):
                ax.scatter([x], [y], s=260, facecolors="none", edgecolors="black")
        ax.axhline(0, color="grey", lw=0.8)
        ax.set(title=f"{density} density", xlabel="unshielded collision rate", xlim=(-0.03, 1.03))
    axes[0][0].set_ylabel("learner - best constant platoon (layers on)")
    legend = {label: h for ax in axes[0] for h, label in zip(*ax.get_legend_handles_labels())}  # every cell once
    handles = list(legend.values())
    if handles:
        fig.legend(handles, list(legend), loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.suptitle("The safety screen (means over training seeds, Student-t 95% intervals; the safest cell circled); "
                 "it only chooses", fontsize=10)
    fig.tight_layout(rect=(0, 0.16 if handles else 0, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)
