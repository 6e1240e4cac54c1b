"""Statistics for verdicts: confidence intervals over recordings and seeds, paired tests.

A pooled RMSE is a ratio of sums over recordings, dominated by the few that drift; and recordings
simulated from one dataset seed share a lab (array, capsule, cameras). So the unit of
resampling is the recording, nested in its dataset seed:

- :func:`bootstrap_rmse` gives the pooled RMSE and its percentile interval by a two-stage
  cluster bootstrap (seeds with replacement, then recordings with replacement inside each
  drawn seed; the pooled statistic recomputed from per-recording sums of squared errors and
  frame counts). With one seed it is the ordinary bootstrap over recordings.
- :func:`paired_comparison` decides "A beats B" over paired units (recording x seed, the same
  frames for both): the Wilcoxon signed-rank test on the per-unit log RMSE ratio
  (``scipy.stats.wilcoxon``, exact for small samples), the matched-pairs rank-biserial
  correlation as its effect size, per-unit win counts, and the geometric-mean ratio with a
  paired bootstrap interval on the mean log ratio.

Every random draw comes from ``numpy.random.default_rng(seed)``: the same inputs give the same
interval.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import stats as sps

__all__ = ["Interval", "PairedComparison", "bootstrap_rmse", "bootstrap_mean",
           "paired_comparison", "rank_biserial"]

#: Bootstrap resamples by default (the third significant digit of a 95 % bound is then stable).
N_BOOT = 4000


@dataclass(frozen=True)
class Interval:
    """A point estimate and its two-sided ``confidence`` interval."""

    value: float
    low: float
    high: float
    confidence: float = 0.95
    n_units: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def format(self, spec: str = ".3g") -> str:
        return f"{self.value:{spec}} [{self.low:{spec}}, {self.high:{spec}}]"


def _as_groups(values: Sequence[Sequence[float]] | np.ndarray) -> list[np.ndarray]:
    groups = [np.asarray(g, dtype=np.float64).reshape(-1) for g in values]
    if not groups or any(len(g) == 0 for g in groups):
        raise ValueError("need at least one seed with at least one recording")
    return groups


def _two_stage_indices(sizes: Sequence[int], n_boot: int, rng: np.random.Generator
                       ) -> list[list[tuple[int, np.ndarray]]]:
    """For each resample: the drawn seeds, each with its drawn recording indices."""
    out = []
    n_seeds = len(sizes)
    for _ in range(n_boot):
        seeds = rng.integers(0, n_seeds, size=n_seeds)
        out.append([(int(s), rng.integers(0, sizes[s], size=sizes[s])) for s in seeds])
    return out


def _percentile(samples: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(samples, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def bootstrap_rmse(sum_sq: Sequence[Sequence[float]], counts: Sequence[Sequence[float]], *,
                   n_boot: int = N_BOOT, confidence: float = 0.95, seed: int = 0) -> Interval:
    """Pooled RMSE ``sqrt(sum(sum_sq) / sum(counts))`` and its cluster-bootstrap interval.

    ``sum_sq[s][r]`` is recording ``r`` of dataset seed ``s``'s sum of squared errors over its
    scored frames, ``counts[s][r]`` their number (seeds may hold different recordings).
    """
    ss, nn = _as_groups(sum_sq), _as_groups(counts)
    if [len(g) for g in ss] != [len(g) for g in nn]:
        raise ValueError("sum_sq and counts must have the same shape")
    if any((g < 0).any() or not np.isfinite(g).all() for g in ss + nn):
        raise ValueError("sums of squares and counts must be finite and >= 0")
    total_n = sum(float(g.sum()) for g in nn)
    if total_n <= 0:
        raise ValueError("no scored frames")
    value = math.sqrt(sum(float(g.sum()) for g in ss) / total_n)
    rng = np.random.default_rng(seed)
    samples = np.empty(n_boot)
    for b, draw in enumerate(_two_stage_indices([len(g) for g in ss], n_boot, rng)):
        s_tot = sum(float(ss[s][idx].sum()) for s, idx in draw)
        n_tot = sum(float(nn[s][idx].sum()) for s, idx in draw)
        samples[b] = math.sqrt(s_tot / n_tot) if n_tot > 0 else math.nan
    samples = samples[np.isfinite(samples)]
    low, high = _percentile(samples, confidence)
    return Interval(value, low, high, confidence, sum(len(g) for g in ss))


def bootstrap_mean(values: Sequence[Sequence[float]], *, n_boot: int = N_BOOT,
                   confidence: float = 0.95, seed: int = 0) -> Interval:
    """Mean of per-unit values and its two-stage (seed, recording) bootstrap interval."""
    groups = _as_groups(values)
    value = float(np.mean(np.concatenate(groups)))
    rng = np.random.default_rng(seed)
    samples = np.empty(n_boot)
    for b, draw in enumerate(_two_stage_indices([len(g) for g in groups], n_boot, rng)):
        samples[b] = float(np.mean(np.concatenate([groups[s][idx] for s, idx in draw])))
    low, high = _percentile(samples, confidence)
    return Interval(value, low, high, confidence, sum(len(g) for g in groups))


def rank_biserial(differences: np.ndarray) -> float:
    """Matched-pairs rank-biserial correlation of paired differences (zeros dropped):
    ``(W+ - W-) / (W+ + W-)`` with W+- the rank sums of the positive and negative differences;
    +1 when every difference is positive, -1 when every one is negative."""
    d = np.asarray(differences, dtype=np.float64)
    d = d[d != 0]
    if d.size == 0:
        return 0.0
    ranks = sps.rankdata(np.abs(d))
    w_plus, w_minus = ranks[d > 0].sum(), ranks[d < 0].sum()
    return float((w_plus - w_minus) / (w_plus + w_minus))


@dataclass(frozen=True)
class PairedComparison:
    """A vs B over paired units (recording x seed): who wins, by how much, how sure.

    ``ratio`` is the geometric mean of the per-unit ratios RMSE_A / RMSE_B (below 1: A is
    better), with a paired bootstrap interval; ``p_value`` the two-sided Wilcoxon signed-rank
    test of the log ratios against 0; ``effect`` the rank-biserial correlation of
    log(B / A) (positive: A better); ``verdict`` "A", "B" or "tie" at ``alpha``."""

    n_units: int
    wins_a: int
    wins_b: int
    ratio: Interval
    p_value: float
    effect: float
    alpha: float
    verdict: str

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["ratio"] = self.ratio.to_dict()
        return d


def paired_comparison(a: Sequence[Sequence[float]], b: Sequence[Sequence[float]], *,
                      alpha: float = 0.05, n_boot: int = N_BOOT, seed: int = 0
                      ) -> PairedComparison:
    """Compare per-unit errors of A and B (``a[s][r]``, ``b[s][r]``: seed ``s``, recording
    ``r``; positive, computed on the same frames)."""
    ga, gb = _as_groups(a), _as_groups(b)
    if [len(g) for g in ga] != [len(g) for g in gb]:
        raise ValueError("a and b must pair up: the same seeds and recordings")
    flat_a, flat_b = np.concatenate(ga), np.concatenate(gb)
    if not (np.isfinite(flat_a).all() and np.isfinite(flat_b).all()) or \
            (flat_a <= 0).any() or (flat_b <= 0).any():
        raise ValueError("errors must be finite and positive")
    log_ratio = [np.log(x / y) for x, y in zip(ga, gb, strict=True)]
    lr = np.concatenate(log_ratio)
    mean_lr = bootstrap_mean(log_ratio, n_boot=n_boot, confidence=1.0 - alpha, seed=seed)
    ratio = Interval(math.exp(mean_lr.value), math.exp(mean_lr.low), math.exp(mean_lr.high),
                     1.0 - alpha, lr.size)
    nonzero = lr[lr != 0]
    if nonzero.size == 0:
        p = 1.0
    else:
        p = float(sps.wilcoxon(nonzero, alternative="two-sided", zero_method="wilcox").pvalue)
    effect = rank_biserial(-lr)
    verdict = "tie"
    if p < alpha and effect != 0:
        verdict = "A" if effect > 0 else "B"
    return PairedComparison(int(lr.size), int((lr < 0).sum()), int((lr > 0).sum()), ratio, p,
                            effect, alpha, verdict)
