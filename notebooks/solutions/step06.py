"""Worked solutions to the exercises of notebooks/06_what_makes_a_platoon_overtake.ipynb.

Every answer is computed with numpy, itertools and scipy's t quantile alone (no call of platoon.study);
tests/test_exercises.py checks each against scipy's bootstrap, platoon.study, scipy's exact permutation test and the
committed study results.
"""
import itertools

import numpy as np


# ----- Exercise 1: the exact bootstrap CI, and why 3 seeds give [min, max] ------------------------------------------
def exact_bootstrap_ci(differences, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): the mean of the per-seed differences and its exact percentile-bootstrap CI.

    A bootstrap resample draws n seeds with replacement: each of the n^n ordered index tuples has probability n^-n.
    Enumerate them all, take each tuple's mean, and read the quantiles of that discrete distribution as its
    inverse CDF (the smallest mean whose cumulative probability reaches the level), which is what scipy's random
    percentile bootstrap (stats.bootstrap, method="percentile", 9,999 resamples) converges to; the screens of step
    6 were first read with it, before the learned test moved to Student's t (study.t_interval).

    n = 3: the tuple (k, k, k) that repeats the lowest seed has probability 1/27 = 0.037 > 0.025, so the 2.5%
    quantile is that seed's value, and the 97.5% quantile the highest seed's: the 95% CI is [min, max]. With
    3 seeds, "the CI lies above 0" means "every seed is above 0". n = 2: 1/4, again [min, max]. n = 5: 1/3125 <
    0.025, so the CI lies inside the range, and narrower than the t interval (at n = 5 about 0.7 of its width:
    1.96 sqrt((n-1)/n) against t(0.975, 4) = 2.78), which is why it covers the true mean only about 84% of the
    time."""
    d = np.asarray(differences, dtype=float)
    n = len(d)
    if not 1 <= n <= 7:
        raise ValueError(f"enumerating n^n resamples is for 1-7 seeds, got {n}")
    tuples = np.array(list(itertools.product(range(n), repeat=n)))  # (n^n, n) seed indices
    means = d[tuples].mean(axis=1)
    low, high = np.quantile(means, [(1 - level) / 2, (1 + level) / 2], method="inverted_cdf")
    return float(d.mean()), float(low), float(high)


# ----- Exercise 2: how strong is a 3-seed test? An exact sign-flip test -----------------------------------------------
def sign_flip_p_value(differences) -> float:
    """One-sided exact p-value of "training changed nothing": under that null hypothesis each paired difference is
    as likely to be +d_k as -d_k, so the 2^n sign patterns are equally likely; p is the share of them whose mean
    is at least the observed mean.

    Three seeds, all positive: only the observed pattern reaches the observed mean, p = 1/8 = 0.125, the smallest
    p-value 3 seeds can give. The second screen's one learner, d = (+14.7, +21.3, +2.4) against every AV on LANE_LEFT,
    has exactly that: p = 0.125. If training did nothing, one screened cell in eight would still show three
    positive seeds against the constant platoon, so a 3-seed screen of dozens of cells names a candidate, not a
    result; the 5-seed comparison of step 7 (smallest p 1/32) is the candidate's test."""
    d = np.asarray(differences, dtype=float)
    signs = np.array(list(itertools.product((1.0, -1.0), repeat=len(d))))  # (2^n, n)
    flipped = (signs * d).mean(axis=1)
    observed = d.mean()
    return float(np.mean(flipped >= observed - 1e-12 * (1 + abs(observed))))


