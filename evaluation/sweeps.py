"""Sweeps: re-simulate with one factor varied, run the methods, RMSE against the factor.

``run_sweep(kind, values, methods)`` simulates one dataset per value of the varied factor, runs
:func:`evaluation.harness.compare` on each (same protocol as ``fusionlab compare``: fit on the
``paper`` split's training part, estimate its test part, score without alignment) and returns a
:class:`SweepResult`; with ``out_dir`` it writes ``results.json``, ``rmse_vs_<kind>.png`` and
``report.md`` there, atomically. Its numbers feed claim C4 (:meth:`SweepResult.offset_sweep`,
:func:`read_offset_sweep`) and C3 (the claims table evaluated at every misalignment).

**The factors** (:class:`SweepKind`; everything else stays at the preset's defaults):

- ``offset``: the magnetic clock offset ``t0`` of every recording, in seconds (default values
  0, 50, 100, 150, 200 ms): ``ClockParams.offset_min_abs_s = offset_max_abs_s = |v|`` with the sign
  fixed by the sign of ``v`` (``OffsetSign.POSITIVE`` for ``v >= 0``: the magnetic system started
  first). Drift (+-50 ppm), jitter and drops stay as drawn by default, so ``truth.clock_offset_s``
  equals ``v`` exactly.
- ``calibration``: the misalignment level ``L`` of hand-eye and array (default 0, 2.5, 5, 7.5, 10):
  fixed magnitudes, fixed random directions. Every camera's ``T_BC`` is rotated by exactly ``L``
  deg about a random axis and displaced by exactly ``L`` mm in a random direction; the array pose
  ``T_WS`` likewise (``L`` deg, ``L`` mm). The axes and directions come from one stream of
  ``seed`` and are the same at every level, so the curves differ only in magnitude (common random
  numbers); at ``L = 0`` both are the identity, the uncalibrated methods' assumption. The
  capsule's magnet (``p_BM``, ``m_B``) keeps the misalignment drawn with the default
  :class:`~fusionlab.sim.simulate.MountParams`, identical at every level: the sweep varies the
  two calibrations the paper says its network does without, nothing else.
- ``noise``: a factor on the *random* errors of both sensors (default x0.5, x1, x2, x3, x4;
  :class:`NoiseTarget` picks Hall only or EVO only): the Hall readings' white noise
  ``HallArrayParams.noise_T``, and EVO's per-frame white noise (``trans_noise_frac``,
  ``trans_noise_floor_m``, ``rot_noise_rad``, ``rot_noise_frac``) and its wandering bias, i.e. its
  drift (``trans_bias_init``, ``trans_bias_walk_per_sqrt_m``, ``rot_bias_init_rad_per_m``,
  ``rot_bias_walk_rad_per_m_sqrt_m``). Systematic errors are kept: Hall gains, offsets,
  placement and tilt, the coil residual and background; EVO's scale error, tracking losses,
  relocalization jumps and outliers.

**The data per value** (:data:`SWEEP_PRESETS`; a :class:`~fusionlab.sim.presets.Preset` or the
name of one of :data:`fusionlab.sim.presets.PRESETS` works too): ``sweep-small`` is 2 stomachs x 2
cameras (25 and 30 Hz) x 1500 frames = 6000 frames, the three trajectory kinds among its four
recordings, split like the benchmark (first 2/3 of each recording train, its last tenth
validates; last 1/3 tests: 3600 / 400 / 2000 frames); the raw Hall readings are not stored (no
method reads them). The lab set-up (array instance, ``T_WS``, ``T_BC``, ``p_BM``, ``m_B``) is drawn
from ``seed`` exactly as :func:`fusionlab.sim.simulate_preset` draws it, so it is the benchmark's
lab for the same seed (offset and noise sweeps; the calibration sweep replaces ``T_BC`` and
``T_WS``). The recordings are drawn from a seed derived from ``seed`` (:func:`recording_seed`):
new motions in that lab, never the benchmark's own recordings, and the same motions at every value
of a sweep.

**The deep methods** (:class:`DeepTraining`; every registry name of group ``deep`` gets its own
plan, the same for each: ``endo-vmfusenet`` and, in the offset and noise sweeps' defaults,
``endo-vmfusenet-anchored``; a given :attr:`SweepOptions.deep_checkpoint` is the paper
configuration's). Classical methods are calibrated on each value's
training part by the harness (calibration is what they are designed to redo for every set-up).
Endo-VMFuseNet is

- ``BENCHMARK`` (default of the offset and noise sweeps): the benchmark's network, evaluated
  unchanged on every value's test part. That is the shipped checkpoint trained on the
  ``benchmark`` preset's training part for this seed (``deep.fuser.find_shipped_checkpoint``,
  the one ``fusionlab compare`` uses), or, without one, a network trained now on that training part
  (the benchmark dataset cached by :func:`evaluation.datasets.cached_preset`; time-capped). The
  sweep data are simulated in the benchmark's lab (checked: same seed, same set-up) with other
  motions, so the network meets the set-up it was trained in, in recordings it has never seen,
  with clock offsets (or noise) it was never told. That is the paper's claim under test: a
  network that needs no synchronization copes with the offset a recording happens to have. Its
  training recordings had offsets of 20-120 ms of either sign, so 0 and 150-200 ms lie outside
  what it saw.
- ``ONCE``: the same, but trained on this sweep's own nominal data (3600 training frames of
  ``sweep-small``: fast, and a much weaker network; for quick looks and other presets).
- ``PER_VALUE`` (the calibration sweep's only mode): trained anew on each value's training part
  (:attr:`evaluation.harness.DeepPolicy.RETRAIN`): every level is a new lab whose calibration the
  network must learn from its training data, as the classical methods calibrate on it. On
  ``sweep-small`` that is 3600 frames: early stopping ends it in about 20 s, and the network is
  data-starved (about 10 mm), so the calibration sweep measures the classical side of claim C3
  (what calibration is worth), not the network's best.

:attr:`SweepOptions.deep_checkpoint` evaluates a given checkpoint at every value instead (it must
have been trained in the same lab). Training runs with one torch thread (two workers share two
cores) and is capped by :attr:`SweepOptions.deep_budget_s` (``DeepConfig.time_budget_s``;
:data:`DEFAULT_DEEP_BUDGET_S`). When the ``deep`` package (or torch) is missing, or training
fails, the method is reported ``unavailable`` / ``failed`` at every value, with the reason, and
the others still run.

**Run time** of the default sweeps (5 values, the 7 default methods, 2 workers, on the shared
2-core development machine; the benchmark dataset already cached, the shipped benchmark checkpoint
present): offset 49-78 s, noise 56 s, calibration 156 s (a training per value). Without a shipped
checkpoint the offset and noise sweeps add the benchmark's training, at most
``deep_budget_s`` (300 s), and a first run adds the benchmark's simulation (about 20 s).
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial.transform import Rotation

from fusionlab.errors import ConfigError, FusionlabError
from fusionlab.fuser import Estimate, Fuser, StreamingFuser
from fusionlab.geometry import Pose
from fusionlab.options import parse_enum
from fusionlab.progress import ProgressFn, noop_progress
from fusionlab.sim.clock import OffsetSign
from fusionlab.sim.evo import CameraProfile
from fusionlab.sim.presets import PRESETS, Preset
from fusionlab.sim.simulate import (
    NOMINAL_P_BM_M,
    LabSetup,
    SimConfig,
    draw_lab,
    make_splits,
    simulate_recording,
)
from fusionlab.types import Dataset, Recording

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from .claims import ClaimResult, MethodScores, OffsetSweep
    from .harness import ComparisonResult, MethodEntry

__all__ = [
    "SweepKind",
    "NoiseTarget",
    "DeepTraining",
    "FactorSpec",
    "FACTORS",
    "SWEEP_PRESETS",
    "DEFAULT_METHODS",
    "EXTRA_DEEP_METHODS",
    "default_methods",
    "DEEP_METHOD",
    "DEFAULT_DEEP_BUDGET_S",
    "SweepOptions",
    "SweepPoint",
    "SweepResult",
    "PretrainedDeep",
    "run_sweep",
    "check_values",
    "resolve_preset",
    "recording_seed",
    "sweep_config",
    "misaligned_lab",
    "simulate_sweep_dataset",
    "plot_sweep",
    "write_sweep",
    "read_sweep",
    "read_offset_sweep",
    "SWEEP_FORMAT",
    "SWEEP_VERSION",
    "METRICS",
]

SWEEP_FORMAT = "fusionlab-sweep"
SWEEP_VERSION = 1
SPLIT = "paper"
#: The pooled RMSE a sweep reports per method and value (claims.MethodScores attribute names).
METRICS: dict[str, str] = {
    "translation_mm": "translation RMSE (mm)",
    "rotation_deg": "rotation RMSE (deg)",
    "direction_deg": "magnet-axis direction RMSE (deg)",
    "roll_deg": "roll about the magnet axis RMSE (deg)",
}
_PLOTTED = ("translation_mm", "rotation_deg", "direction_deg")
#: Tags of the random streams a sweep derives from its seed (arbitrary, fixed constants).
_RECORDINGS_TAG = 0x5EE9_0001
_MISALIGN_TAG = 0x5EE9_0002
_MAX_VALUES = 25


class SweepKind(Enum):
    """Which factor a sweep varies."""

    OFFSET = "offset"  #: magnetic clock offset t0 (s)
    CALIBRATION = "calibration"  #: hand-eye and array misalignment level (deg and mm)
    NOISE = "noise"  #: factor on the sensors' random errors


class NoiseTarget(Enum):
    """Which sensor's random errors the noise sweep scales."""

    BOTH = "both"
    HALL = "hall"
    EVO = "evo"


