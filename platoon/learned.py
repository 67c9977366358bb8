"""Step 6, has it learned? The reference platoons of a scene, and the learned test.

A trained network is read against the trivial platoons of its own scene (`evaluation.REFERENCE_POLICIES`): each
constant platoon (every AV on one meta-action, every step), random actions, the scripted platoon, the two-phase
plan; and against its own start: the untrained network and, with demonstrations, the pre-trained one. A cell has
learned only if its held-out return beats the best constant platoon and the better of its seeds' untrained and
pre-trained networks, scene by scene (`stats.scene_paired`), with the Student-t 95% interval over training seeds
of the per-seed difference above 0 (`stats.t_interval`). `references` caches the reference platoons per scene in
`<out>/references.json`.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from platoon.evaluation import HELD_OUT_SEEDS, REFERENCE_POLICIES, summarise_episodes
from platoon.madqn import TrainConfig
from platoon.runs import RunFileError, read_json, write_json
from platoon.scenes import DEFAULT_ENV_CONFIG
from platoon.stats import format_interval, scene_paired, t_interval
from platoon.sweep import Job, Run, final_eval, play_all, pretrained_eval, stale, untrained_eval

CLAIM_SEEDS = 5  # the fewest training seeds a claim about learning rests on; fewer make an anecdote


def references(cells: dict[str, dict], out: str | os.PathLike, seeds=HELD_OUT_SEEDS, workers: int | None = None,
               progress: bool = True) -> dict[str, dict]:
    """The reference platoons (REFERENCE_POLICIES: scripted, random, each constant action) in each cell's scene
    (density and env_config), on the same held-out seeds as the learners -> {cell: {policy: metrics}}. Cached in
    `<out>/references.json` with each cell's scene; a policy is evaluated once per scene, and again only when the
    cache lacks it (or a metric `evaluate` now reports)."""
    path = Path(out) / "references.json"
    before = path.read_text() if path.exists() else ""
    saved = _read_references(path)
    complete = lambda metrics: not stale(metrics)  # noqa: E731
    known = {}  # (scene, policy) -> metrics already cached for any cell of that scene
    for entry in saved.values():
        for policy, metrics in entry.get("policies", {}).items():
            if complete(metrics) and "scene" in entry:
                known[json.dumps(entry["scene"], sort_keys=True), policy] = metrics
    jobs, todo = [], {}  # todo: (scene, policy) -> the cells waiting for it
    for name, values in cells.items():
        scene = json.loads(json.dumps({"density": values.get("density", TrainConfig.density),
                                       "env_config": values.get("env_config", DEFAULT_ENV_CONFIG),
                                       "seeds": [int(s) for s in seeds]}))
        key = json.dumps(scene, sort_keys=True)
        kept = saved.get(name, {}).get("policies", {}) if saved.get(name, {}).get("scene") == scene else {}
        # an entry being brought up to date keeps its old metrics until the new ones replace them (a crash loses none)
        saved[name] = {"scene": scene, "policies": kept | {p: known[key, p] for p in REFERENCE_POLICIES
                                                           if (key, p) in known}}
        for policy in (p for p in REFERENCE_POLICIES if (key, p) not in known):
            if (key, policy) not in todo:
                jobs.append(Job(policy, scene["density"], scene["env_config"], tuple(scene["seeds"])))
            todo.setdefault((key, policy), []).append(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    for ((_, policy), names), rows in zip(todo.items(), play_all(jobs, workers, progress)):
        for name in names:
            saved[name]["policies"][policy] = summarise_episodes(rows)
        write_json(path, saved)  # as each policy finishes: a crash keeps the finished ones
    if json.dumps(saved, indent=2) != before:
        write_json(path, saved)
    return {name: {p: saved[name]["policies"][p] for p in REFERENCE_POLICIES} for name in cells}


def _read_references(path: Path) -> dict:
    """references.json, checked: {cell: {"scene": {...}, "policies": {policy: metrics with a finite mean_return}}}
    ({} if there is none; an entry may lack either key); RunFileError naming the file otherwise."""
    if not path.exists():
        return {}
    saved = read_json(path)
    for name, entry in saved.items():
        policies = entry.get("policies", {}) if isinstance(entry, dict) else None
        ok = isinstance(entry, dict) and isinstance(entry.get("scene", {}), dict) and isinstance(policies, dict)
        ok = ok and all(isinstance(m, dict) and isinstance(m.get("mean_return"), (int, float))
                        and math.isfinite(m["mean_return"]) for m in policies.values())
        if not ok:
            raise RunFileError(f"{path}: the entry {name!r} is not a scene and its policies' metrics; delete the file "
                               "to have the references computed again")
    return saved


def read_references(out: str | os.PathLike) -> dict[str, dict]:
    """The cached reference platoons of a results folder, computing nothing -> {cell: {policy: metrics}} ({} if
    there is no cache yet)."""
    return {name: entry["policies"] for name, entry in _read_references(Path(out) / "references.json").items()
            if "policies" in entry}


def best_constant(policies: dict[str, dict]) -> str:
    """The constant platoon with the highest held-out return among a scene's reference policies."""
    return max((p for p in policies if p.startswith("constant:")), key=lambda p: policies[p]["mean_return"])


