"""The paper's claims as a table: each claim, its numbers and a verdict.

A pure function of the results: :func:`evaluate_claims` takes one :class:`MethodScores` per method
(built from ``results.json`` by :func:`scores_from_methods`) and, for claim C4, an optional
:class:`OffsetSweep`; it returns one :class:`ClaimResult` per claim. No I/O, no randomness. This
module is claim C4's one home: a comparison's report (:func:`evaluate_claims` with the sweep) and
an offset sweep's own verdict (:func:`offset_sweep_c4`) both take it from here.

Every number is a pooled RMSE: ``T`` translational (mm), ``R`` rotational (deg, 6-DoF methods),
``D`` direction of the magnet axis (deg, every method), ``roll`` the twist about the magnet axis
(deg, 6-DoF), and ``T@10cm`` / ``R@10cm`` the mean RMSE of anchored sub-trajectories of
:data:`CLAIM_LENGTH_M` of path (error against path length, the paper's Fig. 7). "deep" is the
first method of group ``deep`` (further deep configurations are summarised in each claim's notes,
check by check, without entering the verdict); "best calibrated classical" is, per metric, the
lowest among the classical fusers in calibrated mode (calibrated on the training part against
ground truth: the upper reference), "best self-calibrating classical" likewise among the
classical fusers of group ``classical-selfcal`` (no calibration step and no ground truth: the
calibration and the clock offset estimated online with the pose, from the design values; the
classical side of the "no calibration" comparison), "best uncalibrated classical" among those in
uncalibrated mode (identity extrinsics, raw clocks: reported in the notes only).

The rules (also printed in the report, see :data:`RULES_TEXT`). With a unit table (the common-
frame :class:`evaluation.units.UnitTable` that every comparison now carries: every method scored
on the same frames of each recording, per recording and dataset seed):

- **A beats B**: over the paired units, the two-sided Wilcoxon signed-rank test of log(A / B) has
  p < ``ALPHA`` and A is the lower (effect size: rank-biserial r; the check shows the win count).
- **A matches B**: non-inferiority: the 95 % paired-bootstrap interval of the geometric-mean ratio
  A / B ends at or below ``1 + MATCH_MARGIN``.
- **A < x** (C2): the whole 95 % cluster-bootstrap interval of A's pooled RMSE is below x.

Without one (a ``results.json`` written before version 2): ``A beats B`` is
``A <= (1 - BEATS_MARGIN) * B`` and ``A matches B`` is ``A <= (1 + MATCH_MARGIN) * B`` on pooled
values. In both, a method takes part only with scores and coverage >= ``MIN_COVERAGE`` (it
estimated at least 90 % of the test frames); otherwise its numbers count as missing, with one
exception: a single-sensor reference (evo-only, magnetic-only) under that coverage is still set
against, on the frames it tracks (the ``tracked:<sensor>`` table of :mod:`evaluation.units`:
every method scored on the common frames where the sensor marks its estimate valid, the pairing
and the tests as above). The sensor is then judged where it is at its best, so this favours the
sensor: a fuser that beats it there beats it. Each claim is
a list of checks. **Verdict**: every check passes: *holds*; none passes: *does not hold*; some
pass: *partly*; a check lacks a number (method missing, failed, unavailable, 5-DoF where a
rotation is needed, no sweep where one is needed): *not evaluated*.

The claims:

- **C1** fusion beats each sensor alone: T(deep) beats T(evo-only) and T(magnetic-only);
  R(deep) beats R(evo-only); D(deep) beats D(magnetic-only) (magnetic-only has no roll, so the
  direction is the rotation both report); and over short paths, where EVO is at its best,
  T@10cm and R@10cm of deep beat those of evo-only.
- **C2** sub-millimetre and sub-degree: T(deep) < 1 mm; R(deep) < 1 deg; the same at 10 cm.
- **C3** (the paper's claim) no calibration needed: T and R of deep beat those of the best
  self-calibrating classical fuser (neither has a calibration step) and match those of the best
  calibrated one (the upper reference). The notes say whether the classical fusers need their
  calibration step (the best self-calibrating against the best calibrated) and set the
  uncalibrated ones beside them. The deep methods are not calibration-free: they take no
  calibrated value, but what the classical methods calibrate they learn, supervised by the
  training recordings' motion-capture ground truth (the same ground truth the classical
  calibration is fitted on); the self-calibrating fusers use no ground truth at all.
- **C4** no synchronization needed. With an offset sweep (source ``clock-offset sweep``): T and R of
  deep at the largest clock offset are within ``SYNC_TOLERANCE`` (20 %) of their values at the
  smallest, and no worse than a single sensor's at the largest (a method worse than EVO alone
  everywhere is not "unaffected by the offset"); where the sweep holds self-calibrating classical
  fusers (they estimate the clock offset online: the classical side without a synchronization step),
  deep at the largest offset also matches the best of them there (margin ``MATCH_MARGIN``, on the
  sweep's pooled values). Without one (source ``fallback``): deep, on raw clocks, matches the best
  self-calibrating classical fuser (which estimates the clock offset online, no synchronization step
  either) and the best calibrated one (whose clocks are calibrated) in T and R; this fallback
  confounds clocks with extrinsics, which the report says.
- **C5** asymmetric 5-DoF + 6-DoF handled: deep outputs 6-DoF; D(deep) beats D(magnetic-only)
  (the direction both report, like with like); roll(deep) matches roll(evo-only) (the roll the
  magnetic stream cannot see is not lost).
- **C6** (the paper's open question) does deep beat the best calibrated classical fuser: T and R.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import TYPE_CHECKING, Any

from fusionlab.errors import ConfigError
from fusionlab.registry import SELFCAL_GROUP, group_of

if TYPE_CHECKING:
    from .stats import Interval, PairedComparison
    from .units import UnitTable

__all__ = [
    "Verdict",
    "MethodScores",
    "OffsetSweep",
    "Check",
    "ClaimResult",
    "BEATS_MARGIN",
    "MATCH_MARGIN",
    "MIN_COVERAGE",
    "SUB_MM",
    "SUB_DEG",
    "SYNC_TOLERANCE",
    "RULES_TEXT",
    "verdict_of",
    "evaluate_claims",
    "offset_sweep_c4",
    "scores_from_methods",
]

BEATS_MARGIN = 0.05  #: A beats B when A <= (1 - 0.05) B
MATCH_MARGIN = 0.05  #: A matches B when A <= (1 + 0.05) B
MIN_COVERAGE = 0.9  #: a method takes part only if it estimated >= 90 % of the test frames
SUB_MM = 1.0  #: C2 translational threshold (mm)
SUB_DEG = 1.0  #: C2 rotational threshold (deg)
SYNC_TOLERANCE = 0.20  #: C4 with a sweep: largest-offset RMSE <= (1 + 0.2) smallest-offset RMSE
ALPHA = 0.05  #: significance level of the paired test (and 1 - ALPHA the confidence of intervals)
#: Path length (m) at which error against path length enters C1 and C2
CLAIM_LENGTH_M = 0.1
#: Relative slack of every "<=" rule, so that a value exactly on a boundary (0.95 * 0.7 computed
#: in floating point) counts as on it
_REL_EPS = 1e-9

RULES_TEXT = (
    "Every method is scored on the **common frames** (those every method with coverage >= "
    f"{100 * MIN_COVERAGE:g} % marks valid); values are pooled RMSE with their 95 % interval "
    "(cluster bootstrap over dataset seeds and recordings). *A beats B*: A's RMSE is lower over "
    f"the recording x seed units by a two-sided Wilcoxon signed-rank test at p < {ALPHA:g} "
    "(effect: rank-biserial r; wins: units where A is lower). *A matches B*: the 95 % interval "
    f"of the geometric-mean ratio A / B ends at or below {1 + MATCH_MARGIN:g} (non-inferiority). "
    "*A < x*: the whole 95 % interval of A below x. Without per-recording data (an old "
    f"results.json) the margins are used instead: beats A <= {1 - BEATS_MARGIN:g} B, matches "
    f"A <= {1 + MATCH_MARGIN:g} B. Verdict: every check passes: **holds**; none passes: **does "
    "not hold**; some pass: **partly**; a check lacks a number: **not evaluated**. T, R, D, roll: "
    "translation (mm), rotation (deg), magnet-axis direction (deg), roll about the magnet axis "
    f"(deg); T@{100 * CLAIM_LENGTH_M:g}cm, R@{100 * CLAIM_LENGTH_M:g}cm: mean RMSE of the "
    f"anchored sub-trajectories of {100 * CLAIM_LENGTH_M:g} cm of path (the paper's Fig. 7)."
)


class Verdict(Enum):
    """A claim's verdict."""

    HOLDS = "holds"
    DOES_NOT_HOLD = "does not hold"
    PARTLY = "partly"
    NOT_EVALUATED = "not evaluated"


