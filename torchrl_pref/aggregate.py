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
