"""What a comparison produces: method results, the comparison result, its options.

The data types of :func:`evaluation.harness.compare`, in a module of their own so that the
report, the plots and the claims read a result without importing the runner that made it
(``harness -> results <- report, plots``; no cycle). :mod:`evaluation.harness` re-exports them.
:class:`~fusionlab.fuser.DeepPolicy`, the option that says how the deep methods get their
weights, lives beside the fitting protocol in the core and is re-exported here.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from enum import Enum
from typing import TYPE_CHECKING, Any

from fusionlab.errors import ConfigError
from fusionlab.fuser import DeepPolicy, Estimate
from fusionlab.types import Recording

from .scoring import PooledScore, RecordingScore, ScoringOptions, json_clean, json_float

if TYPE_CHECKING:
    from .claims import ClaimResult
    from .units import UnitTable

__all__ = [
    "MethodStatus",
    "DeepPolicy",
    "CompareOptions",
    "BOUND_CALIBRATIONS",
    "MethodResult",
    "ComparisonResult",
    "RESULTS_FORMAT",
    "RESULTS_VERSION",
    "RESERVED_NAMES",
]

RESULTS_FORMAT = "fusionlab-comparison"
RESULTS_VERSION = 2  #: 2: "units" (per-recording sums, common and own frames), claims on them
#: Names a method may not take (they name folders of the report).
RESERVED_NAMES = ("ground-truth",)

class MethodStatus(Enum):
    """How a method's run ended."""

    OK = "ok"  #: fitted, and estimated every test recording
    PARTIAL = "partial"  #: fitted, but failed on some test recordings
    FAILED = "failed"  #: exception in fit, or on every test recording
    UNAVAILABLE = "unavailable"  #: cannot be built here (module missing, no trained checkpoint)


#: :attr:`CompareOptions.bound_calibration`'s values (``fusionlab compare --bound-calibration``)
BOUND_CALIBRATIONS = ("known", "trained")


@dataclass(frozen=True)
class CompareOptions:
    """Options of :func:`compare` beyond the method list and split."""

    scoring: ScoringOptions = field(default_factory=ScoringOptions)
    deep: DeepPolicy = DeepPolicy.AUTO
    #: the Cramér-Rao bound beside the methods (``evaluation/bound.py``); False: not computed
    #: (``results.json`` ``bound.status`` says "off")
    bound: bool = True
    #: ``"known"``: the bound with the calibration known; ``"trained"``: also the bound with
    #: the array calibrated on the training part (``results.json`` ``bound.
    #: calibration_trained``; :data:`evaluation.bound.CALIBRATED_ON_TRAINING`), several times
    #: the known one's cost
    bound_calibration: str = "known"
    #: also the *filtering* bound (``results.json`` ``bound.filtering``: each frame given the
    #: measurements up to its own instant, the limit of a causal method), at every this-many
    #: frames and the last, with the calibration of the last bound asked for (trained where
    #: ``bound_calibration`` is); None: not computed. About ``frames / (2 stride)`` times
    #: that bound's cost
    bound_filtering_stride: int | None = None

    def __post_init__(self) -> None:
        if self.bound_calibration not in BOUND_CALIBRATIONS:
            raise ConfigError(f"bound_calibration must be {' or '.join(BOUND_CALIBRATIONS)}, "
                              f"got {self.bound_calibration!r}")
        fs = self.bound_filtering_stride
        if fs is not None and not (isinstance(fs, int) and fs >= 1):
            raise ConfigError(f"bound_filtering_stride must be None or an integer >= 1, got "
                              f"{fs!r}")

    def to_dict(self) -> dict[str, Any]:
        return {**self.scoring.to_dict(), "deep": self.deep.value}