@dataclass(frozen=True)
class MethodScores:
    """The numbers of one method that the claims use (None where it has none)."""

    name: str
    group: str = "custom"
    calibrated: bool | None = None
    status: str = "ok"
    dof: int = 6
    translation_mm: float | None = None
    rotation_deg: float | None = None
    direction_deg: float | None = None
    roll_deg: float | None = None
    coverage: float | None = 1.0
    error: str | None = None
    #: mean anchored sub-trajectory RMSE at :data:`CLAIM_LENGTH_M` of path (the paper's Fig. 7)
    translation_at_length_mm: float | None = None
    rotation_at_length_deg: float | None = None

    @property
    def usable(self) -> bool:
        return (self.status in ("ok", "partial") and self.coverage is not None
                and self.coverage >= MIN_COVERAGE)

    def why_not(self) -> str:
        if self.status not in ("ok", "partial"):  # its error is in the methods table
            return f"{self.name} {self.status}"
        return f"{self.name} coverage {100 * (self.coverage or 0.0):.0f} % < " \
               f"{100 * MIN_COVERAGE:g} %"


@dataclass(frozen=True)
class OffsetSweep:
    """Results of a clock-offset sweep: RMSE per method at each injected offset (s)."""

    offsets_s: tuple[float, ...]
    translation_mm: Mapping[str, Sequence[float | None]]
    rotation_deg: Mapping[str, Sequence[float | None]]
    #: deep methods whose rows were left out: the sweep ran another network under that name
    stale: tuple[str, ...] = ()

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> OffsetSweep:
        """From ``{"offsets_s": [...], "translation_mm": {m: [...]}, "rotation_deg": {...}}``."""
        return cls(tuple(float(x) for x in d["offsets_s"]),
                   {k: list(v) for k, v in d.get("translation_mm", {}).items()},
                   {k: list(v) for k, v in d.get("rotation_deg", {}).items()})

    def to_dict(self) -> dict[str, Any]:
        """:meth:`from_dict`'s input (``results.json``'s ``offset_sweep``; NaN not cleaned)."""
        return {"offsets_s": list(self.offsets_s), "translation_mm": dict(self.translation_mm),
                "rotation_deg": dict(self.rotation_deg)}


