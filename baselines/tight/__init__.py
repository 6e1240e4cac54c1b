"""Tightly coupled fusion on the 64 raw Hall readings (docs/conventions.md, "Tightly coupled
fusion"; docs/architecture.md, section 2).

One trade per module: ``field`` (the ring's field, dipole plus axial octupole, and its analytic
gradients), ``model`` (the readings given the body pose: :class:`ArrayCalibration`,
:class:`HallModel`), ``fit`` (the array calibration on training data, :func:`fit_array`),
``filter`` (``ekf-tight``: :class:`EKFTight`, :class:`TightStream`), ``drift`` (EVO's
increments with their drift, as the graph's factors), ``graph`` (``graph-batch-tight``:
:class:`GraphBatchTight`, imported with gtsam on first use).
"""

from __future__ import annotations

from typing import Any

from .field import RingModel, field_along, field_components, fit_kappa, octupole_kappa
from .filter import EKFTight, HallSample, TightConfig, TightStream, hall_usable, tight_measurements
from .fit import MAX_ARRAY_FIT_SAMPLES, ArrayFitConfig, fit_array, fit_clocks, training_samples
from .model import NOMINAL_HALL_SIGMA_T, ArrayCalibration, HallModel

__all__ = [
    "RingModel", "octupole_kappa", "fit_kappa", "field_along", "field_components",
    "ArrayCalibration", "HallModel", "NOMINAL_HALL_SIGMA_T",
    "ArrayFitConfig", "fit_array", "fit_clocks", "training_samples", "MAX_ARRAY_FIT_SAMPLES",
    "TightConfig", "HallSample", "EKFTight", "TightStream", "hall_usable", "tight_measurements",
    "GraphBatchTight", "GraphTightConfig",
]


def __getattr__(name: str) -> Any:
    """The graph fuser loads gtsam: imported when first asked for."""
    if name in ("GraphBatchTight", "GraphTightConfig"):
        from . import graph

        return getattr(graph, name)
    raise AttributeError(f"module 'baselines.tight' has no attribute {name!r}")
