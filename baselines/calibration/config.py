"""What calibration is asked to do: its options, and the error it raises on data it cannot use.

Every default of :class:`CalibrationConfig` (and of the :class:`ClockSearchConfig` inside it) is
what the benchmark figures used; ``to_dict`` is the JSON form that keys the calibration cache and
goes into ``Calibration.report``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from enum import Enum
from typing import Any

from fusionlab.errors import MethodError

__all__ = ["CalibrationError", "HandEyeMethod", "RobustLoss", "ProfileKind", "ClockSearchConfig",
           "CalibrationConfig"]


class CalibrationError(MethodError):
    """Training data that cannot be calibrated from (no ground truth, too little motion, ...)."""


class HandEyeMethod(Enum):
    """The solver of ``cv2.calibrateHandEye`` used for the initial hand-eye rotation."""

    TSAI = "tsai"
    PARK = "park"
    HORAUD = "horaud"
    ANDREFF = "andreff"
    DANIILIDIS = "daniilidis"

    @property
    def cv2_flag(self) -> int:
        import cv2  # only the hand-eye fit needs it

        return int(getattr(cv2, f"CALIB_HAND_EYE_{self.name}"))


class RobustLoss(Enum):
    """The loss of ``scipy.optimize.least_squares`` on residuals normalized by their sigma."""

    LINEAR = "linear"
    HUBER = "huber"
    SOFT_L1 = "soft_l1"
    CAUCHY = "cauchy"


class ProfileKind(Enum):
    """What motion profile the clock cross-correlation compares."""

    POSITION = "position"  #: magnet position and axis components, after a rigid pre-alignment
    VELOCITY = "velocity"  #: their time derivatives, after the same pre-alignment
    SPEED = "speed"  #: speed and axis rate: frame-invariant, no alignment (noisiest)


@dataclass(frozen=True)
class ClockSearchConfig:
    """How motion profiles are built and cross-correlated, and how the offset is refined."""

    profile: ProfileKind = ProfileKind.POSITION
    grid_s: float = 0.01  #: common resampling grid (100 Hz: finer than both sensors)
    smoothing_s: float = 0.05  #: Gaussian kernel sigma (derivative profiles use >= 0.3 s)
    max_offset_s: float = 0.5  #: lags searched: |t0| <= this (DESIGN: tens of ms)
    max_gap_s: float = 0.25  #: a gap in the magnetic stream longer than this cuts the profile
    min_overlap_s: float = 5.0  #: lags whose valid overlap is shorter are not considered
    refine: bool = True  #: online: least-squares refinement after the cross-correlation
    window_s: float = 20.0  #: online refinement: one rigid T_SV per window this long
    fit_drift_online: bool = False  #: online: fit the drift too (with the prior below)
    drift_prior: float = 50e-6  #: 1-sigma prior on the drift (DESIGN: tens of ppm)

    def __post_init__(self) -> None:
        for name in ("grid_s", "smoothing_s", "max_offset_s", "max_gap_s", "window_s",
                     "drift_prior"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ClockSearchConfig.{name} must be > 0, got {v}")


@dataclass(frozen=True)
class CalibrationConfig:
    """Options of :func:`baselines.calibration.calibrate` (every default is what the benchmark
    figures used)."""

    #: pose-pair spans (s) for the hand-eye motions; several spans mix short (little drift) and
    #: long (more rotation, better conditioned) motions
    pair_spans_s: tuple[float, ...] = (0.5, 1.0, 2.0)
    pair_stride_s: float = 0.2  #: spacing of the pairs' first frames
    min_pair_rotation_deg: float = 2.0  #: pairs rotating less say little about R_BC
    hand_eye_method: HandEyeMethod = HandEyeMethod.PARK
    cv2_chunk_s: float = 10.0  #: calibrateHandEye runs on chunks of one segment this long
    cv2_stride_s: float = 0.5  #: ... with poses this far apart
    robust_loss: RobustLoss = RobustLoss.HUBER
    robust_scale: float = 2.0  #: loss threshold in sigmas of the normalized residuals
    mag_alternations: int = 3  #: spatial / clock alternations of the magnetic fit
    mag_decimation: int = 4  #: every n-th sample in the spatial fits before the final one
    #: fit each training recording's drift too (with the prior ``clock.drift_prior``). Off by
    #: default: on the benchmark 60-70 s of magnetic data cannot see tens of ppm (the fitted
    #: drifts came out at hundreds of ppm and doubled the clock error on the later test frames)
    fit_clock_drift: bool = False
    clock: ClockSearchConfig = field(default_factory=ClockSearchConfig)

    def __post_init__(self) -> None:
        if not self.pair_spans_s or min(self.pair_spans_s) <= 0:
            raise ValueError(f"pair_spans_s must be positive spans, got {self.pair_spans_s}")
        if not self.pair_stride_s > 0 or not self.cv2_chunk_s > 0 or not self.cv2_stride_s > 0:
            raise ValueError("pair_stride_s, cv2_chunk_s and cv2_stride_s must be > 0")
        if self.mag_decimation < 1:
            raise ValueError(f"mag_decimation must be >= 1, got {self.mag_decimation}")
        if self.mag_alternations < 1:
            raise ValueError(f"mag_alternations must be >= 1, got {self.mag_alternations}")
        if not self.robust_scale > 0:
            raise ValueError(f"robust_scale must be > 0, got {self.robust_scale}")

    def to_dict(self) -> dict[str, Any]:
        return _plain(asdict(self))


def _plain(x: Any) -> Any:
    """Enums to their values, tuples to lists (JSON-ready)."""
    if isinstance(x, Enum):
        return x.value
    if isinstance(x, Mapping):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x

