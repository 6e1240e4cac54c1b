"""Paired units: every method scored on the same frames of each test recording, per recording.

The claims compare methods recording by recording (docs/conventions.md, "Verdicts"). For that a
comparison is reduced to a :class:`UnitTable`: one *unit* per test recording (and, in a multi-seed
study, per dataset seed), and for every method and metric the sum of squared errors and the number
of frames scored on that unit. Two frame sets:

- ``common`` (the headline): the frames of a recording where **every taking-part method** marks its
  estimate valid. A method takes part when it has scores for the recording and its pooled coverage
  is at least ``MIN_COVERAGE`` (a method that estimates a tenth of the frames would otherwise shrink
  everyone's frame set to its own); every method's error is then computed on exactly these frames,
  so a method is never scored on the easy frames only.
- ``own``: each method on its own valid frames (the all-valid-frames view of ``results.json``).
- ``tracked:<sensor>``, one per single-sensor reference (``evo-only``, ``magnetic-only``) in the
  comparison: the common frames on which that sensor also marks its estimate valid. A sensor that
  tracks fewer than ``MIN_COVERAGE`` of the frames (EVO on the ``realistic`` preset, 69 %) does
  not shrink the common frames, so on those it has no paired number; the claims that set a fused
  method against it read this table instead, every method scored on the frames the sensor
  tracks (the frames where it is at its best: the comparison favours the sensor, never the
  fuser).

Errors against path length (the paper's Fig. 7) enter as the mean translational / rotational RMSE
of the anchored sub-trajectories of each length (:func:`evaluation.metrics.errors_vs_length`, run on
the frame set), stored per unit as a sum over sub-trajectories and their count.

Everything downstream reads this table: pooled RMSE with a cluster-bootstrap interval
(:func:`pooled_interval`, seeds then recordings resampled), per-unit RMSE for the paired test
(:func:`paired`), win counts. Tables from several dataset seeds are joined with :func:`concat`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from .stats import (
    Interval,
    PairedComparison,
    bootstrap_mean_of_ratio,
    bootstrap_rmse,
    paired_comparison,
)


class ComparisonLike(Protocol):
    """What a table is built from: an :class:`evaluation.results.ComparisonResult` (a protocol,
    so that this module does not import the result type, which imports it)."""

    dataset: Mapping[str, Any]
    methods: Sequence[Any]
    recordings: Mapping[str, Any]
    options: Any

__all__ = ["METRICS", "MIN_COVERAGE", "FRAME_SETS", "SINGLE_SENSORS", "TRACKED", "tracked_key",
           "frame_sets", "UnitScores", "UnitTable", "unit_table",
           "common_masks", "concat", "align", "pooled_rmse", "pooled_length", "pooled_interval",
           "length_interval", "paired", "unit_rmse", "unit_length"]

#: The per-frame metrics, with the field of :class:`evaluation.scoring.FrameErrors` they come from.
METRICS = {"translation_mm": "translation_mm", "rotation_deg": "rotation_deg",
           "direction_deg": "direction_deg", "roll_deg": "roll_deg"}
#: A method enters the common frame set only with at least this pooled coverage.
MIN_COVERAGE = 0.9
FRAME_SETS = ("common", "own")
#: The single-sensor references, each with a ``tracked:<name>`` frame set where present.
SINGLE_SENSORS = ("evo-only", "magnetic-only")
TRACKED = "tracked:"


def tracked_key(sensor: str) -> str:
    """The frame set of the common frames that ``sensor`` tracks."""
    return TRACKED + sensor


def frame_sets(result: ComparisonLike) -> tuple[str, ...]:
    """The frame sets of a comparison's tables: :data:`FRAME_SETS`, then one ``tracked:`` set
    per single-sensor reference that has scores."""
    present = [m.name for m in result.methods
               if m.name in SINGLE_SENSORS and m.pooled is not None]
    return FRAME_SETS + tuple(tracked_key(n) for n in present)
_LENGTH_METRICS = ("translation_mm", "rotation_deg")


@dataclass(frozen=True, eq=False)
class UnitScores:
    """One method on every unit of a table.

    ``n[u]`` frames scored on unit u (0: the method has no estimate there); ``sum_sq[metric][u]``
    their sum of squared errors (NaN where the method lacks the metric, e.g. rotation for a 5-DoF
    method, or the unit); ``length_sum[metric][u, j]`` the sum over the sub-trajectories of length
    ``lengths_m[j]`` of their RMSE and ``length_count[u, j]`` their number.
    """

    group: str
    calibrated: bool | None
    dof: int
    n: np.ndarray
    sum_sq: Mapping[str, np.ndarray]
    length_sum: Mapping[str, np.ndarray]
    length_count: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        def fl(a: np.ndarray) -> Any:
            return [None if not math.isfinite(v) else float(v) for v in np.ravel(a)] \
                if a.ndim == 1 else [fl(row) for row in a]

        return {"group": self.group, "calibrated": self.calibrated, "dof": self.dof,
                "n": [int(v) for v in self.n],
                "sum_sq": {k: fl(v) for k, v in self.sum_sq.items()},
                "length_sum": {k: fl(v) for k, v in self.length_sum.items()},
                "length_count": [[int(c) for c in row] for row in self.length_count]}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> UnitScores:
        def arr(x: Any) -> np.ndarray:
            return np.array([[np.nan if v is None else v for v in row] for row in x]
                            if x and isinstance(x[0], list) else
                            [np.nan if v is None else v for v in x], dtype=np.float64)

        return cls(str(d["group"]), d.get("calibrated"), int(d["dof"]),
                   np.asarray(d["n"], dtype=np.int64),
                   {k: arr(v) for k, v in d["sum_sq"].items()},
                   {k: arr(v) for k, v in d["length_sum"].items()},
                   np.asarray(d["length_count"], dtype=np.int64))


@dataclass(frozen=True, eq=False)
class UnitTable:
    """Per-unit sums of every method on one frame set; ``units[u]`` = (dataset seed, recording)."""

    frames: str
    units: tuple[tuple[int, str], ...]
    lengths_m: tuple[float, ...]
    methods: Mapping[str, UnitScores]

    @property
    def seeds(self) -> list[int]:
        return sorted({s for s, _ in self.units})

    def method(self, name: str) -> UnitScores:
        return self.methods[name]

    def to_dict(self) -> dict[str, Any]:
        return {"frames": self.frames, "units": [[s, r] for s, r in self.units],
                "lengths_m": list(self.lengths_m),
                "methods": {k: v.to_dict() for k, v in self.methods.items()}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> UnitTable:
        return cls(str(d["frames"]), tuple((int(s), str(r)) for s, r in d["units"]),
                   tuple(float(x) for x in d["lengths_m"]),
                   {k: UnitScores.from_dict(v) for k, v in d["methods"].items()})


# ----------------------------------------------------------------------------------------------
# building a table from a comparison
# ----------------------------------------------------------------------------------------------
def _taking_part(result: ComparisonLike) -> list[str]:
    return [m.name for m in result.methods
            if m.pooled is not None and m.pooled.coverage >= MIN_COVERAGE]


def common_masks(result: ComparisonLike) -> dict[str, np.ndarray]:
    """Per test recording: the frames every taking-part method marks valid."""
    names = _taking_part(result)
    out = {}
    for rec, r in result.recordings.items():
        mask = np.ones(len(r.frame_times), dtype=bool)
        for m in result.methods:
            if m.name in names and rec in m.scores:
                mask &= m.scores[rec].errors.valid
        out[rec] = mask
    return out


def unit_table(result: ComparisonLike, frames: str = "common", *, seed: int | None = None
               ) -> UnitTable:
    """The :class:`UnitTable` of one comparison (``seed``: its dataset seed, default the one in
    ``result.dataset``, else 0). Methods without scores (failed, unavailable) are left out."""
    from .metrics import errors_vs_length

    if frames not in frame_sets(result):
        raise ValueError(f"frames must be one of {frame_sets(result)}, got {frames!r}")
    if seed is None:
        s = result.dataset.get("seed")
        seed = int(s) if isinstance(s, int | np.integer) else 0
    scoring = result.options.scoring
    lengths = tuple(float(x) for x in scoring.lengths_m)
    recs = list(result.recordings)
    masks = common_masks(result) if frames != "own" else {}
    if frames.startswith(TRACKED):  # the common frames the sensor tracks
        sensor = next(m for m in result.methods if m.name == frames[len(TRACKED):])
        masks = {rec: (mask & sensor.scores[rec].errors.valid if rec in sensor.scores
                       else np.zeros_like(mask)) for rec, mask in masks.items()}
    methods: dict[str, UnitScores] = {}
    for m in result.methods:
        if m.pooled is None:
            continue
        dof = int(m.pooled.dof)
        n = np.zeros(len(recs), dtype=np.int64)
        sums = {k: np.full(len(recs), np.nan) for k in METRICS}
        l_sum = {k: np.full((len(recs), len(lengths)), np.nan) for k in _LENGTH_METRICS}
        l_cnt = np.zeros((len(recs), len(lengths)), dtype=np.int64)
        for u, rec in enumerate(recs):
            sc = m.scores.get(rec)
            if sc is None:
                continue
            valid = sc.errors.valid & masks[rec] if frames != "own" else sc.errors.valid
            n[u] = int(valid.sum())
            for k, attr in METRICS.items():
                e = getattr(sc.errors, attr)
                if e is not None:
                    sums[k][u] = float(np.sum(np.square(e[valid]))) if n[u] else 0.0
            le = sc.lengths
            if frames != "own":  # the same sub-trajectory rule, started on its frames only
                est = replace(m.estimates[rec], valid=valid)
                le = errors_vs_length(est, result.recordings[rec].gt, lengths, scoring.length_step)
            l_cnt[u] = le.count
            for k, segs in (("translation_mm", le.translation_rmse_mm),
                            ("rotation_deg", le.rotation_rmse_deg)):
                if segs is not None:
                    l_sum[k][u] = [float(np.sum(s)) for s in segs]
        methods[m.name] = UnitScores(m.group, m.calibrated, dof, n, sums, l_sum, l_cnt)
    return UnitTable(frames, tuple((int(seed), r) for r in recs), lengths, methods)


def concat(tables: Sequence[UnitTable]) -> UnitTable:
    """Join tables of several seeds (same frame set and lengths): a method missing from one
    table has no frames on its units."""
    if not tables:
        raise ValueError("no tables to join")
    frames, lengths = tables[0].frames, tables[0].lengths_m
    if any(t.frames != frames or t.lengths_m != lengths for t in tables):
        raise ValueError("tables to join must share the frame set and the lengths")
    units = tuple(u for t in tables for u in t.units)
    if len(set(units)) != len(units):
        raise ValueError("the same (seed, recording) unit appears in two tables")
    names = list(dict.fromkeys(n for t in tables for n in t.methods))
    out: dict[str, UnitScores] = {}
    for name in names:
        proto = next(t.methods[name] for t in tables if name in t.methods)
        parts = []
        for t in tables:
            k = len(t.units)
            parts.append(t.methods.get(name) or UnitScores(
                proto.group, proto.calibrated, proto.dof, np.zeros(k, dtype=np.int64),
                {m: np.full(k, np.nan) for m in proto.sum_sq},
                {m: np.full((k, len(lengths)), np.nan) for m in proto.length_sum},
                np.zeros((k, len(lengths)), dtype=np.int64)))
        out[name] = UnitScores(
            proto.group, proto.calibrated, proto.dof, np.concatenate([p.n for p in parts]),
            {m: np.concatenate([p.sum_sq[m] for p in parts]) for m in proto.sum_sq},
            {m: np.concatenate([p.length_sum[m] for p in parts]) for m in proto.length_sum},
            np.concatenate([p.length_count for p in parts]))
    return UnitTable(frames, units, lengths, out)


def align(tables: Sequence[UnitTable]) -> UnitTable:
    """One table of every method of ``tables`` on the units they all hold, in the first one's
    order (tables of the same recordings from different runs, for a paired test across them; a
    method in several tables keeps the last one's scores)."""
    units = [u for u in tables[0].units if all(u in t.units for t in tables[1:])]
    methods: dict[str, UnitScores] = {}
    for t in tables:
        index = np.array([t.units.index(u) for u in units], dtype=np.int64)
        for name, sc in t.methods.items():
            methods[name] = UnitScores(
                sc.group, sc.calibrated, sc.dof, sc.n[index],
                {k: v[index] for k, v in sc.sum_sq.items()},
                {k: v[index] for k, v in sc.length_sum.items()}, sc.length_count[index])
    return UnitTable(tables[0].frames, tuple(units), tables[0].lengths_m, methods)


# ----------------------------------------------------------------------------------------------
# statistics over units
# ----------------------------------------------------------------------------------------------
def _has(s: UnitScores, metric: str) -> np.ndarray:
    return (s.n > 0) & np.isfinite(s.sum_sq[metric])


def _grouped(table: UnitTable, keep: np.ndarray, *cols: np.ndarray) -> list[list[np.ndarray]]:
    """Each column split into one array per dataset seed (units in ``keep`` only)."""
    seeds = np.array([s for s, _ in table.units])
    out = []
    for c in cols:
        out.append([c[keep & (seeds == s)] for s in table.seeds if (keep & (seeds == s)).any()])
    return out


def unit_rmse(table: UnitTable, method: str, metric: str) -> np.ndarray:
    """Per-unit RMSE of ``method`` on ``metric`` (NaN where it has no frames or no metric)."""
    s = table.methods[method]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(_has(s, metric), np.sqrt(s.sum_sq[metric] / np.maximum(s.n, 1)), np.nan)


def unit_length(table: UnitTable, method: str, metric: str, j: int) -> np.ndarray:
    """Per-unit mean sub-trajectory RMSE at ``lengths_m[j]`` (NaN where none)."""
    s = table.methods[method]
    sums, counts = s.length_sum[metric][:, j], s.length_count[:, j]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(np.isfinite(sums) & (counts > 0), sums / np.maximum(counts, 1), np.nan)


def pooled_rmse(table: UnitTable, method: str, metric: str) -> float | None:
    """Pooled RMSE over every unit (no interval; None: no frames or no such metric)."""
    s = table.methods.get(method)
    if s is None or metric not in s.sum_sq:
        return None
    keep = _has(s, metric)
    n = float(s.n[keep].sum())
    return math.sqrt(float(s.sum_sq[metric][keep].sum()) / n) if n > 0 else None


def pooled_length(table: UnitTable, method: str, metric: str, j: int) -> float | None:
    """Mean sub-trajectory RMSE at ``lengths_m[j]`` over every unit (None: none)."""
    s = table.methods.get(method)
    if s is None or metric not in s.length_sum:
        return None
    sums, counts = s.length_sum[metric][:, j], s.length_count[:, j]
    keep = np.isfinite(sums) & (counts > 0)
    return float(sums[keep].sum() / counts[keep].sum()) if keep.any() else None


def pooled_interval(table: UnitTable, method: str, metric: str, *, seed: int = 0
                    ) -> Interval | None:
    """Pooled RMSE over every unit and its 95 % cluster-bootstrap interval (None: no frames)."""
    s = table.methods.get(method)
    if s is None or metric not in s.sum_sq:
        return None
    keep = _has(s, metric)
    if not keep.any() or s.n[keep].sum() == 0:
        return None
    ss, nn = _grouped(table, keep, s.sum_sq[metric], s.n.astype(np.float64))
    return bootstrap_rmse(ss, nn, seed=seed)


def length_interval(table: UnitTable, method: str, metric: str, j: int, *, seed: int = 0
                    ) -> Interval | None:
    """Mean sub-trajectory RMSE at ``lengths_m[j]`` with its cluster-bootstrap interval."""
    s = table.methods.get(method)
    if s is None or metric not in s.length_sum:
        return None
    sums, counts = s.length_sum[metric][:, j], s.length_count[:, j].astype(np.float64)
    keep = np.isfinite(sums) & (counts > 0)
    if not keep.any():
        return None
    ss, nn = _grouped(table, keep, sums, counts)
    return bootstrap_mean_of_ratio(ss, nn, seed=seed)


def paired(table: UnitTable, a: str, metric_a: str, b: str, metric_b: str | None = None, *,
           alpha: float = 0.05, seed: int = 0, length: int | None = None
           ) -> PairedComparison | None:
    """A's ``metric_a`` against B's ``metric_b`` over the units where both have a positive value
    (:func:`evaluation.stats.paired_comparison`): the per-unit RMSE, or with ``length`` = j the
    per-unit mean sub-trajectory RMSE at ``lengths_m[j]``. None when no unit pairs up."""
    metric_b = metric_b or metric_a
    if a not in table.methods or b not in table.methods:
        return None
    where = "sum_sq" if length is None else "length_sum"
    if metric_a not in getattr(table.methods[a], where) or \
            metric_b not in getattr(table.methods[b], where):
        return None
    if length is None:
        ra, rb = unit_rmse(table, a, metric_a), unit_rmse(table, b, metric_b)
    else:
        ra, rb = unit_length(table, a, metric_a, length), unit_length(table, b, metric_b, length)
    keep = np.isfinite(ra) & np.isfinite(rb) & (ra > 0) & (rb > 0)
    if not keep.any():
        return None
    ga, gb = _grouped(table, keep, ra, rb)
    return paired_comparison(ga, gb, alpha=alpha, seed=seed)
