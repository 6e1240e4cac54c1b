"""The factors a sweep varies: what a level means, its units, default values and range.

**The factors** (:class:`SweepKind`; everything else stays at the preset's defaults). How a level
changes the simulator is the simulator's own API (:mod:`fusionlab.sim.variations`); this module
names the factors, checks their values and maps each onto that API:

- ``offset``: the magnetic clock offset ``t0`` of every recording, in seconds (default values
  0, 50, 100, 150, 200 ms): ``ClockParams.offset_min_abs_s = offset_max_abs_s = |v|`` with the sign
  fixed by the sign of ``v`` (``OffsetSign.POSITIVE`` for ``v >= 0``: the magnetic system started
  first). Drift (+-50 ppm), jitter and drops stay as drawn by default, so ``truth.clock_offset_s``
  equals ``v`` exactly (:func:`fusionlab.sim.variations.with_clock_offset`).
- ``calibration``: the misalignment level ``L`` of hand-eye and array (default 0, 2.5, 5, 7.5, 10):
  fixed magnitudes, fixed random directions. Every camera's ``T_BC`` is rotated by exactly ``L``
  deg about a random axis and displaced by exactly ``L`` mm in a random direction; the array pose
  ``T_WS`` likewise (``L`` deg, ``L`` mm). The axes and directions come from one stream of
  ``seed`` and are the same at every level, so the curves differ only in magnitude (common random
  numbers); at ``L = 0`` both are the identity, the uncalibrated methods' assumption
  (:func:`fusionlab.sim.variations.with_misalignment`). The capsule's magnet (``p_BM``, ``m_B``)
  keeps the misalignment drawn with the default :class:`~fusionlab.sim.simulate.MountParams`,
  identical at every level: the sweep varies the two calibrations the paper says its network
  does without, nothing else.
- ``noise``: a factor on the *random* errors of both sensors (default x0.5, x1, x2, x3, x4;
  :class:`NoiseTarget` picks Hall only or EVO only): the Hall readings' white noise
  ``HallArrayParams.noise_T``, and EVO's per-frame white noise (``trans_noise_frac``,
  ``trans_noise_floor_m``, ``rot_noise_rad``, ``rot_noise_frac``) and its wandering bias, i.e. its
  drift (``trans_bias_init``, ``trans_bias_walk_per_sqrt_m``, ``rot_bias_init_rad_per_m``,
  ``rot_bias_walk_rad_per_m_sqrt_m``). Systematic errors are kept: Hall gains, offsets,
  placement and tilt, the coil residual and background; EVO's scale error, tracking losses,
  relocalization jumps and outliers (:func:`fusionlab.sim.variations.with_noise_scale`).

- the realism factors (on ``--preset realistic``; every one acts through
  :mod:`fusionlab.sim.variations`, and the deep methods are retrained at every value by
  default, since each changes the data they learn from): ``evo-losses``, a factor on every
  camera's tracking-loss rate (default x0.25, x0.5, x1, x2, x4: EVO's tracked share);
  ``evo-drift``, a factor on EVO's wandering bias and scale drift (x0.5 ... x4);
  ``tails``, the degrees of freedom of EVO's Student-t per-frame noise (0: Gaussian, 30, 10, 5,
  3: heavier and heavier tails); ``mag-axis``, a factor on the magnetic error sources that
  disturb the axis (the iron image's coupling, the cores' hysteresis, the magnetization's
  deviation; x0 ... x2).

A new factor is a :class:`SweepKind` member, its :class:`FactorSpec` in :data:`FACTORS` and its
branch in :func:`sweep_config` (or, for the lab set-up, in
:func:`evaluation.sweeps.data.simulate_sweep_dataset`), over a function of
:mod:`fusionlab.sim.variations`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np

from fusionlab.errors import ConfigError
from fusionlab.options import parse_enum
from fusionlab.sim.simulate import LabSetup, SimConfig
from fusionlab.sim.variations import (
    with_clock_offset,
    with_evo_drift,
    with_evo_losses,
    with_evo_tails,
    with_magnetic_distortion,
    with_misalignment,
    with_noise_scale,
)

__all__ = [
    "SweepKind",
    "NoiseTarget",
    "FactorSpec",
    "FACTORS",
    "check_values",
    "check_seed",
    "sweep_config",
    "check_factor_acts",
    "misaligned_lab",
]

_MAX_VALUES = 25


class SweepKind(Enum):
    """Which factor a sweep varies."""

    OFFSET = "offset"  #: magnetic clock offset t0 (s)
    CALIBRATION = "calibration"  #: hand-eye and array misalignment level (deg and mm)
    NOISE = "noise"  #: factor on the sensors' random errors
    EVO_LOSSES = "evo-losses"  #: factor on EVO's tracking-loss rates
    EVO_DRIFT = "evo-drift"  #: factor on EVO's drift (wandering bias, scale drift)
    TAILS = "tails"  #: degrees of freedom of EVO's Student-t noise (0: Gaussian)
    MAG_AXIS = "mag-axis"  #: factor on the magnetic error sources that disturb the axis


class NoiseTarget(Enum):
    """Which sensor's random errors the noise sweep scales."""

    BOTH = "both"
    HALL = "hall"
    EVO = "evo"