@dataclass(frozen=True)
class Check:
    """One comparison of a claim: what, its numbers, and whether it passed (None: no number)."""

    what: str
    numbers: str
    passed: bool | None
    #: the paired test behind it (:meth:`evaluation.stats.PairedComparison.to_dict`), if any
    stats: Mapping[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"what": self.what, "numbers": self.numbers, "passed": self.passed}
        if self.stats is not None:
            d["stats"] = dict(self.stats)
        return d


@dataclass(frozen=True)
class ClaimResult:
    """One row of the claims table."""

    id: str
    claim: str
    verdict: Verdict
    checks: tuple[Check, ...]
    source: str = ""
    notes: tuple[str, ...] = field(default_factory=tuple)

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "claim": self.claim, "verdict": self.verdict.value,
                "source": self.source, "checks": [c.to_dict() for c in self.checks],
                "notes": list(self.notes)}


def verdict_of(checks: Sequence[Check]) -> Verdict:
    """All pass: holds; none: does not hold; some: partly; any without a number: not evaluated."""
    if not checks or any(c.passed is None for c in checks):
        return Verdict.NOT_EVALUATED
    passed = sum(bool(c.passed) for c in checks)
    if passed == len(checks):
        return Verdict.HOLDS
    return Verdict.DOES_NOT_HOLD if passed == 0 else Verdict.PARTLY


# ----------------------------------------------------------------------------------------------
# the comparisons
# ----------------------------------------------------------------------------------------------
_UNITS = {"translation_mm": ("T", "mm"), "rotation_deg": ("R", "deg"),
          "direction_deg": ("D", "deg"), "roll_deg": ("roll", "deg"),
          "translation_at_length_mm": (f"T@{100 * CLAIM_LENGTH_M:g}cm", "mm"),
          "rotation_at_length_deg": (f"R@{100 * CLAIM_LENGTH_M:g}cm", "deg")}
#: the metric of a unit table behind each claim metric (and the length index, for the Fig. 7 ones)
_AT_LENGTH = {"translation_at_length_mm": "translation_mm",
              "rotation_at_length_deg": "rotation_deg"}


def _fmt(x: float, unit: str) -> str:
    return f"{x:.3g} {unit}"


