"""What a sweep runs: its default methods and its options (how the deep methods are trained).

The deep training modes are described in :mod:`evaluation.sweeps.deep_plan`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

from fusionlab.errors import ConfigError
from fusionlab.options import parse_enum

from .factors import NoiseTarget, SweepKind

__all__ = [
    "DeepTraining",
    "DEEP_METHOD",
    "DEFAULT_METHODS",
    "EXTRA_DEEP_METHODS",
    "default_methods",
    "DEFAULT_DEEP_BUDGET_S",
    "SweepOptions",
]


class DeepTraining(Enum):
    """How the deep method meets the swept data (see :mod:`evaluation.sweeps.deep_plan`)."""

    #: the benchmark's network (shipped checkpoint, else trained now on the benchmark's training
    #: part), evaluated at every value
    BENCHMARK = "benchmark"
    ONCE = "once"  #: trained once on this sweep's nominal data, evaluated at every value
    PER_VALUE = "per-value"  #: trained on each value's training part


DEEP_METHOD = "endo-vmfusenet"
#: The default methods: both single sensors, EKF and the batch graph in both modes, the network.
DEFAULT_METHODS: tuple[str, ...] = (
    "evo-only", "magnetic-only", "ekf", "ekf-uncalibrated", "graph-batch",
    "graph-batch-uncalibrated", DEEP_METHOD,
)
#: Deep configurations beyond the paper that the offset and noise sweeps add to the defaults
#: (evaluated as shipped; the calibration sweep, which retrains per value, leaves them out).
EXTRA_DEEP_METHODS: tuple[str, ...] = ("endo-vmfusenet-anchored",)


def default_methods(kind: SweepKind | str) -> tuple[str, ...]:
    """The methods a sweep of ``kind`` runs when none are given."""
    kind = parse_enum(SweepKind, kind, "sweep kind")
    return DEFAULT_METHODS + (() if kind is SweepKind.CALIBRATION else EXTRA_DEEP_METHODS)


def _deep_names() -> set[str]:
    """Registry names of the deep group (each planned by the sweep, see
    :mod:`evaluation.sweeps.deep_plan`)."""
    from fusionlab.registry import METHODS

    return {n for n, s in METHODS.items() if s.group == "deep"}


#: Default training-time cap of the deep method (s) per :class:`DeepTraining` mode.
DEFAULT_DEEP_BUDGET_S: dict[DeepTraining, float] = {
    DeepTraining.BENCHMARK: 300.0, DeepTraining.ONCE: 120.0, DeepTraining.PER_VALUE: 60.0,
}
_DEFAULT_DEEP_TRAINING = {
    SweepKind.OFFSET: DeepTraining.BENCHMARK,
    SweepKind.NOISE: DeepTraining.BENCHMARK,
    SweepKind.CALIBRATION: DeepTraining.PER_VALUE,
    # the realism factors change what the networks learn from: retrained at every value
    SweepKind.EVO_LOSSES: DeepTraining.PER_VALUE,
    SweepKind.EVO_DRIFT: DeepTraining.PER_VALUE,
    SweepKind.TAILS: DeepTraining.PER_VALUE,
    SweepKind.MAG_AXIS: DeepTraining.PER_VALUE,
}


@dataclass(frozen=True)
class SweepOptions:
    """Options of :func:`run_sweep` beyond kind, values, methods, data and seed."""

    noise_target: NoiseTarget = NoiseTarget.BOTH  #: noise sweep only
    #: None: BENCHMARK for offset and noise, PER_VALUE for calibration and the realism factors
    deep_training: DeepTraining | None = None
    deep_budget_s: float | None = None  #: training-time cap (s); None: DEFAULT_DEEP_BUDGET_S
    #: epoch cap of each training (early stopping still applies). Given alone it replaces the
    #: time cap, so that what a value's network learns does not depend on the machine's load;
    #: with ``deep_budget_s`` both caps apply
    deep_epochs: int | None = None
    #: evaluate this checkpoint at every value instead of finding or training one (it must have
    #: been trained in this lab, i.e. with this seed); not with PER_VALUE
    deep_checkpoint: Path | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "noise_target", parse_enum(NoiseTarget, self.noise_target,
                                                       "noise target"))
        if self.deep_training is not None:
            object.__setattr__(self, "deep_training", parse_enum(DeepTraining, self.deep_training,
                                                            "deep training mode"))
        b = self.deep_budget_s
        if b is not None and not (isinstance(b, (int, float)) and math.isfinite(b) and b > 0):
            raise ConfigError(f"deep_budget_s must be a positive number of seconds, got {b!r}")
        e = self.deep_epochs
        if e is not None and (isinstance(e, bool) or not isinstance(e, int) or e < 1):
            raise ConfigError(f"deep_epochs must be a whole number of epochs >= 1, got {e!r}")
        if self.deep_checkpoint is not None:
            object.__setattr__(self, "deep_checkpoint", Path(self.deep_checkpoint))

    def training_for(self, kind: SweepKind) -> DeepTraining:
        return self.deep_training or _DEFAULT_DEEP_TRAINING[kind]

    def budget_for(self, mode: DeepTraining) -> float | None:
        """The training-time cap (s) of ``mode``; None when only an epoch cap is given."""
        if self.deep_budget_s is not None:
            return float(self.deep_budget_s)
        return None if self.deep_epochs is not None else DEFAULT_DEEP_BUDGET_S[mode]