class DeepTraining(Enum):
    """How the deep method meets the swept data (see the module docstring)."""

    #: the benchmark's network (shipped checkpoint, else trained now on the benchmark's training
    #: part), evaluated at every value
    BENCHMARK = "benchmark"
    ONCE = "once"  #: trained once on this sweep's nominal data, evaluated at every value
    PER_VALUE = "per-value"  #: trained on each value's training part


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
}

#: Data per sweep value. ``sweep-small`` is the default (see the module docstring); ``sweep-tiny``
#: (1 stomach x 2 cameras x 300 frames) is for tests and smoke runs.
SWEEP_PRESETS: dict[str, Preset] = {
    "sweep-small": Preset(
        "sweep-small", stomachs=(0, 1), cameras=(0, 2), n_frames=1500,
        config=SimConfig(include_hall=False),
        description="2 stomachs x 2 cameras (25 and 30 Hz) x 1500 frames = 6000 frames; first "
                    "2/3 of each recording train (last tenth validates), last 1/3 tests"),
    "sweep-tiny": Preset(
        "sweep-tiny", stomachs=(0,), cameras=(0, 2), n_frames=300,
        config=SimConfig(include_hall=False),
        description="1 stomach x 2 cameras x 300 frames: seconds per value, for tests"),
}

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
    """Registry names of the deep group (each planned by the sweep, see :class:`_DeepPlan`)."""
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
}


@dataclass(frozen=True)
class SweepOptions:
    """Options of :func:`run_sweep` beyond kind, values, methods, data and seed."""

    noise_target: NoiseTarget = NoiseTarget.BOTH  #: noise sweep only
    #: None: BENCHMARK for offset and noise, PER_VALUE for calibration
    deep_training: DeepTraining | None = None
    deep_budget_s: float | None = None  #: training-time cap (s); None: DEFAULT_DEEP_BUDGET_S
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
        if self.deep_checkpoint is not None:
            object.__setattr__(self, "deep_checkpoint", Path(self.deep_checkpoint))

    def training_for(self, kind: SweepKind) -> DeepTraining:
        return self.deep_training or _DEFAULT_DEEP_TRAINING[kind]

    def budget_for(self, mode: DeepTraining) -> float:
        return float(self.deep_budget_s or DEFAULT_DEEP_BUDGET_S[mode])


# ----------------------------------------------------------------------------------------------
# the swept data
# ----------------------------------------------------------------------------------------------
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


def resolve_preset(preset: str | Preset) -> Preset:
    """A :class:`Preset` by name (:data:`SWEEP_PRESETS`, then the simulator's ``PRESETS``)."""
    if isinstance(preset, Preset):
        return preset
    if isinstance(preset, str):
        if preset in SWEEP_PRESETS:
            return SWEEP_PRESETS[preset]
        if preset in PRESETS:
            return PRESETS[preset]
    known = ", ".join([*SWEEP_PRESETS, *PRESETS])
    raise ConfigError(f"unknown sweep data preset {preset!r}; known: {known}")


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def recording_seed(seed: int) -> int:
    """The seed of a sweep's recordings: derived from ``seed`` (so not the preset's recordings of
    that seed, which use ``seed`` itself), the same for every value of a sweep."""
    ss = np.random.SeedSequence([_check_seed(seed), _RECORDINGS_TAG])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def _scaled_camera(cam: CameraProfile, f: float) -> CameraProfile:
    return replace(
        cam,
        trans_noise_frac=f * cam.trans_noise_frac,
        trans_noise_floor_m=f * cam.trans_noise_floor_m,
        rot_noise_rad=f * cam.rot_noise_rad,
        rot_noise_frac=f * cam.rot_noise_frac,
        trans_bias_init=f * cam.trans_bias_init,
        trans_bias_walk_per_sqrt_m=f * cam.trans_bias_walk_per_sqrt_m,
        rot_bias_init_rad_per_m=f * cam.rot_bias_init_rad_per_m,
        rot_bias_walk_rad_per_m_sqrt_m=f * cam.rot_bias_walk_rad_per_m_sqrt_m,
    )


