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

__all__ = ["Interval", "PairedComparison", "bootstrap_rmse", "bootstrap_rmse_ratio",
           "bootstrap_mean_of_ratio", "bootstrap_mean",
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


def _draw_weights(sizes: Sequence[int], n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """Two-stage resampling as a weight matrix ``W[b, u]``: how often unit ``u`` (units of all
    seeds laid end to end) is drawn in resample ``b`` (seeds with replacement, then recordings
    with replacement inside each drawn seed). A resampled sum is ``W @ x``."""
    n = np.asarray(sizes, dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(n)[:-1]])
    seeds = rng.integers(0, n.size, size=(n_boot, n.size))
    size = n[seeds][..., None]  # (B, S, 1)
    rec = np.floor(rng.random((n_boot, n.size, int(n.max()))) * size).astype(np.int64)
    keep = np.arange(int(n.max()))[None, None, :] < size
    rows = np.broadcast_to(np.arange(n_boot)[:, None, None], rec.shape)
    W = np.zeros((n_boot, int(n.sum())))
    np.add.at(W, (rows[keep], (offsets[seeds][..., None] + rec)[keep]), 1.0)
    return W


def _percentile(samples: np.ndarray, confidence: float) -> tuple[float, float]:
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(samples, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def _ratio_of_sums(sums: Sequence[Sequence[float]], counts: Sequence[Sequence[float]], *,
                   n_boot: int, confidence: float, seed: int, transform: Any) -> Interval:
    """``transform(sum(sums) / sum(counts))`` and its two-stage cluster-bootstrap interval."""
    ss, nn = _as_groups(sums), _as_groups(counts)
    if [len(g) for g in ss] != [len(g) for g in nn]:
        raise ValueError("sums and counts must have the same shape")
    if any((g < 0).any() or not np.isfinite(g).all() for g in ss + nn):
        raise ValueError("sums and counts must be finite and >= 0")
    total_n = sum(float(g.sum()) for g in nn)
    if total_n <= 0:
        raise ValueError("no scored frames")
    value = transform(sum(float(g.sum()) for g in ss) / total_n)
    W = _draw_weights([len(g) for g in ss], n_boot, np.random.default_rng(seed))
    s_tot, n_tot = W @ np.concatenate(ss), W @ np.concatenate(nn)
    with np.errstate(invalid="ignore", divide="ignore"):
        samples = np.array([transform(x) if math.isfinite(x) else math.nan
                            for x in s_tot / n_tot])
    samples = samples[np.isfinite(samples)]
    low, high = _percentile(samples, confidence)
    return Interval(value, low, high, confidence, sum(len(g) for g in ss))


def bootstrap_rmse(sum_sq: Sequence[Sequence[float]], counts: Sequence[Sequence[float]], *,
                   n_boot: int = N_BOOT, confidence: float = 0.95, seed: int = 0) -> Interval:
    """Pooled RMSE ``sqrt(sum(sum_sq) / sum(counts))`` and its cluster-bootstrap interval.

    ``sum_sq[s][r]`` is recording ``r`` of dataset seed ``s``'s sum of squared errors over its
    scored frames, ``counts[s][r]`` their number (seeds may hold different recordings).
    """
    return _ratio_of_sums(sum_sq, counts, n_boot=n_boot, confidence=confidence, seed=seed,
                          transform=math.sqrt)


def bootstrap_rmse_ratio(sum_sq_a: Sequence[Sequence[float]], sum_sq_b: Sequence[Sequence[float]],
                         *, n_boot: int = N_BOOT, confidence: float = 0.95, seed: int = 0
                         ) -> Interval:
    """The ratio of two pooled RMSEs on the same frames, ``sqrt(sum(sum_sq_a) /
    sum(sum_sq_b))`` (e.g. a method's against the Cramér-Rao bound's variances), and its
    cluster-bootstrap interval: the frame counts cancel, each unit is resampled with both."""
    return _ratio_of_sums(sum_sq_a, sum_sq_b, n_boot=n_boot, confidence=confidence, seed=seed,
                          transform=math.sqrt)


def bootstrap_mean_of_ratio(sums: Sequence[Sequence[float]], counts: Sequence[Sequence[float]],
                            *, n_boot: int = N_BOOT, confidence: float = 0.95, seed: int = 0
                            ) -> Interval:
    """Pooled mean ``sum(sums) / sum(counts)`` (e.g. the mean RMSE of sub-trajectories, summed
    per recording) and its cluster-bootstrap interval."""
    return _ratio_of_sums(sums, counts, n_boot=n_boot, confidence=confidence, seed=seed,
                          transform=float)


def bootstrap_mean(values: Sequence[Sequence[float]], *, n_boot: int = N_BOOT,
                   confidence: float = 0.95, seed: int = 0) -> Interval:
    """Mean of per-unit values and its two-stage (seed, recording) bootstrap interval."""
    groups = _as_groups(values)
    value = float(np.mean(np.concatenate(groups)))
    W = _draw_weights([len(g) for g in groups], n_boot, np.random.default_rng(seed))
    samples = (W @ np.concatenate(groups)) / W.sum(axis=1)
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