class _Pick:
    """A method (or the best of a set, per metric) whose numbers a check reads.

    With a unit table (:mod:`evaluation.units`) the values are those on the common frames, and
    "the best of a set" is chosen on them."""

    def __init__(self, label: str, members: Sequence[MethodScores], missing: str,
                 units: UnitTable | None = None, *, tracked: bool = False) -> None:
        self.label = label
        self.members = [m for m in members if m.usable or tracked]
        self.missing = missing if not members else "; ".join(m.why_not() for m in members
                                                              if not m.usable) or missing
        self.units = units
        #: a low-coverage single sensor on the frames it tracks: comparisons with it are paired
        #: on its table (:data:`evaluation.units.TRACKED`), not on the other side's
        self.tracked = tracked

    def _of(self, m: MethodScores, metric: str) -> float | None:
        if self.units is not None and m.name in self.units.methods:
            return _unit_value(self.units, m.name, metric)
        v = getattr(m, metric)
        return None if v is None else float(v)

    def value(self, metric: str) -> tuple[float | None, str]:
        """(value, which method) of the best usable member on ``metric``."""
        vals = [(v, m.name) for m in self.members if (v := self._of(m, metric)) is not None]
        if not vals:
            return None, ""
        v, name = min(vals)
        return float(v), name


def _length_index(units: UnitTable) -> int | None:
    for j, L in enumerate(units.lengths_m):
        if abs(L - CLAIM_LENGTH_M) <= 1e-9:
            return j
    return None


def _unit_value(units: UnitTable, name: str, metric: str) -> float | None:
    from .units import pooled_length, pooled_rmse

    if metric in _AT_LENGTH:
        j = _length_index(units)
        return None if j is None else pooled_length(units, name, _AT_LENGTH[metric], j)
    return pooled_rmse(units, name, metric)


def _unit_interval(units: UnitTable, name: str, metric: str) -> Interval | None:
    """A claim metric's pooled value and 95 % interval over the units (None: no such value)."""
    from .units import length_interval, pooled_interval

    if metric in _AT_LENGTH:
        j = _length_index(units)
        return None if j is None else length_interval(units, name, _AT_LENGTH[metric], j)
    return pooled_interval(units, name, metric)


def _unit_stats(units: UnitTable, na: str, a_metric: str, nb: str, b_metric: str
                ) -> tuple[Interval | None, Interval | None, PairedComparison | None]:
    """Both pooled intervals and the paired test (per-unit values) of A against B."""
    from .units import paired

    ia, ib = _unit_interval(units, na, a_metric), _unit_interval(units, nb, b_metric)
    if a_metric in _AT_LENGTH or b_metric in _AT_LENGTH:
        j = _length_index(units)
        if j is None:
            return None, None, None
        ma, mb = _AT_LENGTH.get(a_metric, a_metric), _AT_LENGTH.get(b_metric, b_metric)
        return ia, ib, paired(units, na, ma, nb, mb, alpha=ALPHA, length=j)
    return ia, ib, paired(units, na, a_metric, nb, b_metric, alpha=ALPHA)


def _compare(a: _Pick, a_metric: str, b: _Pick, b_metric: str, relation: str) -> Check:
    """``relation`` 'beats' or 'matches': a's a_metric against b's b_metric.

    With a unit table, *beats* is the paired test over units (Wilcoxon p < ALPHA, A better) and
    *matches* is non-inferiority (the upper end of the 95 % interval of the geometric-mean ratio
    A / B at most 1 + MATCH_MARGIN); without one, the margins on pooled values."""
    sym_a, unit = _UNITS[a_metric]
    sym_b, _ = _UNITS[b_metric]
    what = f"{sym_a}({a.label}) {relation} {sym_b}({b.label})"
    va, na = a.value(a_metric)
    vb, nb = b.value(b_metric)
    if va is None or vb is None:
        missing = [p.missing if not p.members else f"no {s} for {p.label}"
                   for p, v, s in ((a, va, sym_a), (b, vb, sym_b)) if v is None]
        return Check(what, "missing: " + "; ".join(missing), None)
    units = (b.units if b.tracked else a.units if a.tracked
             else a.units if a.units is not None else b.units)
    if units is not None and na in units.methods and nb in units.methods:
        ia, ib, pc = _unit_stats(units, na, a_metric, nb, b_metric)
        if pc is not None and ia is not None and ib is not None:
            numbers = (f"{ia.format()} {unit} [{na}] vs {ib.format()} {unit} [{nb}]; ratio "
                       f"{pc.ratio.format('.2f')}, {na} better on {pc.wins_a}/{pc.n_units}, "
                       f"p = {pc.p_value:.2g}, r = {pc.effect:+.2f}")
            passed = (pc.verdict == "A" if relation == "beats"
                      else pc.ratio.high <= (1 + MATCH_MARGIN) * (1 + _REL_EPS))
            return Check(what, numbers, passed, stats=pc.to_dict())
    limit = (1 - BEATS_MARGIN) * vb if relation == "beats" else (1 + MATCH_MARGIN) * vb
    ratio = f" (ratio {va / vb:.2f})" if vb > 0 else ""
    numbers = f"{_fmt(va, unit)} [{na}] vs {_fmt(vb, unit)} [{nb}]{ratio}"
    return Check(what, numbers, va <= limit * (1 + _REL_EPS))