def sweep_config(kind: SweepKind | str, value: float, base: SimConfig | None = None, *,
                 noise_target: NoiseTarget | str = NoiseTarget.BOTH) -> SimConfig:
    """``base`` (default: SimConfig()) with the factor set to ``value`` (calibration: unchanged,
    its factor acts on the lab set-up, :func:`misaligned_lab`)."""
    kind = parse_enum(SweepKind, kind, "sweep kind")
    noise_target = parse_enum(NoiseTarget, noise_target, "noise target")
    (value,) = check_values(kind, [value])
    base = base or SimConfig()
    if kind is SweepKind.OFFSET:
        sign = OffsetSign.NEGATIVE if value < 0 else OffsetSign.POSITIVE
        clock = replace(base.clock, offset_min_abs_s=abs(value), offset_max_abs_s=abs(value),
                        offset_sign=sign)
        return replace(base, clock=clock)
    if kind is SweepKind.NOISE:
        cfg = base
        if noise_target in (NoiseTarget.BOTH, NoiseTarget.HALL):
            array = replace(cfg.magnetic.array, noise_T=value * cfg.magnetic.array.noise_T)
            cfg = replace(cfg, magnetic=replace(cfg.magnetic, array=array))
        if noise_target in (NoiseTarget.BOTH, NoiseTarget.EVO):
            cfg = replace(cfg, cameras=tuple(_scaled_camera(c, value) for c in cfg.cameras))
        return cfg
    return base


def _unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def misaligned_lab(lab: LabSetup, level: float, seed: int) -> LabSetup:
    """``lab`` with ``T_BC`` (every camera) and ``T_WS`` off by exactly ``level`` deg and mm.

    Rotation axes and displacement directions are drawn from their own stream of ``seed``, the
    same at every level; ``level = 0`` gives identities. Array instance, magnet and moment stay.
    """
    (level,) = check_values(SweepKind.CALIBRATION, [level])
    rng = np.random.default_rng(np.random.SeedSequence([_check_seed(seed), _MISALIGN_TAG]))
    n = len(lab.T_BC) + 1
    axes, dirs = _unit_vectors(rng, n), _unit_vectors(rng, n)
    angle, dist = math.radians(level), 1e-3 * level

    def pose(i: int) -> Pose:
        return Pose(dist * dirs[i], Rotation.from_rotvec(angle * axes[i]))

    return replace(lab, T_WS=pose(0), T_BC=tuple(pose(i + 1) for i in range(n - 1)))


def simulate_sweep_dataset(kind: SweepKind | str, value: float | None, *,
                           preset: str | Preset = "sweep-small", seed: int = 0,
                           noise_target: NoiseTarget | str = NoiseTarget.BOTH,
                           progress: ProgressFn = noop_progress) -> Dataset:
    """The dataset of one sweep value (``value=None``: the preset's nominal parameters).

    Lab from ``seed`` (as :func:`fusionlab.sim.simulate_preset` draws it), recordings from
    :func:`recording_seed`; splits like the preset's (``paper`` split only).
    """
    kind = parse_enum(SweepKind, kind, "sweep kind")
    p = resolve_preset(preset)
    seed = _check_seed(seed)
    config = p.config if value is None else sweep_config(kind, value, p.config,
                                                        noise_target=noise_target)
    lab = draw_lab(config, seed)
    if kind is SweepKind.CALIBRATION and value is not None:
        lab = misaligned_lab(lab, value, seed)
    rec_seed = recording_seed(seed)
    recordings: list[Recording] = []
    total = len(p.stomachs) * len(p.cameras)
    progress(0, total, "recordings")
    for s in p.stomachs:
        for c in p.cameras:
            recordings.append(simulate_recording(config, lab, seed=rec_seed, stomach=s, camera=c,
                                                 n_frames=p.n_frames))
            progress(len(recordings), total, recordings[-1].name)
    splits = make_splits(recordings, test_fraction=p.test_fraction,
                         validation_fraction=p.validation_fraction, unseen_test_stomachs=())
    tag = "nominal" if value is None else f"{FACTORS[kind].display(value):g}"
    attrs = {"seed": seed, "recording_seed": rec_seed, "generator": "fusionlab.sim",
             "preset": p.name, "sweep": kind.value, "sweep_value": value,
             "description": f"{kind.value} sweep at {tag} ({FACTORS[kind].display_unit}) on "
                            f"{p.name}: {p.description}"}
    if kind is SweepKind.NOISE:
        attrs["noise_target"] = parse_enum(NoiseTarget, noise_target, "noise target").value
    return Dataset(f"{p.name}-{kind.value}-{tag}", {r.name: r for r in recordings}, splits, attrs)


def _angle_deg(r: Rotation) -> float:
    return float(np.degrees(np.linalg.norm(r.as_rotvec())))


def _truth_summary(ds: Dataset) -> dict[str, Any]:
    """What the simulator really did, per recording (the factor's effect made visible)."""
    out = {}
    for name, r in ds.recordings.items():
        t = r.truth
        if t is None:
            continue
        tilt = float(np.degrees(np.arccos(np.clip(t.m_B[2] / np.linalg.norm(t.m_B), -1, 1))))
        out[name] = {
            "clock_offset_s": t.clock_offset_s, "clock_drift": t.clock_drift,
            "T_BC_deg": _angle_deg(t.T_BC.rotation),
            "T_BC_mm": 1e3 * float(np.linalg.norm(t.T_BC.translation)),
            "T_WS_deg": _angle_deg(t.T_WS.rotation),
            "T_WS_mm": 1e3 * float(np.linalg.norm(t.T_WS.translation)),
            "p_BM_error_mm": 1e3 * float(np.linalg.norm(t.p_BM_m - NOMINAL_P_BM_M)),
            "m_B_tilt_deg": tilt,
            "evo_valid_fraction": float(r.evo.n_valid / max(len(r.evo), 1)),
            "mag_valid_fraction": float(r.mag.n_valid / max(len(r.mag), 1)),
        }
    return out