@dataclass(frozen=True)
class FactorSpec:
    """A sweep's factor: its name, units, default values and allowed range."""

    kind: SweepKind
    label: str
    unit: str  #: unit of the library's values
    display_unit: str  #: unit of the CLI's ``--values``, of plots and tables
    display_scale: float  #: display value = library value * display_scale
    defaults: tuple[float, ...]
    lo: float
    hi: float
    lo_inclusive: bool
    description: str

    def display(self, v: float) -> float:
        return float(v) * self.display_scale

    def axis_label(self) -> str:
        return f"{self.label} ({self.display_unit})"


FACTORS: dict[SweepKind, FactorSpec] = {
    SweepKind.OFFSET: FactorSpec(
        SweepKind.OFFSET, "magnetic clock offset t0", "s", "ms", 1e3,
        (0.0, 0.05, 0.10, 0.15, 0.20), -1.0, 1.0, True,
        "every recording's magnetic clock offset t0 = v exactly (sign of v: which system "
        "started first); drift, jitter and drops as by default"),
    SweepKind.CALIBRATION: FactorSpec(
        SweepKind.CALIBRATION, "hand-eye and array misalignment", "deg and mm", "deg / mm", 1.0,
        (0.0, 2.5, 5.0, 7.5, 10.0), 0.0, 30.0, True,
        "T_BC of every camera and T_WS rotated by exactly L deg about fixed random axes and "
        "displaced by exactly L mm in fixed random directions; magnet p_BM, m_B as by default"),
    SweepKind.NOISE: FactorSpec(
        SweepKind.NOISE, "sensor noise factor", "x nominal", "x nominal", 1.0,
        (0.5, 1.0, 2.0, 3.0, 4.0), 0.0, 20.0, False,
        "random errors scaled: Hall white noise; EVO white noise and drift (bias); systematic "
        "errors kept"),
    SweepKind.EVO_LOSSES: FactorSpec(
        SweepKind.EVO_LOSSES, "EVO tracking-loss rate factor", "x nominal", "x nominal", 1.0,
        (0.25, 0.5, 1.0, 2.0, 4.0), 0.0, 20.0, True,
        "every camera's tracking-loss rate scaled (durations and new-map share kept)"),
    SweepKind.EVO_DRIFT: FactorSpec(
        SweepKind.EVO_DRIFT, "EVO drift factor", "x nominal", "x nominal", 1.0,
        (0.5, 1.0, 2.0, 3.0, 4.0), 0.0, 20.0, True,
        "every camera's wandering bias and scale drift scaled; per-frame noise kept"),
    SweepKind.TAILS: FactorSpec(
        SweepKind.TAILS, "EVO noise degrees of freedom (0: Gaussian)", "dof", "dof", 1.0,
        (0.0, 3.0, 5.0, 10.0, 30.0), 0.0, 1000.0, True,
        "every camera's per-frame noise Student-t with v degrees of freedom, same variance"),
    SweepKind.MAG_AXIS: FactorSpec(
        SweepKind.MAG_AXIS, "magnetic axis-distortion factor", "x nominal", "x nominal", 1.0,
        (0.0, 0.5, 1.0, 1.5, 2.0), 0.0, 20.0, True,
        "the iron image's coupling, the cores' hysteresis and the magnetization's deviation "
        "scaled (nothing to scale on the benchmark: use the realistic preset)"),
}