def _below(a: _Pick, metric: str, threshold: float) -> Check:
    """With a unit table: the upper end of the pooled value's 95 % interval below
    ``threshold``; without: the pooled value."""
    sym, unit = _UNITS[metric]
    what = f"{sym}({a.label}) < {threshold:g} {unit}"
    v, name = a.value(metric)
    if v is None:
        return Check(what, "missing: " + (a.missing if not a.members else f"no {sym}"), None)
    if a.units is not None and name in a.units.methods:
        iv = _unit_interval(a.units, name, metric)
        if iv is not None:
            return Check(what, f"{iv.format()} {unit} [{name}]", iv.high < threshold)
    return Check(what, f"{_fmt(v, unit)} [{name}]", v < threshold)


def _is_six_dof(a: _Pick) -> Check:
    what = f"{a.label} outputs 6-DoF poses (roll included)"
    if not a.members:
        return Check(what, "missing: " + a.missing, None)
    m = a.members[0]
    return Check(what, f"{m.name}: {m.dof}-DoF", m.dof == 6)


def _sweep_checks(deep: _Pick, sweep: OffsetSweep) -> list[Check]:
    checks = []
    name = deep.members[0].name if deep.members else None
    if len(sweep.offsets_s) < 2:
        return [Check("sweep has two or more offsets", f"{len(sweep.offsets_s)} offset(s)", None)]
    order = sorted(range(len(sweep.offsets_s)), key=lambda i: abs(sweep.offsets_s[i]))
    lo, hi = order[0], order[-1]
    for metric, table in (("translation_mm", sweep.translation_mm),
                          ("rotation_deg", sweep.rotation_deg)):
        sym, unit = _UNITS[metric]
        what = (f"{sym}(deep) at offset {1e3 * sweep.offsets_s[hi]:g} ms within "
                f"{100 * SYNC_TOLERANCE:g} % of {sym}(deep) at {1e3 * sweep.offsets_s[lo]:g} ms")
        row = table.get(name) if name else None
        if row is None or row[hi] is None or row[lo] is None:
            checks.append(Check(what, "missing: " + (deep.missing if name is None
                                                     else f"no sweep numbers for {name}"), None))
            continue
        v_lo, v_hi = float(row[lo]), float(row[hi])
        numbers = f"{_fmt(v_hi, unit)} vs {_fmt(v_lo, unit)}"
        passed = v_hi <= (1 + SYNC_TOLERANCE) * v_lo * (1 + _REL_EPS)
        # a method worse than a single sensor at the offset is not "unaffected by it"
        singles = ("evo-only", "magnetic-only") if metric == "translation_mm" else ("evo-only",)
        for single in singles:
            srow = table.get(single)
            if srow is not None and srow[hi] is not None and v_hi > float(srow[hi]):
                numbers += f"; worse than {single} ({_fmt(float(srow[hi]), unit)}) there"
                passed = False
        checks.append(Check(what, numbers, passed))
        rival = _best_at(sweep_selfcal(sweep), table, hi)
        if rival is not None and row is not None and row[hi] is not None:
            r_name, r_hi = rival
            checks.append(Check(
                f"{sym}(deep) at offset {1e3 * sweep.offsets_s[hi]:g} ms matches the best "
                "self-calibrating classical fuser there (clock offset estimated online: no "
                "synchronization step either)",
                f"{_fmt(float(row[hi]), unit)} vs {_fmt(r_hi, unit)} [{r_name}]",
                float(row[hi]) <= (1 + MATCH_MARGIN) * r_hi * (1 + _REL_EPS)))
    return checks


def sweep_selfcal(sweep: OffsetSweep) -> list[str]:
    """The sweep's rows of self-calibrating classical fusers (registry group
    ``classical-selfcal``): C4's classical side without a synchronization step."""
    out = []
    for name in sweep.translation_mm:
        try:
            if group_of(name) == SELFCAL_GROUP:
                out.append(name)
        except ConfigError:  # a row of a method this registry does not know
            continue
    return out


def _best_at(names: Sequence[str], table: Mapping[str, Sequence[float | None]],
             i: int) -> tuple[str, float] | None:
    """The lowest of ``names``' values at offset index ``i`` (None: none has one)."""
    vals = [(n, float(table[n][i])) for n in names
            if n in table and table[n][i] is not None and math.isfinite(float(table[n][i]))]
    return min(vals, key=lambda v: v[1]) if vals else None