# ----------------------------------------------------------------------------------------------
# the deep method
# ----------------------------------------------------------------------------------------------
class PretrainedDeep(Fuser):
    """Endo-VMFuseNet loaded from a checkpoint file: ``fit`` loads it, never trains.

    How a sweep evaluates one trained network at every value. Importable by worker processes.
    """

    name = DEEP_METHOD
    causal = True

    def __init__(self, checkpoint: str | os.PathLike[str], name: str = DEEP_METHOD) -> None:
        super().__init__({"checkpoint": str(checkpoint)})
        self.checkpoint_path = Path(checkpoint)
        self.name = name
        self._model: Fuser | None = None

    def _fit(self, train: list[Recording]) -> None:
        from deep.fuser import EndoVMFuseNet

        self._model = EndoVMFuseNet.from_checkpoint(self.checkpoint_path)

    def _estimate(self, recording: Recording, initial_pose: Pose | None) -> Estimate:
        import torch

        assert self._model is not None
        before = torch.get_num_threads()
        torch.set_num_threads(1)  # as in the harness's workers, also when run in-process
        try:
            return self._model.estimate(recording, initial_pose=initial_pose)
        finally:
            torch.set_num_threads(before)

    def stream(self, *, initial_pose: Pose | None = None) -> StreamingFuser:
        assert self._model is not None
        return self._model.stream(initial_pose=initial_pose)


@dataclass
class _DeepPlan:
    """How the deep method runs in this sweep."""

    mode: DeepTraining
    budget_s: float
    checkpoint: Path | None = None  #: BENCHMARK / ONCE: the model every value evaluates
    status: str | None = None  #: BENCHMARK / ONCE: 'unavailable' / 'failed' without a model
    error: str | None = None
    note: str = ""
    info: dict[str, Any] = field(default_factory=dict)


def _deep_run_config(plan: _DeepPlan) -> dict[str, Any]:
    """The registry's deep config with run-only changes (what a trained model computes is the
    same): the time cap, and one torch thread. Two workers share two cores; and on a loaded
    2-core machine a two-thread LSTM step was measured 80x slower than a one-thread one."""
    return {"time_budget_s": plan.budget_s, "num_threads": 1}


def _one_line(e: BaseException) -> str:
    lines = str(e).strip().splitlines()
    return f"{type(e).__name__}: {lines[0]}" if lines else type(e).__name__


def _checkpoint_facts(path: Path) -> dict[str, Any]:
    """What a checkpoint says about its training (epochs, whether it is still being trained)."""
    from deep.checkpoint import read_checkpoint

    try:
        p = read_checkpoint(path)
    except FusionlabError as e:
        return {"checkpoint": str(path), "checkpoint_error": _one_line(e)}
    info = dict(p.get("info") or {})
    return {"checkpoint": str(path), "checkpoint_epochs": len(p.get("history") or []),
            "checkpoint_in_progress": bool(info.get("in_progress") or p.get("resume")),
            "checkpoint_command": info.get("command")}


def _lab_key(config: SimConfig, seed: int) -> tuple[bytes, ...]:
    """The bytes of a lab set-up: equal keys, same lab."""
    lab = draw_lab(config, seed)
    arrays = [np.r_[p.translation, p.rotation.as_quat()] for p in (lab.T_WS, *lab.T_BC)]
    arrays += [lab.p_BM_m, lab.m_B, np.array([lab.moment_Am2]), lab.array.true_positions_S,
               lab.array.true_axes_S, lab.array.gains, lab.array.offsets_T,
               lab.array.coil_gain_true_T_per_A]
    return tuple(np.ascontiguousarray(x, dtype=np.float64).tobytes() for x in arrays)


def _check_benchmark_lab(preset: Preset, seed: int) -> Preset:
    """The benchmark preset, after checking that it draws the sweep data's lab for ``seed``."""
    bench = PRESETS["benchmark"]
    if _lab_key(bench.config, seed) != _lab_key(preset.config, seed):
        raise ConfigError(f"the sweep data '{preset.name}' are not simulated in the benchmark's "
                          "lab set-up (other mount, array or cameras): the benchmark's network "
                          "cannot be evaluated on them; use deep training 'once' or 'per-value'")
    return bench


def _prepare_model(plan: _DeepPlan, preset: Preset, kind: SweepKind, seed: int,
                   noise_target: NoiseTarget, directory: Path, progress: ProgressFn,
                   name: str = DEEP_METHOD) -> None:
    """BENCHMARK / ONCE: find or train the one model every value evaluates (fills ``plan``).

    Never raises for the deep method's own faults: a missing package makes it 'unavailable', an
    exception in training 'failed'.
    """
    from fusionlab.registry import make_method

    t0 = time.perf_counter()
    try:
        fuser = make_method(name, _deep_run_config(plan))
    except ModuleNotFoundError as e:
        plan.status, plan.error = "unavailable", f"not implemented here: {_one_line(e)}"
        return
    except Exception as e:
        plan.status, plan.error = "failed", f"cannot build: {_one_line(e)}"
        return
    try:
        if plan.mode is DeepTraining.BENCHMARK:
            from deep.fuser import find_shipped_checkpoint

            from .datasets import cached_preset

            progress(0, 1, "deep: the benchmark's training data")
            data = cached_preset("benchmark", seed).dataset
            train, val = data.parts(SPLIT, "train"), data.parts(SPLIT, "validation")
            shipped = find_shipped_checkpoint(train, config=getattr(fuser, "deep_config", None))
            plan.info = {"train_dataset": data.name, "train_fingerprint": data.fingerprint()}
            if shipped is not None:
                plan.checkpoint = Path(shipped)
                plan.note = (f"the benchmark's network (shipped checkpoint {Path(shipped).name}, "
                             "trained on the benchmark's training part, same lab), evaluated "
                             "unchanged at every value")
                plan.info.update(source="shipped checkpoint", **_checkpoint_facts(Path(shipped)))
                return
            plan.info["source"] = "trained now"
        else:
            progress(0, 1, "deep: nominal training data")
            data = simulate_sweep_dataset(kind, None, preset=preset, seed=seed,
                                          noise_target=noise_target)
            train, val = data.parts(SPLIT, "train"), data.parts(SPLIT, "validation")
            plan.info = {"train_dataset": data.name, "train_fingerprint": data.fingerprint(),
                         "source": "trained now"}
        progress(0, 1, f"deep: training (<= {plan.budget_s:g} s)")
        fuser.fit_split(train, val, dataset_fingerprint=data.fingerprint())
        path = directory / f"{name}.pt"
        fuser.save(path)
    except Exception as e:
        plan.status, plan.error = "failed", f"training: {_one_line(e)}"
        return
    plan.checkpoint = path
    info = dict(getattr(getattr(fuser, "checkpoint", None), "info", None) or {})
    plan.info.update({"train_wall_s": time.perf_counter() - t0,
                      **{k: info[k] for k in ("epochs_run", "best_epoch", "seconds_per_epoch",
                                              "stopped_by_time_budget", "stopped_early",
                                              "train_frames", "val_trans_rmse_mm",
                                              "val_rot_rmse_deg") if k in info}})


