"""Step 7, the confirmation's goals: what the safety screen set out to reach, whether each learner did, by how
much it fell short, and whether the look-ahead planner (`platoon.planner`) reaches it on the same scenes.

The safety screen (`platoon.safety_screen`) chooses the shield and the exploration; its confirmation is judged on
three goals (`Goals`), per density and learner, over the training seeds' held-out evaluations:

    collision   the mean over seeds of the collision rate with both safety layers off (the evaluation's
                unshielded twin; a scene without layers is its own) at most `collision_unshielded`
    learned     the learned test with the layers on (`learned.learned_test`: learner - the best constant platoon
                and learner - its start, the better of its untrained and pre-trained networks, both Student-t 95%
                intervals over seeds above 0)
    teacher     at the densities of `teacher_densities`, learner - the teacher (the scripted platoon), scene-paired
                per seed and averaged over seeds, at least 0 (its t interval beside it)

A goal missed says by how much: the collision rate above the bound, the lowest end of the learned test's
intervals that is not above 0, the return below the teacher's. And whether it could have been: the planner, on
the scenes it has played, collides unshielded at most as often as the bound, returns above the best constant
platoon (headroom to learn into) and at least the teacher's. The planner reads the simulator, so "it could" says
that the scene allows it, not that a learner can reach it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from platoon.ceiling import on_seeds
from platoon.learned import anecdote, best_constant
from platoon.scenes import DENSITIES
from platoon.stats import format_interval, scene_paired, t_interval


@dataclass(frozen=True)
class Goals:
    """The confirmation's goals, stated by the safety screen before its runs."""

    collision_unshielded: float = 0.10
    """the highest mean collision rate with both safety layers off, at every density"""
    teacher_densities: tuple[str, ...] = ("low",)
    """where the learner's return, layers on, should be at least its teacher's (the scripted platoon's)"""


def goal_row(evals: list[dict], policies: dict[str, dict], test: dict, density: str, planner: dict | None,
             planner_off: dict | None, goals: Goals = Goals()) -> dict:
    """One learner at one density: its seeds' held-out evaluations (final_eval.json), its scene's reference
    platoons, its learned test, the planner's summaries with the layers on and off (`ceiling.planner_summary`,
    None if unplayed) -> {"seeds", "collision", "learned", "shortfall", "teacher", "met", "planner"}."""
    collision = float(np.mean([e.get("unshielded", e)["collision_rate"] for e in evals]))
    # the lowest end of the learned test's intervals that is not above 0 (None: learned)
    ends = [interval[1] for interval in (test["vs_constant"], test["vs_start"]) if not interval[1] > 0]
    teacher = t_interval([scene_paired(e, policies["scripted"]) for e in evals])
    met = {"collision": collision <= goals.collision_unshielded, "learned": bool(test["learned"]),
           "teacher": teacher[0] >= 0 if density in goals.teacher_densities else None}
    reach = None
    if planner is not None:
        seeds = planner["seeds"]
        off = planner_off or planner  # a scene without layers is its own unshielded twin
        reach = {"scenes": len(seeds), "collision": off["collision_rate"],
                 "over_constant": planner["mean_return"] - on_seeds(policies[best_constant(policies)], seeds).mean(),
                 "over_teacher": planner["mean_return"] - on_seeds(policies["scripted"], seeds).mean()}
    return {"seeds": len(evals), "collision": collision, "learned": test["learned"],
            "shortfall": min(ends) if ends else None, "start": test["start"], "teacher": teacher, "met": met,
            "planner": reach}


def could(row: dict, goals: Goals = Goals()) -> str:
    """Whether the goals a row missed are within the planner's reach on the scenes it played."""
    missed = [g for g, ok in row["met"].items() if ok is False]
    if not missed:
        return "every goal met"
    reach = row["planner"]
    if reach is None:
        return "the planner has not played these scenes"
    value = {"collision": (reach["collision"] <= goals.collision_unshielded, f"{reach['collision']:.2f}"),
             "learned": (reach["over_constant"] > 0, f"{reach['over_constant']:+.1f} over the best constant"),
             "teacher": (reach["over_teacher"] >= 0, f"{reach['over_teacher']:+.1f} over the teacher")}
    parts = [f"{g}: {'yes' if value[g][0] else 'no'} ({value[g][1]})" for g in missed]
    return f"{'; '.join(parts)}; on {reach['scenes']} scene{'s' if reach['scenes'] != 1 else ''}"


def format_goals(rows: dict[tuple[str, str], dict], names: dict[str, str], goals: Goals = Goals()) -> str:
    """{(density, learner): goal_row} -> a markdown table, one row per learner and density; `names`: the learners'
    names as the report prints them."""
    teacher_at = ", ".join(goals.teacher_densities)
    lines = [f"| cell | seeds | collision rate, layers off (goal <= {goals.collision_unshielded:.2f}) | learned, "
             f"layers on (goal: yes) | learner - teacher [t 95%] (goal >= 0 at {teacher_at}) | goals met | could the "
             "missed ones be met? (the planner) |", "|" + "---|" * 7]
    for density in DENSITIES:
        for (d, learner), r in rows.items():
            if d != density:
                continue
            short = r["collision"] - goals.collision_unshielded
            collision = f"{r['collision']:.2f}: " + ("met" if r["met"]["collision"] else f"short by {short:.2f}")
            learned = ("yes" + anecdote(r["seeds"]) if r["learned"] else "no: 1 seed, no interval" if r["seeds"] < 2
                       else f"no: an interval reaches {r['shortfall']:+.1f}" if r["shortfall"] is not None else "no")
            teacher = format_interval(r["teacher"]) + {None: " (no goal here)", True: ": met"}.get(
                r["met"]["teacher"], f": short by {-r['teacher'][0]:.1f}")
            goals_set = [ok for ok in r["met"].values() if ok is not None]
            lines.append(f"| {density} / {names[learner]} | {r['seeds']} | {collision} | {learned} | {teacher} | "
                         f"{sum(goals_set)} of {len(goals_set)} | {could(r, goals)} |")
    return "\n".join(lines)
