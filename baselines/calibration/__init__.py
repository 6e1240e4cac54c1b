"""Calibration of the classical methods from training recordings with ground truth.

What a lab would do with a motion-capture system, in four steps (docs/conventions.md, "Frames"):

1. **Hand-eye and EVO scale, per camera** (``hand_eye``): ``A X = X B`` over relative motions of
   pose pairs inside one tracking segment, ``cv2.calibrateHandEye`` for the rotation, a linear
   solve for translation and scale, a robust least-squares refinement of all seven parameters.
2. **Magnetic clocks, per recording (coarse)** (``clock``): cross-correlation of motion profiles
   resampled on a common 100 Hz grid.
3. **Array pose, lever arm, magnet axis and clocks (fine)** (``magnetic``): robust least squares
   of the magnetic samples against the ground truth at the mapped times, alternating between the
   spatial parameters and each recording's clock.
4. **Noise levels** from the residuals: EVO per-frame increments, magnetic position and axis
   (and, for ``graph-batch-tight``, EVO's noise per step and its drift: ``evo_steps``).

:func:`calibrate` (``fit``) runs them and caches the result. For a recording without ground
truth (a test recording never seen in training), :func:`estimate_clock_online` (``online``)
finds the clock from the recording's own streams; :func:`clock_for` is what every classical
method asks. The result is a :class:`Calibration` (``types``); ``config`` holds the options,
``robust`` and ``streams`` what the fits share. A self-calibrating method fits none of this:
:func:`noise_from_streams` (``sensor_noise``) gives it the sensors' noise levels from their
streams alone.

How well a clock can be known is set by the data: the simulator's magnetic errors vary in time
(0.05-1 Hz), which a time shift partly mimics. The errors of a calibration against the
simulator's truth, and that limit (the clock fit with the true spatial calibration), are
evaluation's (``evaluation.calibration_check``).

Each name imports its module on first use: ``baselines.calibration.types`` alone stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "Calibration": "types",
    "ClockModel": "types",
    "NoiseModel": "types",
    "NOMINAL_M_B": "types",
    "NOMINAL_P_BM_M": "types",
    "CalibrationError": "config",
    "HandEyeMethod": "config",
    "RobustLoss": "config",
    "ProfileKind": "config",
    "ClockSearchConfig": "config",
    "CalibrationConfig": "config",
    "MotionPairs": "hand_eye",
    "motion_pairs": "hand_eye",
    "HandEyeResult": "hand_eye",
    "calibrate_hand_eye": "hand_eye",
    "evo_noise_levels": "hand_eye",
    "increment_errors": "hand_eye",
    "EvoStepNoise": "evo_steps",
    "StepNoise": "evo_steps",
    "EvoDrift": "evo_steps",
    "DriftWalk": "evo_steps",
    "fit_evo_step_noise": "evo_steps",
    "fit_evo_drift": "evo_steps",
    "fit_evo_models": "evo_steps",
    "ClockEstimate": "clock",
    "ClockResidual": "clock",
    "estimate_clock_xcorr": "clock",
    "clock_for": "online",
    "estimate_clock_online": "online",
    "estimate_clock_online_detailed": "online",
    "MagneticResult": "magnetic",
    "calibrate_magnetic": "magnetic",
    "fit_clock_to_ground_truth": "magnetic",
    "calibrate": "fit",
    "noise_from_streams": "sensor_noise",
    "evo_roughness": "sensor_noise",
}

__all__ = list(_WHERE)


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
        globals()[name] = value  # found once, then a plain attribute
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
