"""Intervals and paired tests against cases computed by hand (evaluation.stats)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats as sps

from evaluation.stats import bootstrap_mean, bootstrap_rmse, paired_comparison, rank_biserial


def test_pooled_rmse_of_two_recordings_and_its_interval() -> None:
    # recordings with sums of squares 0 and 4 over one frame each: pooled sqrt(4 / 2); a
    # resample holds (0, 0) -> 0, (4, 4) -> 2 or one of each -> sqrt 2, with probabilities
    # 1/4, 1/4, 1/2: the 95 % percentile interval is [0, 2]
    ci = bootstrap_rmse([[0.0, 4.0]], [[1, 1]], n_boot=4000, seed=1)
    assert ci.value == pytest.approx(math.sqrt(2.0))
    assert (ci.low, ci.high) == (0.0, 2.0)
    assert ci.n_units == 2


def test_pooled_rmse_weights_recordings_by_frames() -> None:
    ci = bootstrap_rmse([[9.0, 1.0]], [[1, 9]], n_boot=200)
    assert ci.value == pytest.approx(math.sqrt(10.0 / 10.0))
    flat = bootstrap_rmse([[2.0, 2.0, 2.0]], [[2, 2, 2]], n_boot=200)
    assert flat.low == flat.value == flat.high == pytest.approx(1.0)


def test_the_seed_is_a_cluster() -> None:
    """Recordings of one seed share a lab: two seeds whose recordings agree inside each seed
    but not across give the seed-level spread, not the narrower one of 16 independent units."""
    values = [[0.0] * 8, [10.0] * 8]
    nested = bootstrap_mean(values, n_boot=4000, seed=2)
    assert nested.value == 5.0 and (nested.low, nested.high) == (0.0, 10.0)
    flat = bootstrap_mean([[0.0] * 8 + [10.0] * 8], n_boot=4000, seed=2)
    assert 1.0 < flat.low < 4.0 and 6.0 < flat.high < 9.0


def test_one_seed_bootstrap_agrees_with_scipy() -> None:
    x = np.random.default_rng(3).normal(size=40)
    ours = bootstrap_mean([x], n_boot=8000, seed=4)
    ref = sps.bootstrap((x,), np.mean, n_resamples=8000, method="percentile",
                        random_state=np.random.default_rng(5)).confidence_interval
    assert ours.low == pytest.approx(ref.low, abs=0.03)
    assert ours.high == pytest.approx(ref.high, abs=0.03)


def test_wilcoxon_and_effect_size_by_hand() -> None:
    # A better on every one of 5 units: W- = 0, exact two-sided p = 2 / 2^5 = 0.0625 (not
    # significant at 0.05); rank-biserial +1; geometric-mean ratio exp(-(1+2+3+4+5)/5)
    a = [[1.0] * 5]
    b = [[math.exp(k) for k in range(1, 6)]]
    c = paired_comparison(a, b, n_boot=500)
    assert c.p_value == pytest.approx(0.0625)
    assert c.effect == pytest.approx(1.0)
    assert (c.wins_a, c.wins_b, c.n_units) == (5, 0, 5)
    assert c.ratio.value == pytest.approx(math.exp(-3.0))
    assert c.verdict == "tie"
    # six units: p = 2 / 64 = 0.03125 -> A
    c6 = paired_comparison([[1.0] * 6], [[math.exp(k) for k in range(1, 7)]], n_boot=500)
    assert c6.p_value == pytest.approx(0.03125) and c6.verdict == "A"
    # swapped: B
    swapped = paired_comparison([[math.exp(k) for k in range(1, 7)]], [[1.0] * 6], n_boot=500)
    assert swapped.verdict == "B" and swapped.effect == pytest.approx(-1.0)


def test_balanced_signs_are_a_tie() -> None:
    # log ratios -1, -2, +3: ranks 1, 2 (A better) and 3 (B better): W+ = W- = 3, effect 0;
    # the exact two-sided p for n = 3 at W = 3 is 2 * 4/8 = 1
    a = [[1.0, 1.0, math.exp(3.0)]]
    b = [[math.e, math.exp(2.0), 1.0]]
    c = paired_comparison(a, b, n_boot=500)
    assert c.effect == pytest.approx(0.0) and c.p_value == pytest.approx(1.0)
    assert c.verdict == "tie" and (c.wins_a, c.wins_b) == (2, 1)
    assert rank_biserial(np.array([1.0, -2.0, 0.0])) == pytest.approx((1 - 2) / 3)


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError):
        paired_comparison([[1.0, 2.0]], [[1.0]])
    with pytest.raises(ValueError):
        paired_comparison([[0.0]], [[1.0]])
    with pytest.raises(ValueError):
        bootstrap_rmse([[1.0]], [[0]])
    with pytest.raises(ValueError):
        bootstrap_mean([])