def _context(methods: Sequence[MethodScores], label: str,
             checks_for: Callable[[_Pick], list[Check]], *, detail: bool = False,
             units: UnitTable | None = None) -> str | None:
    """How each of ``methods`` would fare in a claim's checks (a note, not the verdict); with
    ``detail``, each check's mark and numbers too."""
    parts = []
    for m in methods:
        if not m.usable:
            continue
        cs = checks_for(_Pick(m.name, [m], m.why_not(), units))
        n_ok = sum(bool(c.passed) for c in cs if c.passed is not None)
        text = f"{m.name} {n_ok}/{len(cs)}"
        if detail:
            marks = {True: "✓", False: "✗", None: "?"}
            text += " (" + "; ".join(f"{marks[c.passed]} {c.numbers}" for c in cs) + ")"
        parts.append(text)
    return f"{label}: " + ", ".join(parts) if parts else None


@dataclass
class _Picks:
    """Who the claims compare: the deep method, the references, the classical fusers."""

    deep: _Pick  #: the first method of group ``deep`` (the paper's configuration)
    deep_rest: list[MethodScores]  #: further deep configurations (notes only)
    evo: _Pick
    mag: _Pick
    cal: list[MethodScores]  #: classical fusers in calibrated mode
    uncal: list[MethodScores]  #: classical fusers in uncalibrated mode
    selfcal: list[MethodScores]  #: self-calibrating classical fusers
    best_cal: _Pick
    best_uncal: _Pick
    best_selfcal: _Pick


def _sensor_pick(name: str, by_name: Mapping[str, MethodScores], units: UnitTable | None,
                 tracked: Mapping[str, UnitTable]) -> _Pick:
    """A single-sensor reference: itself where it takes part; under ``MIN_COVERAGE`` (and
    otherwise fine), itself on the frames it tracks where that table is given."""
    from .units import tracked_key

    m = by_name.get(name)
    if m is None:
        return _Pick(name, [], f"{name} not in the comparison", units)
    table = tracked.get(tracked_key(name))
    low = m.status in ("ok", "partial") and m.coverage is not None and not m.usable
    if low and table is not None and name in table.methods:
        return _Pick(f"{name}, on the {100 * (m.coverage or 0.0):.0f} % of frames it tracks",
                     [m], "", table, tracked=True)
    return _Pick(name, [m], f"{name} not in the comparison", units)


def _picks(scores: Mapping[str, MethodScores] | Sequence[MethodScores],
           units: UnitTable | None = None,
           tracked: Mapping[str, UnitTable] | None = None) -> _Picks:
    ms = list(scores.values()) if isinstance(scores, Mapping) else list(scores)
    by_name = {m.name: m for m in ms}
    tracked = tracked or {}
    deep_group = [m for m in ms if m.group == "deep"]
    cal = [m for m in ms if m.group == "classical" and m.calibrated is True]
    uncal = [m for m in ms if m.group == "classical" and m.calibrated is False]
    selfcal = [m for m in ms if m.group == SELFCAL_GROUP]

    def pick(label: str, members: Sequence[MethodScores], missing: str) -> _Pick:
        return _Pick(label, members, missing, units)

    return _Picks(
        deep=pick("deep", deep_group[:1], "no deep method in the comparison"),
        deep_rest=deep_group[1:],
        evo=_sensor_pick("evo-only", by_name, units, tracked),
        mag=_sensor_pick("magnetic-only", by_name, units, tracked),
        cal=cal, uncal=uncal, selfcal=selfcal,
        best_cal=pick("best calibrated classical", cal, "no calibrated classical fuser"),
        best_uncal=pick("best uncalibrated classical", uncal, "no uncalibrated classical fuser"),
        best_selfcal=pick("best self-calibrating classical", selfcal,
                          "no self-calibrating classical fuser"))


