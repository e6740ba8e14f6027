"""Aggregates over seeds as Agarwal et al. (2021) recommend, on ``rliable``.

The interquartile mean (IQM: the mean of the middle 50% of runs) with a stratified
bootstrap 95% interval, and the probability that a run of one method scores above a run
of another. rliable's bootstrap draws from numpy's global random generator, so each
call seeds it (``seed``): the same scores always give the same intervals. Needs the
``recipes`` extra (``rliable``).
"""

from __future__ import annotations

import numpy as np

from torchrl_pref._extras import require


def iqm_interval(
    scores: np.ndarray | list[float], reps: int = 20_000, seed: int = 0
) -> tuple[float, float, float]:
    """The IQM of ``scores`` (one per run; NaN left out) and its 95% bootstrap interval.

    Examples:
        >>> iqm, low, high = iqm_interval([1.0, 2.0, 3.0, 4.0, 100.0], reps=1000)
        >>> round(iqm, 2), low <= iqm <= high
        (3.0, True)
    """
    require("recipes", "rliable")
    from rliable import library as rly
    from rliable import metrics

    values = np.asarray(scores, dtype=float)
    values = values[~np.isnan(values)].reshape(-1, 1)
    if values.shape[0] == 0:
        return float("nan"), float("nan"), float("nan")
    np.random.seed(seed)  # noqa: NPY002  (rliable draws from numpy's global RNG)
    point, interval = rly.get_interval_estimates(
        {"x": values}, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps
    )
    return float(point["x"][0]), float(interval["x"][0, 0]), float(interval["x"][1, 0])


def probability_of_improvement(
    x: np.ndarray | list[float], y: np.ndarray | list[float], reps: int = 20_000, seed: int = 0
) -> tuple[float, float, float]:
    """P(a run of X scores above a run of Y; ties count half) and its 95% interval.

    Examples:
        >>> p, low, high = probability_of_improvement([3.0, 4.0, 5.0], [1.0, 2.0, 3.5], reps=1000)
        >>> round(p, 3)
        0.889
    """
    require("recipes", "rliable")
    from rliable import library as rly
    from rliable import metrics

    x = np.asarray(x, dtype=float).reshape(-1, 1)
    y = np.asarray(y, dtype=float).reshape(-1, 1)
    np.random.seed(seed)  # noqa: NPY002
    point, interval = rly.get_interval_estimates(
        {"xy": [x, y]}, metrics.probability_of_improvement, reps=reps
    )
    low, high = np.asarray(interval["xy"]).reshape(-1)
    return float(np.asarray(point["xy"]).reshape(-1)[0]), float(low), float(high)


def labels_to_reach(
    scores: np.ndarray, budgets: list[int], target: np.ndarray, reps: int = 20_000, seed: int = 0
) -> tuple[float, float, float]:
    """The fewest labels at which the IQM of ``scores`` reaches the IQM of ``target``, with its
    95% stratified bootstrap interval (rliable's bootstrap, percentiles that are budgets;
    ``inf``: not within the largest budget).

    Args:
        scores: ``[runs, len(budgets)]``, a method's score (e.g. held-out accuracy) per
            run and budget.
        budgets: the label budgets, increasing.
        target: ``[runs]``, the scores to reach (e.g. the baseline at its largest
            budget); resampled with the rest, so its uncertainty is in the interval.

    Examples:
        >>> scores = np.array([[0.6, 0.7, 0.8], [0.62, 0.72, 0.79], [0.58, 0.69, 0.81]])
        >>> labels_to_reach(scores, [50, 200, 1000], np.array([0.7, 0.71, 0.69]), reps=500)[0]
        200.0
    """
    require("recipes", "rliable")
    from rliable import library as rly
    from scipy.stats import trim_mean

    scores = np.asarray(scores, dtype=float)
    if scores.ndim != 2 or scores.shape[1] != len(budgets):
        raise ValueError(
            f"scores must be [runs, {len(budgets)}] (one column per budget), got {scores.shape}."
        )
    matrix = np.column_stack([scores, np.asarray(target, dtype=float)])

    def first_reaching(x: np.ndarray) -> np.ndarray:
        iqm = trim_mean(x, 0.25, axis=0)
        reached = np.nonzero(iqm[:-1] >= iqm[-1])[0]
        return np.array([float(budgets[reached[0]]) if reached.size else np.inf])

    bootstrap = rly.StratifiedBootstrap(matrix, seed=np.random.default_rng(seed))
    draws = bootstrap.apply(first_reaching, reps)[:, 0]
    # budgets are discrete and may be inf: percentiles that are drawn values, not blends
    low, high = np.percentile(draws, [2.5, 97.5], method="inverted_cdf")
    return float(first_reaching(matrix)[0]), float(low), float(high)