def check_values(kind: SweepKind | str, values: Sequence[float] | None = None
                 ) -> tuple[float, ...]:
    """The values of a sweep in library units, sorted ascending; ConfigError if any is bad."""
    kind = parse_enum(SweepKind, kind, "sweep kind")
    spec = FACTORS[kind]
    if values is None:
        return spec.defaults
    if isinstance(values, np.ndarray):
        values = values.ravel().tolist()
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
        raise ConfigError(f"sweep values must be a sequence of numbers, got {values!r}")
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise ConfigError(f"sweep values must be numbers, got {list(values)!r}") from None
    if not out:
        raise ConfigError("a sweep needs at least one value")
    if len(out) > _MAX_VALUES:
        raise ConfigError(f"a sweep takes at most {_MAX_VALUES} values, got {len(out)}")
    for v in out:
        low_ok = v >= spec.lo if spec.lo_inclusive else v > spec.lo
        if not (math.isfinite(v) and low_ok and v <= spec.hi):
            lo = f"{spec.display(spec.lo):g} {'<=' if spec.lo_inclusive else '<'}"
            raise ConfigError(f"{kind.value} sweep value {spec.display(v):g} "
                              f"{spec.display_unit} is outside {lo} v <= "
                              f"{spec.display(spec.hi):g} {spec.display_unit}")
    if len(set(out)) != len(out):
        raise ConfigError(f"sweep values repeat: {[spec.display(v) for v in out]}")
    return tuple(sorted(out))



def check_seed(seed: int) -> int:
    """``seed`` as an int; ConfigError unless it is an integer >= 0."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def sweep_config(kind: SweepKind | str, value: float, base: SimConfig | None = None, *,
                 noise_target: NoiseTarget | str = NoiseTarget.BOTH) -> SimConfig:
    """``base`` (default: SimConfig()) with the factor set to ``value`` (calibration: unchanged,
    its factor acts on the lab set-up, :func:`misaligned_lab`)."""
    kind = parse_enum(SweepKind, kind, "sweep kind")
    noise_target = parse_enum(NoiseTarget, noise_target, "noise target")
    (value,) = check_values(kind, [value])
    base = base or SimConfig()
    if kind is SweepKind.OFFSET:
        return with_clock_offset(base, value)
    if kind is SweepKind.NOISE:
        return with_noise_scale(base, value,
                                hall=noise_target in (NoiseTarget.BOTH, NoiseTarget.HALL),
                                evo=noise_target in (NoiseTarget.BOTH, NoiseTarget.EVO))
    realism = {SweepKind.EVO_LOSSES: with_evo_losses, SweepKind.EVO_DRIFT: with_evo_drift,
               SweepKind.TAILS: with_evo_tails, SweepKind.MAG_AXIS: with_magnetic_distortion}
    if kind in realism:
        return realism[kind](base, value)
    return base


def check_factor_acts(kind: SweepKind | str, values: Sequence[float], base: SimConfig,
                      preset: str, *, noise_target: NoiseTarget | str = NoiseTarget.BOTH) -> None:
    """ConfigError when ``values`` of ``kind`` all simulate the same data on ``base`` (the
    configuration of the preset named ``preset``): a factor that scales error sources the preset
    does not have (``mag-axis`` on the benchmark, whose magnet has no image, hysteresis or
    magnetization deviation) would give one result many times over. The calibration level acts
    on the lab set-up, never on ``base``, and is not checked; neither is a single value."""
    kind = parse_enum(SweepKind, kind, "sweep kind")
    if kind is SweepKind.CALIBRATION or len(values) < 2:
        return
    configs = [sweep_config(kind, v, base, noise_target=noise_target) for v in values]
    if all(c == configs[0] for c in configs[1:]):
        spec = FACTORS[kind]
        shown = ", ".join(f"{spec.display(v):g}" for v in values)
        raise ConfigError(f"{kind.value} at {shown} {spec.display_unit} simulates the same data "
                          f"on the preset '{preset}' (it has none of what the factor scales: "
                          f"{spec.description}); use a preset that has it (e.g. realistic)")


def misaligned_lab(lab: LabSetup, level: float, seed: int) -> LabSetup:
    """``lab`` with ``T_BC`` (every camera) and ``T_WS`` off by exactly ``level`` deg and mm.

    Rotation axes and displacement directions are drawn from their own stream of ``seed``, the
    same at every level; ``level = 0`` gives identities. Array instance, magnet and moment stay
    (:func:`fusionlab.sim.variations.with_misalignment`).
    """
    (level,) = check_values(SweepKind.CALIBRATION, [level])
    return with_misalignment(lab, level, level, seed=check_seed(seed))