def evaluate_claims(scores: Mapping[str, MethodScores] | Sequence[MethodScores],
                    offset_sweep: OffsetSweep | None = None, *,
                    units: UnitTable | None = None,
                    tracked: Mapping[str, UnitTable] | None = None) -> list[ClaimResult]:
    """The claims table C1-C6 from per-method scores (and, for C4, an offset sweep).

    With ``units`` (the common-frame :class:`evaluation.units.UnitTable` of the same methods),
    every comparison is the paired test over units and every value the common-frame one.
    ``tracked``: tables by frame set (those named ``tracked:<sensor>`` are read), for a single
    sensor under ``MIN_COVERAGE`` (module docstring)."""
    p = _picks(scores, units, tracked)
    deep, deep_rest, evo, mag = p.deep, p.deep_rest, p.evo, p.mag
    cal, uncal, best_cal, best_uncal = p.cal, p.uncal, p.best_cal, p.best_uncal
    selfcal, best_selfcal = p.selfcal, p.best_selfcal

    def c1(f: _Pick) -> list[Check]:
        return [_compare(f, "translation_mm", evo, "translation_mm", "beats"),
                _compare(f, "translation_mm", mag, "translation_mm", "beats"),
                _compare(f, "rotation_deg", evo, "rotation_deg", "beats"),
                _compare(f, "direction_deg", mag, "direction_deg", "beats"),
                _compare(f, "translation_at_length_mm", evo, "translation_at_length_mm", "beats"),
                _compare(f, "rotation_at_length_deg", evo, "rotation_at_length_deg", "beats")]

    def c2(f: _Pick) -> list[Check]:
        return [_below(f, "translation_mm", SUB_MM), _below(f, "rotation_deg", SUB_DEG),
                _below(f, "translation_at_length_mm", SUB_MM),
                _below(f, "rotation_at_length_deg", SUB_DEG)]

    def c5(f: _Pick) -> list[Check]:
        return [_is_six_dof(f), _compare(f, "direction_deg", mag, "direction_deg", "beats"),
                _compare(f, "roll_deg", evo, "roll_deg", "matches")]

    rows: list[ClaimResult] = []

    def add(cid: str, claim: str, checks: list[Check], source: str = "",
            notes: Sequence[str | None] = ()) -> None:
        rows.append(ClaimResult(cid, claim, verdict_of(checks), tuple(checks), source,
                                tuple(n for n in notes if n)))

    def c3(f: _Pick) -> list[Check]:
        return [_compare(f, "translation_mm", best_selfcal, "translation_mm", "beats"),
                _compare(f, "rotation_deg", best_selfcal, "rotation_deg", "beats"),
                _compare(f, "translation_mm", best_cal, "translation_mm", "matches"),
                _compare(f, "rotation_deg", best_cal, "rotation_deg", "matches")]

    def c4_fallback(f: _Pick) -> list[Check]:
        return [_compare(f, "translation_mm", best_selfcal, "translation_mm", "matches"),
                _compare(f, "rotation_deg", best_selfcal, "rotation_deg", "matches"),
                _compare(f, "translation_mm", best_cal, "translation_mm", "matches"),
                _compare(f, "rotation_deg", best_cal, "rotation_deg", "matches")]

    def stated(c: Check, label: str) -> str | None:
        """A check as a sentence of a note (None when it lacks a number)."""
        if c.passed is None:
            return None
        return f"{label}: {c.what} is {'true' if c.passed else 'false'} ({c.numbers})"

    def c6(f: _Pick) -> list[Check]:
        return [_compare(f, "translation_mm", best_cal, "translation_mm", "beats"),
                _compare(f, "rotation_deg", best_cal, "rotation_deg", "beats")]

    # the verdict is the first deep method's (the paper's configuration); any other deep
    # configuration in the comparison is summarised beside it, check by check
    def other_deep(checks_for: Callable[[_Pick], list[Check]]) -> str | None:
        return _context(deep_rest, "other deep configurations (checks passed)", checks_for,
                        detail=True, units=units)

    add("C1", "Fusion beats EVO alone and magnetic localization alone", c1(deep),
        notes=[other_deep(c1),
               _context(cal, "classical calibrated fusers (checks passed)", c1, units=units)])
    add("C2", "Sub-millimetre translational and sub-degree rotational accuracy", c2(deep),
        notes=[other_deep(c2),
               _context(cal + selfcal + uncal, "other fusers (checks passed)", c2,
                        units=units)])
    add("C3", "The paper's claim: no sensor calibration needed (deep, its calibration learnt "
        "from motion-capture ground truth, vs the self-calibrating classical fusers, no "
        "calibration step and no ground truth, and the calibrated ones)",
        c3(deep),
        notes=[other_deep(c3),
               stated(_compare(best_selfcal, "translation_mm", best_cal, "translation_mm",
                               "matches"), "do the classical fusers need their calibration "
                      "step"),
               stated(_compare(deep, "translation_mm", best_uncal, "translation_mm", "beats"),
                      "against the uncalibrated classical fusers (identity extrinsics, raw "
                      "clocks; not a verdict)"),
               stated(_compare(best_selfcal, "translation_mm", best_uncal, "translation_mm",
                               "beats"), "self-calibration against no calibration")])
    if offset_sweep is not None:
        sweep = offset_sweep
        add("C4", "No time synchronization needed", _sweep_checks(deep, sweep),
            source="clock-offset sweep",
            notes=[other_deep(lambda f: _sweep_checks(f, sweep)),
                   f"left out of the sweep: {', '.join(sweep.stale)} (the sweep evaluated "
                   "another network under that name; run `fusionlab sweep offset` again)"
                   if sweep.stale else None,
                   None if sweep_selfcal(sweep) else
                   "the sweep holds no self-calibrating classical fuser, so deep is not set "
                   "against the classical side without a synchronization step; run "
                   "`fusionlab sweep offset` with ekf-selfcal,graph-batch-selfcal"])
    else:
        add("C4", "No time synchronization needed", c4_fallback(deep),
            source="fallback: no offset sweep; deep on raw clocks vs the self-calibrating "
                   "classical fusers (clock offset estimated online) and the classical ones "
                   "with calibrated clocks (clock and extrinsic calibration confounded)",
            notes=[other_deep(c4_fallback)])
    add("C5", "Asymmetric 5-DoF magnetic + 6-DoF EVO handled (full rotation, roll included)",
        c5(deep), notes=[other_deep(c5),
                         _context(cal + selfcal + uncal, "classical fusers (checks passed)",
                                  c5, units=units)])
    add("C6", "Open question: does the deep fuser beat the best calibrated classical fuser?",
        c6(deep), notes=[other_deep(c6)])
    return rows


