"""The data of a sweep: one simulated dataset per value of the varied factor.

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
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from fusionlab.errors import ConfigError
from fusionlab.options import parse_enum
from fusionlab.progress import ProgressFn, noop_progress
from fusionlab.sim.presets import PRESETS, Preset
from fusionlab.sim.simulate import (
    NOMINAL_P_BM_M,
    SimConfig,
    draw_lab,
    make_splits,
    simulate_recordings,
)
from fusionlab.types import Dataset

from .factors import FACTORS, NoiseTarget, SweepKind, check_seed, misaligned_lab, sweep_config

__all__ = ["SPLIT", "SWEEP_PRESETS", "resolve_preset", "recording_seed", "simulate_sweep_dataset",
           "simulate_factors_dataset", "truth_summary"]

SPLIT = "paper"
#: Tag of the random stream of a sweep's recordings (an arbitrary, fixed constant).
_RECORDINGS_TAG = 0x5EE9_0001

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



def recording_seed(seed: int) -> int:
    """The seed of a sweep's recordings: derived from ``seed`` (so not the preset's recordings of
    that seed, which use ``seed`` itself), the same for every value of a sweep."""
    ss = np.random.SeedSequence([check_seed(seed), _RECORDINGS_TAG])
    return int(ss.generate_state(1, dtype=np.uint32)[0])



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
    tag = "nominal" if value is None else f"{FACTORS[kind].display(value):g}"
    attrs: dict[str, Any] = {
        "preset": p.name, "sweep": kind.value, "sweep_value": value,
        "description": f"{kind.value} sweep at {tag} ({FACTORS[kind].display_unit}) on "
                       f"{p.name}: {p.description}"}
    if kind is SweepKind.NOISE:
        attrs["noise_target"] = parse_enum(NoiseTarget, noise_target, "noise target").value
    return simulate_factors_dataset(() if value is None else ((kind, value),), preset=p,
                                    seed=seed, noise_target=noise_target, progress=progress,
                                    name=f"{p.name}-{kind.value}-{tag}", attrs=attrs)


def simulate_factors_dataset(factors: Sequence[tuple[SweepKind | str, float]], *,
                             preset: str | Preset = "sweep-small", seed: int = 0,
                             noise_target: NoiseTarget | str = NoiseTarget.BOTH,
                             progress: ProgressFn = noop_progress, name: str | None = None,
                             attrs: Mapping[str, Any] | None = None) -> Dataset:
    """The dataset with every factor of ``factors`` set (each a ``(kind, value)``, composed in
    that order with :func:`~evaluation.sweeps.factors.sweep_config`; a calibration level
    misaligns the lab): one sweep value, or one cell of a regime map.

    Lab from ``seed`` (as :func:`fusionlab.sim.simulate_preset` draws it), recordings from
    :func:`recording_seed`: the same motions whatever the factors; splits like the preset's
    (``paper`` split only). ``name`` and ``attrs`` default to the factors' values.
    """
    p = resolve_preset(preset)
    seed = check_seed(seed)
    set_ = [(parse_enum(SweepKind, k, "sweep kind"), v) for k, v in factors]
    config = p.config
    for kind, value in set_:
        config = sweep_config(kind, value, config, noise_target=noise_target)
    lab = draw_lab(config, seed)
    for kind, value in set_:
        if kind is SweepKind.CALIBRATION:
            lab = misaligned_lab(lab, value, seed)
    rec_seed = recording_seed(seed)
    recordings = simulate_recordings(config, lab, seed=rec_seed, stomachs=p.stomachs,
                                     cameras=p.cameras, n_frames=p.n_frames, progress=progress)
    splits = make_splits(recordings, test_fraction=p.test_fraction,
                         validation_fraction=p.validation_fraction, unseen_test_stomachs=())
    tags = [f"{k.value}-{FACTORS[k].display(v):g}" for k, v in set_]
    if attrs is None:
        shown = ", ".join(f"{k.value} {FACTORS[k].display(v):g} {FACTORS[k].display_unit}"
                          for k, v in set_) or "nominal"
        attrs = {"preset": p.name, "factors": {k.value: v for k, v in set_},
                 "description": f"{shown} on {p.name}: {p.description}"}
    out = {"seed": seed, "recording_seed": rec_seed, "generator": "fusionlab.sim", **attrs}
    return Dataset(name or "-".join([p.name, *tags] if tags else [p.name, "nominal"]),
                   {r.name: r for r in recordings}, splits, out)


def _angle_deg(r: Rotation) -> float:
    return float(np.degrees(np.linalg.norm(r.as_rotvec())))


def truth_summary(ds: Dataset) -> dict[str, Any]:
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
