"""Step 6, the statistics: intervals over training seeds, and pairing two policies scene by scene.

The training seed is the unit of replication: a run's held-out episodes are averaged first (scene by scene against
a reference driven on the same scenes), then every interval is over seeds. At n = 5 a 95% percentile bootstrap of a
mean covers only about 0.84-0.88 of the time; Student's t covers 0.95 for normal data (tests/test_study.py
simulates both). Two algorithms' seeds are independent groups: Welch's t, which does not assume equal variances.
This module imports nothing from the package.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import stats


def t_interval(values, level: float = 0.95) -> tuple[float, float, float]:
    """Mean of per-seed values and its Student-t interval (nan bounds with one seed):
        mean ± t_{n-1, (1+level)/2} s / √n,   s the sample standard deviation over the n seeds."""
    d = np.asarray(values, dtype=float)
    mean = float(d.mean())
    if len(d) < 2:
        return mean, float("nan"), float("nan")
    half = float(stats.t.ppf((1 + level) / 2, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)))
    return mean, mean - half, mean + half


def welch_interval(x, y, level: float = 0.95) -> tuple[float, float, float]:
    """mean(x) - mean(y) of two independent groups of per-seed values, with Welch's t interval (scipy's
    `ttest_ind(x, y, equal_var=False)`: Welch-Satterthwaite degrees of freedom); nan bounds with fewer than 2 seeds
    in a group, the difference itself when both groups are constant."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    diff = float(x.mean() - y.mean())
    if min(len(x), len(y)) < 2:
        return diff, float("nan"), float("nan")
    if x.var() + y.var() == 0:
        return diff, diff, diff
    ci = stats.ttest_ind(x, y, equal_var=False).confidence_interval(level)
    return diff, float(ci.low), float(ci.high)


def format_interval(interval: tuple[float, float, float], digits: int = 1) -> str:
    """(mean, low, high) -> "+6.0 [+1.0, +11.0]"; one seed has no interval: "+6.0 [1 seed: no interval]"."""
    mean, low, high = interval
    if math.isnan(low):
        return f"{mean:+.{digits}f} [1 seed: no interval]"
    return f"{mean:+.{digits}f} [{low:+.{digits}f}, {high:+.{digits}f}]"


def scene_paired(learner: dict, reference: dict) -> float:
    """One seed's d_k: the mean over scenes of (learner - reference) return, scene by scene. Both are evaluation
    dicts (`evaluation.evaluate`'s) on the same env seeds; with per-episode "returns" they are paired episode by
    episode, else (files written before those were kept) by their means. Different scenes raise ValueError."""
    seeds = [e.get("seeds", e.get("eval_seeds")) for e in (learner, reference)]
    if None not in seeds and list(seeds[0]) != list(seeds[1]):
        raise ValueError(f"cannot pair evaluations on different scenes ({seeds[0][:3]}... and {seeds[1][:3]}...)")
    if "returns" in learner and "returns" in reference:
        return float(np.mean(np.subtract(learner["returns"], reference["returns"])))
    return float(learner["mean_return"] - reference["mean_return"])
