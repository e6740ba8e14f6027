"""torchrl_pref.studies.aggregate: rliable's IQM, intervals and probability of improvement."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from torchrl_pref.studies.aggregate import iqm_interval, probability_of_improvement


def test_iqm_is_the_mean_of_the_middle_half_with_a_reproducible_interval():
    scores = np.array([93.0, 91.0, -40.0, 88.0, 95.0, 90.0, -85.0, 87.0, 92.0, 70.0])
    iqm, low, high = iqm_interval(scores, reps=2000)
    assert iqm == pytest.approx(stats.trim_mean(scores, 0.25))
    assert low < iqm < high and low >= scores.min() and high <= scores.max()
    assert iqm_interval(scores, reps=2000) == (iqm, low, high)  # seeded: the same interval
    continuous = np.random.default_rng(0).normal(size=50)
    assert iqm_interval(continuous, reps=2000, seed=1) != iqm_interval(continuous, reps=2000)


def test_nan_scores_are_left_out_and_no_scores_give_nan():
    with_nan = iqm_interval([1.0, 2.0, float("nan"), 3.0, 4.0], reps=500)
    assert with_nan == iqm_interval([1.0, 2.0, 3.0, 4.0], reps=500)
    assert all(math.isnan(v) for v in iqm_interval([float("nan")], reps=10))


def test_probability_of_improvement_counts_pairs_and_ties_half():
    x, y = [5.0, 5.0, 1.0, 9.0], [5.0, 2.0, 3.0]
    wins = np.mean([[float(a > b) + 0.5 * float(a == b) for b in y] for a in x])
    p, low, high = probability_of_improvement(x, y, reps=2000)
    assert p == pytest.approx(wins)
    assert 0.0 <= low <= p <= high <= 1.0
    assert probability_of_improvement(y, x, reps=100)[0] == pytest.approx(1 - wins)


def test_labels_to_reach_finds_the_first_budget_at_the_target_and_says_when_none_does():
    from torchrl_pref.studies.aggregate import labels_to_reach

    rng = np.random.default_rng(0)
    budgets = [50, 100, 200, 500, 1000]
    means = np.array([0.55, 0.6, 0.7, 0.8, 0.85])
    scores = means + 0.01 * rng.standard_normal((10, 5))
    target = 0.7 + 0.01 * rng.standard_normal(10)
    point, low, high = labels_to_reach(scores, budgets, target, reps=2000)
    assert point in (200.0, 500.0) and low <= point <= high
    assert low >= 100 and high <= 500  # tight scores: the interval stays near 200
    never = labels_to_reach(scores - 0.5, budgets, target, reps=500)
    assert never[0] == float("inf")
    with pytest.raises(ValueError, match=r"scores must be \[runs, 5\]"):
        labels_to_reach(scores[:, :3], budgets, target)
