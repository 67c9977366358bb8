"""Worked solutions to the exercises of notebooks/07_three_density_comparison.ipynb.

Every answer is computed with numpy, itertools and the csv module alone (no call of platoon.compare or rliable);
tests/test_exercises.py checks each against rliable itself, scipy (trim_mean, bootstrap, mannwhitneyu) and
platoon.compare on the committed paper-literal runs.
"""
import csv
import itertools
from pathlib import Path

import numpy as np


# ----- Exercise 1: the interquartile mean -----------------------------------------------------------------------------
def iqm(scores) -> float:
    """The interquartile mean: sort the n scores, drop floor(n/4) from each end, average the rest (rliable's
    `aggregate_iqm` is scipy's `trim_mean(scores, 0.25)`, which cuts the same count). n = 5: the middle three;
    n = 4: the middle two; n = 3 or fewer: nothing is cut, the IQM is the mean."""
    x = np.sort(np.asarray(scores, dtype=float).ravel())
    cut = len(x) // 4
    return float(x[cut: len(x) - cut].mean())


# ----- Exercise 2: the exact bootstrap CI of the IQM over 5 seeds ---------------------------------------------------
def exact_iqm_ci(scores, level: float = 0.95) -> tuple[float, float]:
    """(low, high): the exact percentile-bootstrap CI of the IQM, from all n^n equally likely resamples of the n
    seeds (n <= 7), each quantile read as the inverse CDF of that discrete distribution; rliable's stratified
    bootstrap with one task (`compare.rliable_scores`, 2,000 random resamples) converges to it.

    With 5 seeds the IQM of a resample is the mean of its middle three values, and only 126 distinct multisets
    exist. A resample whose middle three all lie at or below the second-lowest seed x_(2) needs 4 or 5 of its
    5 draws from the two lowest seeds: probability 5 (2/5)^4 (3/5) + (2/5)^5 = 0.087 > 0.025. So the lower end
    always lies between the lowest seed and the second-lowest, and the upper end between the second-highest and
    the highest: one seed more or less moves the CI by a whole gap between seeds."""
    x = np.asarray(scores, dtype=float)
    n = len(x)
    if not 1 <= n <= 7:
        raise ValueError(f"enumerating n^n resamples is for 1-7 seeds, got {n}")
    resamples = np.sort(x[np.array(list(itertools.product(range(n), repeat=n)))], axis=1)  # (n^n, n), sorted
    cut = n // 4
    values = resamples[:, cut: n - cut].mean(axis=1)
    low, high = np.quantile(values, [(1 - level) / 2, (1 + level) / 2], method="inverted_cdf")
    return float(low), float(high)


# ----- Exercise 3: the probability of improvement ---------------------------------------------------------------------
def probability_of_improvement(x, y) -> float:
    """P(X > Y): over all n x m pairs of a run of X and a run of Y, the share in which X's score is higher, ties
    counting one half. It is the Mann-Whitney U statistic of X divided by n m; 5 seeds each give 25 pairs, so it
    moves in steps of 0.02 (0.04 without ties)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    wins = sum(1.0 if a > b else 0.5 if a == b else 0.0 for a in x for b in y)
    return wins / (len(x) * len(y))


# ----- Exercise 4: Table 2's last-interval ratio, from the CSV logs ---------------------------------------------------
def last_interval_ratio(results, density: str, first: int = 161, last: int = 200) -> tuple[float, float, float]:
    """(NoisyNet-MADQN's mean, MADQN's mean, their ratio) of the training return over episodes first..last
    (Table 2's last interval: 161-200 of 200), read from `<results>/<density>/<algo>/seed<k>/episodes.csv` with the
    csv module: per seed the mean over the interval's episodes, then the mean over every seed that has a
    final_eval.json (a finished run). The paper's ratios are 52.51 / 33.48 = 1.57 (low), 1.74 (middle) and
    1.67 (high); the committed paper-literal grid gives 0.35 at low density (MADQN ahead)."""
    means = []
    for algo in ("noisynet", "madqn"):
        per_seed = []
        for run in sorted(Path(results, density, algo).glob("seed*")):
            if not (run / "final_eval.json").exists():
                continue
            with open(run / "episodes.csv", newline="") as f:
                returns = [float(row["return"]) for row in csv.DictReader(f) if first <= int(row["episode"]) <= last]
            per_seed.append(sum(returns) / len(returns))
        if not per_seed:
            raise FileNotFoundError(f"no finished run of {algo} under {Path(results, density)}")
        means.append(sum(per_seed) / len(per_seed))
    return means[0], means[1], means[0] / means[1]