def _plan_deep(kind: SweepKind, options: SweepOptions, preset: Preset, seed: int) -> _DeepPlan:
    mode = options.training_for(kind)
    if kind is SweepKind.CALIBRATION and (mode is not DeepTraining.PER_VALUE
                                          or options.deep_checkpoint is not None):
        raise ConfigError("the calibration sweep changes the lab set-up at every value: the deep "
                          "method must be trained per value (a model trained once, or a "
                          "checkpoint, knows another set-up)")
    if options.deep_checkpoint is not None:
        if mode is DeepTraining.PER_VALUE:
            raise ConfigError("deep_checkpoint is evaluated at every value: not with deep "
                              "training 'per-value'")
        if not options.deep_checkpoint.is_file():
            raise ConfigError("no such deep checkpoint file", file=str(options.deep_checkpoint))
    elif mode is DeepTraining.BENCHMARK:
        _check_benchmark_lab(preset, seed)
    budget = options.budget_for(mode)
    if options.deep_checkpoint is not None:
        note = f"the checkpoint {options.deep_checkpoint}, evaluated unchanged at every value"
    elif mode is DeepTraining.BENCHMARK:
        note = (f"the benchmark's network, trained now on the benchmark's training part (same "
                f"lab, other recordings; <= {budget:g} s), evaluated unchanged at every value")
    elif mode is DeepTraining.ONCE:
        note = (f"trained once on the nominal sweep data's training part (<= {budget:g} s), "
                "evaluated unchanged at every value")
    else:
        note = f"trained on each value's training part (<= {budget:g} s each)"
    return _DeepPlan(mode, budget, checkpoint=options.deep_checkpoint, note=note)


# ----------------------------------------------------------------------------------------------
# results
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SweepPoint:
    """One value of a sweep: its data, what the simulator did, every method's scores, claims."""

    value: float
    dataset: Mapping[str, Any]  #: name, fingerprint, frames, split sizes, attrs
    truth: Mapping[str, Any]  #: per recording: clock offset, T_BC / T_WS misalignment, ...
    scores: Mapping[str, MethodScores]  #: per method, in the sweep's order
    #: the harness's per-method JSON (results.json form, without errors against length and the
    #: full estimated calibration)
    methods: tuple[Mapping[str, Any], ...]
    claims: tuple[ClaimResult, ...]  #: the claims table at this value (C4: its fallback)
    wall_time_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"value": self.value, "dataset": dict(self.dataset), "truth": dict(self.truth),
                "wall_time_s": self.wall_time_s, "methods": [dict(m) for m in self.methods],
                "claims": [c.to_dict() for c in self.claims]}


@dataclass(frozen=True, eq=False)
class SweepResult:
    """Everything a sweep produced; ``files`` lists what :func:`write_sweep` wrote."""

    kind: SweepKind
    values: tuple[float, ...]
    methods: tuple[str, ...]
    points: tuple[SweepPoint, ...]
    protocol: Mapping[str, Any]
    wall_time_s: float
    notes: tuple[str, ...] = ()
    files: Mapping[str, str] = field(default_factory=dict)

    @property
    def factor(self) -> FactorSpec:
        return FACTORS[self.kind]

    def series(self, metric: str, *, usable_only: bool = False
               ) -> dict[str, list[float | None]]:
        """Pooled RMSE of ``metric`` (a key of :data:`METRICS`) per method, one per value.

        None where a method has no number (failed, unavailable, 5-DoF rotation); with
        ``usable_only`` also where it covered < 90 % of the test frames (the claims' rule).
        """
        if metric not in METRICS:
            raise ConfigError(f"unknown metric '{metric}'; known: {', '.join(METRICS)}")
        out: dict[str, list[float | None]] = {}
        for m in self.methods:
            row: list[float | None] = []
            for p in self.points:
                s = p.scores.get(m)
                v = None if s is None else getattr(s, metric)
                if s is not None and (s.status not in ("ok", "partial")
                                      or (usable_only and not s.usable)):
                    v = None
                row.append(None if v is None or not math.isfinite(v) else float(v))
            out[m] = row
        return out

    def statuses(self) -> dict[str, list[str]]:
        return {m: [p.scores[m].status if m in p.scores else "missing" for p in self.points]
                for m in self.methods}

    def errors(self) -> dict[str, list[str | None]]:
        return {m: [p.scores[m].error if m in p.scores else None for p in self.points]
                for m in self.methods}

    def groups(self) -> dict[str, dict[str, Any]]:
        """Per method: group and calibrated mode (as the claims pick methods)."""
        out: dict[str, dict[str, Any]] = {}
        for m in self.methods:
            s = next((p.scores[m] for p in self.points if m in p.scores), None)
            out[m] = {"group": s.group if s else "custom",
                      "calibrated": s.calibrated if s else None}
        return out

    def claims_by_value(self) -> dict[str, list[str]]:
        """Verdict of every claim at every value (C4 at a single value is its fallback)."""
        ids = [c.id for c in self.points[0].claims] if self.points else []
        return {cid: [next(c.verdict.value for c in p.claims if c.id == cid) for p in self.points]
                for cid in ids}

    def offset_sweep(self) -> OffsetSweep:
        """The claims' :class:`~evaluation.claims.OffsetSweep` (C4); offset sweeps only.

        Numbers of methods below the claims' coverage rule are left out (None).
        """
        from .claims import OffsetSweep

        if self.kind is not SweepKind.OFFSET:
            raise ConfigError(f"a {self.kind.value} sweep is not a clock-offset sweep")
        return OffsetSweep(tuple(self.values), self.series("translation_mm", usable_only=True),
                           self.series("rotation_deg", usable_only=True))

    def c4(self) -> ClaimResult | None:
        """Claim C4 judged by this offset sweep (deep and its rivals at the smallest offset)."""
        from .claims import evaluate_claims

        if self.kind is not SweepKind.OFFSET or not self.points:
            return None
        i0 = min(range(len(self.values)), key=lambda i: abs(self.values[i]))
        scores = self.points[i0].scores
        claims = evaluate_claims(scores, self.offset_sweep())
        c4 = next(c for c in claims if c.id == "C4")
        # context: a network that is poor everywhere is also insensitive to the offset
        parts = []
        for label, members in (
                ("deep", [m for m in scores.values() if m.group == "deep"][:1]),
                ("best calibrated classical", [m for m in scores.values()
                                               if m.group == "classical" and m.calibrated]),
                ("evo-only", [scores["evo-only"]] if "evo-only" in scores else []),
                ("magnetic-only", [scores["magnetic-only"]] if "magnetic-only" in scores else [])):
            vals = [(m.translation_mm, m.name) for m in members
                    if m.usable and m.translation_mm is not None]
            if vals:
                v, name = min(vals)
                parts.append(f"{label} {v:.3g} mm" + (f" [{name}]" if name != label else ""))
        if parts:
            ms = FACTORS[SweepKind.OFFSET].display(self.values[i0])
            c4 = replace(c4, notes=(*c4.notes, f"level at {ms:g} ms, T: " + ", ".join(parts)))
        return c4

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (no NaN: None); ``offset_sweep`` is :meth:`OffsetSweep.from_dict`'s input."""
        from .scoring import json_clean

        f = self.factor
        d: dict[str, Any] = {
            "format": SWEEP_FORMAT, "version": SWEEP_VERSION, "kind": self.kind.value,
            "factor": {"label": f.label, "unit": f.unit, "display_unit": f.display_unit,
                       "display_scale": f.display_scale, "description": f.description},
            "values": list(self.values),
            "values_display": [f.display(v) for v in self.values],
            "methods": list(self.methods),
            "groups": self.groups(),
            "series": {k: self.series(k) for k in METRICS},
            "coverage": {m: [p.scores[m].coverage if m in p.scores else None
                             for p in self.points] for m in self.methods},
            "status": self.statuses(),
            "errors": self.errors(),
            "claims_by_value": self.claims_by_value(),
            "protocol": dict(self.protocol),
            "run": {"wall_time_s": self.wall_time_s, "notes": list(self.notes)},
            "points": [p.to_dict() for p in self.points],
        }
        if self.kind is SweepKind.OFFSET:
            o = self.offset_sweep()
            d["offset_sweep"] = {"offsets_s": list(o.offsets_s),
                                 "translation_mm": dict(o.translation_mm),
                                 "rotation_deg": dict(o.rotation_deg)}
            c4 = self.c4()
            d["c4"] = None if c4 is None else c4.to_dict()
        return json_clean(d)