# ----- the learned test --------------------------------------------------------------------------------------
def learned_test(learner: list[dict], constant: dict, untrained: list[dict],
                 pretrained: list[dict] | None = None) -> dict:
    """The learned test. `learner`, `untrained`, `pretrained`: held-out evaluations per training seed, in seed order
    (the trained network, the one it started from, the one DQfD pre-training gave; None without demonstrations);
    `constant`: the best constant platoon's, on the same scenes. The start is the better (higher mean return) of
    untrained and pretrained. Per seed k, scene-paired (`scene_paired`):
        d_k = R_k(trained) - R(constant),   d'_k = R_k(trained) - R_k(start),
    learned iff the Student-t 95% interval over seeds (`t_interval`) of mean(d) and of mean(d') both lie above 0."""
    starts = {"untrained": untrained, **({"pre-trained": pretrained} if pretrained else {})}
    for name, evals in starts.items():
        if len(evals) != len(learner):
            raise ValueError(f"need one {name} evaluation per learner seed, got {len(evals)} for {len(learner)}")
    mean = lambda evals: float(np.mean([e["mean_return"] for e in evals]))  # noqa: E731
    start = max(starts, key=lambda name: mean(starts[name]))
    vs = {name: t_interval([scene_paired(a, b) for a, b in zip(learner, evals)]) for name, evals in starts.items()}
    vs_constant = t_interval([scene_paired(e, constant) for e in learner])
    return {"seeds": len(learner), "learner": mean(learner), "constant": float(constant["mean_return"]),
            "untrained": mean(untrained), "pretrained": mean(pretrained) if pretrained else None, "start": start,
            "vs_constant": vs_constant, "vs_untrained": vs["untrained"], "vs_pretrained": vs.get("pre-trained"),
            "vs_start": vs[start], "learned": bool(vs_constant[1] > 0 and vs[start][1] > 0)}


def learned_or_imitated(test: dict, teacher: float) -> str:
    """"learned" (the learned test passed); "imitated": it has demonstrations, its return is below its teacher's
    (`teacher`, the scripted platoon's return on the same scenes) and not above its own pre-trained network (the
    interval of learner - pre-trained reaches 0); else "not learned". One seed has no interval: "undecided"; fewer
    than CLAIM_SEEDS say so (`anecdote`)."""
    if test["seeds"] < 2:
        return "undecided (1 seed)"
    if test["learned"]:
        return "learned" + anecdote(test["seeds"])
    if test["vs_pretrained"] is not None and test["learner"] < teacher and not test["vs_pretrained"][1] > 0:
        return "imitated" + anecdote(test["seeds"])
    return "not learned" + anecdote(test["seeds"])


def anecdote(seeds: int) -> str:
    """What a verdict on `seeds` training seeds adds to its label: nothing from CLAIM_SEEDS on, else that it is an
    anecdote."""
    return "" if seeds >= CLAIM_SEEDS else f" ({seeds} seeds: an anecdote, a claim needs {CLAIM_SEEDS})"


def learned_row(group: list[Run], policies: dict[str, dict]) -> dict:
    """The learned test of one group of finished runs (one cell, its seeds) against its scene's references, and
    what the runs did (`learned_or_imitated`, the scripted platoon the teacher)."""
    best = best_constant(policies)
    pretrained = [pretrained_eval(r) for r in group]
    test = learned_test([final_eval(r) for r in group], policies[best], [untrained_eval(r) for r in group],
                        pretrained if all(pretrained) and pretrained else None)
    return test | {"best_constant": best, "did": learned_or_imitated(test, policies["scripted"]["mean_return"])}


def format_learned(rows: dict[str, dict]) -> str:
    """{name: learned_row} -> a markdown table: the returns, the scene-paired differences with their Student-t 95%
    intervals over seeds, the verdict and what the runs did."""
    lines = ["| cell | seeds | learner return | best constant platoon (return) | untrained networks | after "
             "pre-training | learner - best constant [95% t] | learner - its start [95% t] | learned? | did |",
             "|" + "---|" * 10]
    for name, r in rows.items():
        pre = "n/a" if r["pretrained"] is None else f"{r['pretrained']:.1f}"
        lines.append(f"| {name} | {r['seeds']} | {r['learner']:.1f} | {r['best_constant']} ({r['constant']:.1f}) | "
                     f"{r['untrained']:.1f} | {pre} | {format_interval(r['vs_constant'])} | "
                     f"{format_interval(r['vs_start'])} ({r['start']}) | "
                     f"{'yes' if r['learned'] else 'no'} | {r.get('did', '')} |")
    return "\n".join(lines)