def offset_sweep_c4(scores: Sequence[Mapping[str, MethodScores]],
                    sweep: OffsetSweep) -> ClaimResult:
    """Claim C4 as an offset sweep judges it; ``scores[i]``: every method's numbers at the
    sweep's offset ``sweep.offsets_s[i]``.

    The claims table's C4 row at the smallest offset (source ``clock-offset sweep``), with one
    more note: the level there (T) of deep, the best calibrated classical fuser, evo-only and
    magnetic-only, since a network that is poor everywhere is also insensitive to the offset.
    """
    if len(scores) != len(sweep.offsets_s) or not scores:
        raise ValueError(f"{len(scores)} sets of scores for {len(sweep.offsets_s)} offsets")
    lo = min(range(len(sweep.offsets_s)), key=lambda i: abs(sweep.offsets_s[i]))
    c4 = next(c for c in evaluate_claims(scores[lo], sweep) if c.id == "C4")
    p = _picks(scores[lo])
    parts = []
    for pick in (p.deep, p.best_cal, p.evo, p.mag):
        v, name = pick.value("translation_mm")
        if v is not None:
            parts.append(f"{pick.label} {v:.3g} mm" + (f" [{name}]" if name != pick.label else ""))
    if not parts:
        return c4
    ms = float(sweep.offsets_s[lo]) * 1e3
    return replace(c4, notes=(*c4.notes, f"level at {ms:g} ms, T: " + ", ".join(parts)))


def _rmse(d: Mapping[str, Any] | None) -> float | None:
    if not d:
        return None
    v = d.get("rmse")
    return None if v is None else float(v)


def scores_from_methods(methods: Sequence[Mapping[str, Any]]) -> dict[str, MethodScores]:
    """:class:`MethodScores` from the ``methods`` list of ``results.json``."""
    out = {}
    for m in methods:
        p = m.get("pooled") or {}
        out[m["name"]] = MethodScores(
            name=m["name"], group=m.get("group", "custom"), calibrated=m.get("calibrated"),
            status=m.get("status", "ok"), dof=int(p.get("dof") or 0),
            translation_mm=_rmse(p.get("translation_mm")),
            rotation_deg=_rmse(p.get("rotation_deg")),
            direction_deg=_rmse(p.get("direction_deg")),
            roll_deg=_rmse(p.get("roll_deg")),
            coverage=p.get("coverage"), error=m.get("error"),
            translation_at_length_mm=_at_length(p, "translation_mm_mean"),
            rotation_at_length_deg=_at_length(p, "rotation_deg_mean"))
    return out


def _at_length(pooled: Mapping[str, Any], key: str) -> float | None:
    """The pooled error-against-length value at :data:`CLAIM_LENGTH_M` (None if not scored)."""
    lengths = pooled.get("errors_vs_length") or {}
    values = lengths.get(key)
    for L, v in zip(lengths.get("lengths_m") or [], values or [], strict=False):
        if L is not None and abs(float(L) - CLAIM_LENGTH_M) <= 1e-9:
            return None if v is None else float(v)
    return None