# ----------------------------------------------------------------------------------------------
# the sweep
# ----------------------------------------------------------------------------------------------
def _entries(methods: Sequence[Any] | None, kind: SweepKind = SweepKind.OFFSET,
             ) -> tuple[list[MethodEntry | None], list[str]]:
    """Harness entries per method (None for a registry deep method: planned, :class:`_DeepPlan`)."""
    from .harness import RESERVED_NAMES, MethodEntry

    given = list(default_methods(kind) if methods is None else methods)
    deep = _deep_names()
    if not given:
        raise ConfigError("no methods to sweep")
    entries: list[MethodEntry | None] = []
    names: list[str] = []
    for m in given:
        if isinstance(m, str) and m in deep:
            entries.append(None)
            names.append(m)
            continue
        e = MethodEntry.coerce(m)  # ConfigError for an unknown registry name
        if not e.name or "/" in e.name or e.name in RESERVED_NAMES:
            raise ConfigError(f"'{e.name}' cannot be a method name")
        entries.append(e)
        names.append(e.name)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"method(s) listed twice: {', '.join(dup)}")
    return entries, names


def _deep_entry(plan: _DeepPlan, name: str = DEEP_METHOD) -> MethodEntry | None:
    from fusionlab.registry import make_method

    from .harness import MethodEntry

    if plan.mode is DeepTraining.PER_VALUE:
        return MethodEntry(name, functools.partial(make_method, name, _deep_run_config(plan)),
                           group="deep")
    if plan.checkpoint is None:
        return None
    # group 'custom' keeps the harness from applying its deep policy (fit() loads, never trains);
    # the sweep records it as group 'deep' (_point), which is how the claims find the network
    return MethodEntry(name, functools.partial(PretrainedDeep, str(plan.checkpoint), name),
                       group="custom")


def _slim(method: dict[str, Any]) -> dict[str, Any]:
    """A method's results.json entry without what a sweep does not need (errors against length,
    the full estimated calibration; its errors against the truth stay: ``calibration_check``)."""
    out = {k: v for k, v in method.items() if k != "calibration"}
    if isinstance(out.get("pooled"), dict):
        out["pooled"] = {k: v for k, v in out["pooled"].items() if k != "errors_vs_length"}
    out["recordings"] = [{k: v for k, v in r.items() if k != "errors_vs_length"}
                         for r in out.get("recordings") or []]
    return out


def _point(value: float, ds: Dataset, result: ComparisonResult | None, names: Sequence[str],
           plans: Mapping[str, _DeepPlan], wall_s: float) -> SweepPoint:
    from .claims import evaluate_claims, scores_from_methods

    by_name: dict[str, dict[str, Any]] = {}
    if result is not None:
        d = result.to_dict()
        by_name = {m["name"]: _slim(m) for m in d["methods"]}
    for name, plan in plans.items():
        m = by_name.get(name)
        if m is None:  # no model to evaluate (missing package or failed training)
            m = {"name": name, "group": "deep", "calibrated": None,
                 "status": plan.status or "failed", "error": plan.error, "pooled": None,
                 "recordings": [], "calibration": None, "calibration_check": None, "notes": []}
        m = {**m, "group": "deep", "notes": [*m.get("notes", []), f"sweep: {plan.note}"]}
        by_name[name] = m
    methods = tuple(by_name[n] for n in names)
    scores = scores_from_methods(list(methods))
    claims = tuple(evaluate_claims(scores))
    s = ds.summary()
    dataset = {"name": ds.name, "fingerprint": s["fingerprint"], "frames": s["frames"],
               "n_recordings": len(s["recordings"]), "splits": s["splits"],
               "attrs": dict(ds.attrs)}
    return SweepPoint(value, dataset, _truth_summary(ds), {n: scores[n] for n in names},
                      methods, claims, wall_s)


def _plan_facts(plans: Mapping[str, _DeepPlan]) -> dict[str, dict[str, Any]]:
    return {n: {"training": p.mode.value, "budget_s": p.budget_s, "note": p.note, **p.info}
            for n, p in plans.items()}