@dataclass(frozen=True, eq=False)
class MethodResult:
    """One method's run: status, error, estimates, scores, and its calibration if it has one."""

    name: str
    group: str
    calibrated: bool | None
    status: MethodStatus
    error: str | None = None
    traceback: str | None = None
    fit_time_s: float | None = None
    #: CPU time of this process (fit, estimates) in the worker: comparable under machine load
    cpu_time_s: float | None = None
    estimates: Mapping[str, Estimate] = field(default_factory=dict)
    recording_errors: Mapping[str, str] = field(default_factory=dict)
    scores: Mapping[str, RecordingScore] = field(default_factory=dict)
    pooled: PooledScore | None = None
    calibration: Mapping[str, Any] | None = None  #: Calibration.to_dict() of the fitted method
    calibration_check: Mapping[str, Any] | None = None  #: errors against the truth
    #: a deep method's learnt per-camera extrinsics against the truth
    #: (:func:`evaluation.calibration_check.check_learnt_extrinsics`)
    extrinsics_check: Mapping[str, Any] | None = None
    #: how a trained method's weights were trained (a deep method's checkpoint: seconds, seconds
    #: per epoch, epochs, training frames; ``deep.fuser.EndoVMFuseNet.training_info``)
    training: Mapping[str, Any] | None = None
    notes: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """Whether there are scores to report (status ok or partial)."""
        return self.pooled is not None

    def to_dict(self, *, tum_paths: Mapping[str, str] | None = None) -> dict[str, Any]:
        recs = []
        for rec in sorted(set(self.scores) | set(self.recording_errors)):
            entry: dict[str, Any] = {"recording": rec}
            if rec in self.scores:
                entry.update(self.scores[rec].to_dict())
                entry["status"] = "ok"
            else:
                entry["status"] = "failed"
                entry["error"] = self.recording_errors[rec]
            if tum_paths and rec in tum_paths:
                entry["tum"] = tum_paths[rec]
            recs.append(entry)
        return {
            "name": self.name, "group": self.group, "calibrated": self.calibrated,
            "status": self.status.value, "error": self.error, "traceback": self.traceback,
            "fit_time_s": json_float(self.fit_time_s),
            "cpu_time_s": json_float(self.cpu_time_s),
            "pooled": None if self.pooled is None else self.pooled.to_dict(),
            "recordings": recs,
            "calibration": None if self.calibration is None else dict(self.calibration),
            "calibration_check": (None if self.calibration_check is None
                                  else dict(self.calibration_check)),
            "extrinsics_check": (None if self.extrinsics_check is None
                                 else dict(self.extrinsics_check)),
            **({} if self.training is None else {"training": dict(self.training)}),
            "notes": list(self.notes),
        }


@dataclass(frozen=True, eq=False)
class ComparisonResult:
    """Everything a comparison produced.

    ``recordings`` are the split's test parts *with* ground truth and truth (for scoring and
    plots; no method ever saw those fields). ``methods`` keep the order they were given in.
    """

    dataset: Mapping[str, Any]
    protocol: Mapping[str, Any]
    methods: tuple[MethodResult, ...]
    recordings: Mapping[str, Recording]
    options: CompareOptions
    workers: int
    wall_time_s: float
    notes: tuple[str, ...] = ()
    diagnostics: Mapping[str, Any] = field(default_factory=dict)
    #: the physical limit on the same test frames (:func:`evaluation.bound.comparison_bound`:
    #: ``status`` ok, not available with the reason, off or failed); None: not asked for
    bound: Mapping[str, Any] | None = None

    def method(self, name: str) -> MethodResult:
        for m in self.methods:
            if m.name == name:
                return m
        raise ConfigError(f"no method '{name}' in this comparison; it has "
                          f"{', '.join(m.name for m in self.methods)}")

    @property
    def method_names(self) -> list[str]:
        return [m.name for m in self.methods]

    def unit_tables(self) -> dict[str, UnitTable]:
        """Per-recording sums of every scored method, on the common frames (the headline), on
        each method's own valid frames and on the common frames each single sensor tracks
        (:mod:`evaluation.units`); computed once per result (``results.json``, the report and
        the figures read the same tables)."""
        return dict(self._unit_tables)

    @functools.cached_property
    def _unit_tables(self) -> dict[str, UnitTable]:
        from .units import frame_sets, unit_table

        return {k: unit_table(self, k) for k in frame_sets(self)}

    def to_dict(self, *, tum_paths: Mapping[str, Mapping[str, str]] | None = None,
                claims: Sequence[ClaimResult] | None = None) -> dict[str, Any]:
        """JSON-ready (no NaN: None), claims included: ``claims`` as given (the report
        evaluates them once, with the offset sweep), else evaluated here without a sweep."""
        from .claims import evaluate_claims, scores_from_methods

        tum_paths = tum_paths or {}
        d = {
            "format": RESULTS_FORMAT, "version": RESULTS_VERSION,
            "dataset": dict(self.dataset), "protocol": dict(self.protocol),
            "options": self.options.to_dict(),
            "run": {"workers": self.workers, "wall_time_s": json_float(self.wall_time_s),
                    "notes": list(self.notes)},
            "methods": [m.to_dict(tum_paths=tum_paths.get(m.name)) for m in self.methods],
            "diagnostics": dict(self.diagnostics),
        }
        if self.bound is not None:
            d["bound"] = dict(self.bound)
        tables = self.unit_tables()
        d["units"] = {k: t.to_dict() for k, t in tables.items()}
        if claims is None:
            claims = evaluate_claims(scores_from_methods(d["methods"]), units=tables["common"],
                                     tracked=tables)
        d["claims"] = [c.to_dict() for c in claims]
        return json_clean(d)