# ----- Exercise 3: the second screen's choice rule --------------------------------------------------------------
def finalist(rows: list[dict]) -> str:
    """The cell the second screen's choice rule picks from the screen. Each row: {"cell", "vs_constant": (mean,
    low, high) of learner - best constant, "learned": bool, "episodes", "deviations"}.

    Rank by the lower end of the CI of learner - best constant, highest first. The finalist is the top cell that
    passes the learned test; if none passes, the top cell. A tie (lower ends within 1 of the top one) goes to the
    cell with fewer episodes, then to the one with fewer deviations. On the committed screen (the `-default+`
    cells) one cell passes, so it is the finalist: low-noisynet-default+dqfd+av-flags+supervisor, lower end +2.4
    (below several non-learners' upper ends, but the only lower end above 0 among them)."""
    if not rows:
        raise ValueError("no rows to choose from")
    passing = [r for r in rows if r["learned"]]
    pool = passing or rows
    top = max(r["vs_constant"][1] for r in pool)
    tied = [r for r in pool if top - r["vs_constant"][1] <= 1]
    return min(tied, key=lambda r: (r["episodes"], r["deviations"], -r["vs_constant"][1]))["cell"]


# ----- Exercise 4: the learner target, clause by clause -------------------------------------------------------
def target_by_hand(evals: list[dict], refs: dict[str, dict], density: str) -> dict[str, tuple[float, bool | None]]:
    """The learner target (`study.LearnerTarget`) for one cell, from its runs' final_eval.json dicts and its
    scene's reference platoons ({policy: metrics}): {clause: (value, met)}, met None where the target sets no bound.
    The bounds are the target's: medians over seeds; return >= the best constant platoon's + 30 with the Student-t
    95% interval of the per-seed differences above 0; collisions <= 0.05 (judged on the unshielded twin where an
    evaluation has one);
    own-lane overtake rate >= 0.5 at low and >= 0.3 at high density (none at middle); cohesion >= 0.5; return >=
    85% of the scripted platoon's and above the two-phase plan's; the slowest run trains in <= 900 s. Count, over
    the committed cells, how many miss each clause, and look at cohesion among the cells whose return clause is
    closest to met."""
    from scipy.stats import t

    median = lambda key: float(np.median([e[key] for e in evals]))  # noqa: E731
    R = np.array([e["mean_return"] for e in evals], dtype=float)
    best = max(m["mean_return"] for p, m in refs.items() if p.startswith("constant:"))
    ret = float(np.median(R))
    d = R - best
    low = d.mean() - t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
    collisions = float(np.median([e.get("unshielded", e)["collision_rate"] for e in evals]))
    lane = {"low": 0.5, "high": 0.3}.get(density)
    scripted, plan = refs["scripted"]["mean_return"], refs["two-phase"]["mean_return"]
    wall = max(e["train_wall_s"] for e in evals)
    return {"return - best constant": (ret - best, ret - best >= 30 and low > 0),
            "collision rate": (collisions, collisions <= 0.05),
            "own-lane overtake rate": (median("own_lane_overtake_rate"),
                                       None if lane is None else median("own_lane_overtake_rate") >= lane),
            "cohesion": (median("cohesion"), median("cohesion") >= 0.5),
            "return / scripted": (ret / scripted, ret >= 0.85 * scripted),
            "return - two-phase plan": (ret - plan, ret > plan),
            "slowest run s": (wall, wall <= 900)}


# ----- Exercise 5: the exploration screen's rule, by hand ------------------------------------------------------
def exploration_score(root, comparison: str, screen: str, setting: str, algo: str, value: str, current: str,
                      seeds=range(5), statistic=np.mean) -> float | None:
    """The screen's score of one value: the mean over low and high density of `statistic` over seeds of (the
    seed's held-out mean return - the best constant platoon's on the same scenes). `comparison` is the setting's
    comparison folder (its references.json, and the runs of the `current` value), `screen` the screen's folder;
    None while a seed is missing. With statistic=np.median: does any complete choice change?"""
    import json
    from pathlib import Path

    per_density = []
    for density in ("low", "high"):
        refs = json.loads((Path(root) / comparison / "references.json").read_text())[density]["policies"]
        best = max(m["mean_return"] for p, m in refs.items() if p.startswith("constant:"))
        folder = (Path(root) / comparison / density / algo if value == current
                  else Path(root) / screen / setting / density / algo / value)
        files = [folder / f"seed{k}" / "final_eval.json" for k in seeds]
        if not all(f.exists() for f in files):
            return None
        per_density.append(statistic([json.loads(f.read_text())["mean_return"] - best for f in files]))
    return float(np.mean(per_density))