def _scaled(progress: ProgressFn, base: int, units: int, total: int, prefix: str) -> ProgressFn:
    def f(done: int, n: int, what: str) -> None:
        frac = done / n if n else 0.0
        progress(base + min(units, int(round(units * frac))), total, f"{prefix}: {what}")

    return f


def run_sweep(
    kind: SweepKind | str,
    values: Sequence[float] | None = None,
    methods: Sequence[Any] | None = None,
    preset: str | Preset = "sweep-small",
    seed: int = 0,
    out_dir: str | os.PathLike[str] | None = None,
    *,
    workers: int | None = None,
    progress: ProgressFn = noop_progress,
    options: SweepOptions | None = None,
) -> SweepResult:
    """Run a sweep (see the module docstring) and, with ``out_dir``, write its folder.

    ``values`` in library units (offset: s; calibration: level in deg and mm; noise: factor;
    default :attr:`FactorSpec.defaults`). ``methods``: registry names, Fusers or harness
    ``MethodEntry`` objects (default :data:`DEFAULT_METHODS`). Bad arguments raise
    :class:`~fusionlab.errors.ConfigError` before anything runs; a method that is missing or
    fails is reported at that value and the others run.
    """
    from .harness import CompareOptions, DeepPolicy, compare

    t_start = time.perf_counter()
    kind = parse_enum(SweepKind, kind, "sweep kind")
    vals = check_values(kind, values)
    spec = resolve_preset(preset)
    seed = _check_seed(seed)
    options = options or SweepOptions()
    if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
        raise ConfigError(f"workers must be >= 1, got {workers}")
    entries, names = _entries(methods, kind)
    base_plan = _plan_deep(kind, options, spec, seed)  # checks the options even if deep is not run
    # one plan per deep method; a given checkpoint is the paper configuration's
    plans = {n: replace(base_plan, info={},
                        checkpoint=base_plan.checkpoint if n == DEEP_METHOD else None)
             for n, e in zip(names, entries, strict=True) if e is None}
    one_model = base_plan.mode is not DeepTraining.PER_VALUE
    train_units = len(plans) if one_model else 0
    per_value = 1 + len(names)
    total = train_units + len(vals) * per_value
    notes: list[str] = []
    progress(0, total, f"{kind.value} sweep")

    with contextlib.ExitStack() as stack:
        tmp = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="fusionlab-sweep-")))
        deep_entries = []
        for k, (name, plan) in enumerate(plans.items()):
            if one_model and plan.checkpoint is None:
                _prepare_model(plan, spec, kind, seed, options.noise_target, tmp,
                               _scaled(progress, k, 1, total, name), name)
            elif one_model:  # a checkpoint given by the caller
                with contextlib.suppress(ImportError):
                    plan.info.update(_checkpoint_facts(plan.checkpoint))
            if plan.info.get("checkpoint_in_progress"):
                notes.append(f"{name}: the checkpoint {plan.info.get('checkpoint')} is still "
                             f"being trained ({plan.info.get('checkpoint_epochs')} epochs so far)")
            if plan.error:
                notes.append(f"{name} {plan.status}: {plan.error}")
            entry = _deep_entry(plan, name)
            if entry is not None:
                deep_entries.append(entry)
        points = []
        for i, v in enumerate(vals):
            t0 = time.perf_counter()
            base = train_units + i * per_value
            label = f"{FACTORS[kind].display(v):g} {FACTORS[kind].display_unit}"
            progress(base, total, f"{label}: simulate")
            ds = simulate_sweep_dataset(kind, v, preset=spec, seed=seed,
                                        noise_target=options.noise_target)
            # the deep methods first: the longest tasks start first in the pool
            run = deep_entries + [e for e in entries if e is not None]
            result = None
            if run:
                result = compare(ds, run, SPLIT, workers=workers,
                                 progress=_scaled(progress, base + 1, len(names), total, label),
                                 options=CompareOptions(deep=DeepPolicy.RETRAIN))
                notes += [f"{label}: {n}" for n in result.notes]
            points.append(_point(v, ds, result, names, plans, time.perf_counter() - t0))
            progress(base + per_value, total, f"{label}: done")

    f = FACTORS[kind]
    deep_facts = _plan_facts(plans)
    protocol: dict[str, Any] = {
        "kind": kind.value, "factor": f.description, "split": SPLIT,
        "preset": {"name": spec.name, "stomachs": list(spec.stomachs),
                   "cameras": list(spec.cameras), "n_frames": spec.n_frames,
                   "test_fraction": spec.test_fraction,
                   "validation_fraction": spec.validation_fraction,
                   "description": spec.description},
        "seed": seed, "recording_seed": recording_seed(seed),
        "classical": "calibrated on each value's training part (the harness's protocol)",
        # the paper configuration's (or the first deep method's), and every deep method's
        "deep": deep_facts.get(DEEP_METHOD, next(iter(deep_facts.values()), None)),
        "deep_methods": deep_facts,
    }
    if kind is SweepKind.NOISE:
        protocol["noise_target"] = options.noise_target.value
    result = SweepResult(kind, vals, tuple(names), tuple(points), protocol,
                         time.perf_counter() - t_start, tuple(notes))
    if out_dir is not None:
        progress(total, total, "writing")
        result = write_sweep(result, out_dir)
    return result


# ----------------------------------------------------------------------------------------------
# outputs
# ----------------------------------------------------------------------------------------------
_DPI = 110


def _log_if_wide(ax: Any, values: Sequence[float]) -> None:
    """Log y axis when the positive values span more than a factor 30."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    v = np.array([x for x in values if x is not None and np.isfinite(x) and x > 0])
    if v.size == 0 or float(v.max()) / float(v.min()) <= 30:
        return
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def plot_sweep(result: SweepResult, path: str | os.PathLike[str]) -> Path:
    """RMSE against the factor (translation, rotation, direction), one colour per method.

    Colours and line styles are the comparison figures' (:func:`evaluation.plots.method_styles`).
    """
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    from .plots import method_styles

    f = result.factor
    x = np.array([f.display(v) for v in result.values])
    styles = method_styles(list(result.methods))
    fig: Figure = Figure(figsize=(14.0, 4.8), dpi=_DPI, layout="constrained")
    shown: set[str] = set()
    for j, metric in enumerate(_PLOTTED):
        ax = fig.add_subplot(1, len(_PLOTTED), j + 1)
        everything: list[float] = []
        for m, row in result.series(metric).items():
            y = np.array([np.nan if v is None else v for v in row], dtype=float)
            if not np.isfinite(y).any():
                continue
            shown.add(m)
            st = styles[m]
            ax.plot(x, y, marker="o", ms=4, **st.line())
            everything += [v for v in row if v is not None]
        _log_if_wide(ax, everything)
        ax.set_xlabel(f.axis_label())
        ax.set_title(METRICS[metric], fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.set_xticks(x)
    handles = [Line2D([], [], **{**styles[m].line(), "lw": 1.8, "alpha": 1.0}, marker="o", ms=4,
                      label=m) for m in result.methods if m in shown]
    missing = [f"{m} ({'/'.join(sorted(set(s)))})" for m, s in result.statuses().items()
               if m not in shown]
    if missing:
        handles.append(Line2D([], [], ls="none", label="not shown: " + ", ".join(missing)))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(max(len(handles), 1), 5),
               fontsize=9, frameon=False)
    p = result.protocol.get("preset", {})
    fig.suptitle(f"{result.kind.value} sweep: {f.label} ({p.get('name', '')}, seed "
                 f"{result.protocol.get('seed')}; magnetic-only has no rotation)", fontsize=11)
    out = Path(path)
    fig.savefig(out, format="png", dpi=_DPI)
    return out


def _fmt(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def render_markdown(result: SweepResult, figure: str | None) -> str:
    f = result.factor
    head = [f"{f.display(v):g}" for v in result.values]
    lines = [f"# {result.kind.value} sweep: {f.label}", "",
             f"Varied: {f.description}. Values in {f.display_unit}.", "",
             f"Data per value: `{result.protocol['preset']['name']}` "
             f"({result.protocol['preset']['description']}), seed {result.protocol['seed']}; "
             f"split `{SPLIT}`. Classical methods: {result.protocol['classical']}."]
    deep_methods = result.protocol.get("deep_methods") or (
        {DEEP_METHOD: result.protocol["deep"]} if result.protocol.get("deep") else {})
    for name, facts in deep_methods.items():
        lines += ["", f"Deep method `{name}`: {facts['note']}."]
    if "noise_target" in result.protocol:
        lines += ["", f"Noise scaled on: {result.protocol['noise_target']}."]
    for metric in METRICS:
        series = result.series(metric)
        if not any(v is not None for row in series.values() for v in row):
            continue
        lines += ["", f"## {METRICS[metric]}", "",
                  "| method | " + " | ".join(head) + " |",
                  "|---|" + "---:|" * len(head)]
        for m, row in series.items():
            lines.append(f"| {m} | " + " | ".join(_fmt(v) for v in row) + " |")
    problems = [(m, i, s) for m, row in result.statuses().items()
                for i, s in enumerate(row) if s not in ("ok",)]
    if problems:
        lines += ["", "## Methods not ok", ""]
        errs = result.errors()
        for m, i, s in problems:
            lines.append(f"- {m} at {head[i]} {f.display_unit}: {s}"
                         + (f" ({errs[m][i]})" if errs[m][i] else ""))
    lines += ["", "## Claims at each value", "", "| claim | " + " | ".join(head) + " |",
              "|---|" + "---|" * len(head)]
    for cid, verdicts in result.claims_by_value().items():
        lines.append(f"| {cid} | " + " | ".join(verdicts) + " |")
    if result.kind is SweepKind.OFFSET:
        c4 = result.c4()
        if c4 is not None:
            lines += ["", f"**C4 by this sweep: {c4.verdict.value}.**", ""]
            lines += [f"- {c.what}: {c.numbers}" for c in c4.checks]
            lines += [f"- {n}" for n in c4.notes]
    if figure:
        lines += ["", f"![RMSE against the {f.label}]({figure})"]
    if result.notes:
        lines += ["", "## Notes", "", *[f"- {n}" for n in result.notes]]
    lines += ["", f"Run time {result.wall_time_s:.0f} s. All numbers: `results.json`.", ""]
    return "\n".join(lines)


def write_sweep(result: SweepResult, out_dir: str | os.PathLike[str], *,
                figure: bool = True, force: bool = False,
                protect: Sequence[str | os.PathLike[str]] = ()) -> SweepResult:
    """Write ``results.json``, ``rmse_vs_<kind>.png`` and ``report.md`` into ``out_dir``.

    The folder is built beside ``out_dir`` and moved into place (an interrupted run leaves the
    previous one). ``out_dir`` must not exist, or be a previous sweep report and ``force`` be
    true; then only fusionlab's files in it are replaced (see
    :func:`evaluation.report.atomic_directory`); ``protect``: input files that must not be
    touched. Otherwise a :class:`~fusionlab.errors.ConfigError`. Returns ``result`` with
    ``files`` set.
    """
    from .report import atomic_directory

    out = Path(out_dir)
    png = f"rmse_vs_{result.kind.value}.png"
    files = {"json": str(out / "results.json"), "report": str(out / "report.md")}
    if figure:
        files["figure"] = str(out / png)
    result = replace(result, files=files)
    with atomic_directory(out, kind="sweep", force=force, protect=protect) as tmp:
        text = json.dumps(result.to_dict(), indent=1, allow_nan=False)
        (tmp / "results.json").write_text(text + "\n")
        if figure:
            plot_sweep(result, tmp / png)
        (tmp / "report.md").write_text(render_markdown(result, png if figure else None))
    return result


def read_sweep(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A sweep's ``results.json`` (or the folder holding it), checked for format and version."""
    p = Path(path)
    if p.is_dir():
        p = p / "results.json"
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError("no sweep results here", file=str(p)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"not a readable sweep results file ({_one_line(e)})",
                          file=str(p)) from None
    if not isinstance(d, dict) or d.get("format") != SWEEP_FORMAT:
        raise ConfigError(f"not a fusionlab sweep file (format {SWEEP_FORMAT!r} expected)",
                          file=str(p))
    if d.get("version") != SWEEP_VERSION:
        raise ConfigError(f"sweep file version {d.get('version')} (this code reads "
                          f"{SWEEP_VERSION})", file=str(p))
    return d


def read_offset_sweep(path: str | os.PathLike[str]) -> OffsetSweep:
    """The :class:`~evaluation.claims.OffsetSweep` of an offset sweep's results (claim C4)."""
    from .claims import OffsetSweep

    d = read_sweep(path)
    if d.get("kind") != SweepKind.OFFSET.value or "offset_sweep" not in d:
        raise ConfigError(f"a {d.get('kind')} sweep, not a clock-offset sweep", file=str(path))
    return OffsetSweep.from_dict(d["offset_sweep"])

