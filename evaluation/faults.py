"""Fault-injection benchmark: sensor faults are normal data (``fusionlab faults``).

Every fault is a small pure function ``(Recording, numpy.random.Generator) -> Injected`` (seeded):
it changes the sensor streams of one test part and nothing else (never the ground truth, never
the training data), and says which samples it corrupted, per stream (:class:`Injected`).
:func:`run_faults` injects each fault into the split's **test parts only** (the training and
validation parts stay clean, so every method is fitted on clean data exactly as in ``fusionlab
compare``), runs the methods through :func:`evaluation.harness.compare` and scores, per method
and fault:

- the translational and rotational RMSE on the method's valid frames, and their ratio against
  the same method on the clean data (the same harness run without the fault);
- the **attainable reference**: the same method on the clean test parts with the corrupted
  samples flagged invalid (:func:`flagged`; a perfect detector), its ratio against clean and
  the **detection gap** (fault ratio / reference ratio: 1.0 is as good as a perfect detector).
  A fault that only flags samples invalid is its own reference (:func:`flags_only`: no second
  run);
- two aims for a fused method, both reported: the plain one (ratio <= :data:`RATIO_AIM`) and
  the attainable one (ratio <= :func:`attainable_aim`: 1.5x, or 10 % above the reference where
  a perfect detector cannot reach 1.5x either), each with no NaN, no exception and not worse
  than the healthy single sensor;
- the coverage (valid frames / test frames: a method that hides a fault by flagging frames
  invalid shows it here);
- the number of non-finite values in its estimates, and the exceptions (failed recordings,
  ``failed`` / ``partial`` status);
- the RMSE of the healthy single sensor under the same fault (``evo-only`` for a magnetic or
  an array fault, ``magnetic-only`` for an EVO fault), the bar a fused method must not fall
  below.

The raw Hall readings (``hall``) stay in the test parts when a method of the run reads them
(``Fuser.raw_streams``: the tightly coupled fusers) and are dropped otherwise. Every magnetic
fault writes its raw counterpart into ``hall`` where the same physical event has one (its
docstring says what, or that it is the solver's alone), and the **array faults** (``hall-*``:
dead, noisy, saturated, NaN and gain-drifting sensors) corrupt the readings and re-run the
5-DoF solver on them (:func:`resolve_mag`), so the loose fusers, which read its output, see
the same physical fault (docs/conventions.md, "Fault injection").

Faults that a :class:`~fusionlab.types.Recording` cannot hold (a *valid* sample with a zero
quaternion, a zero axis, an absurd position or the wrong number of values: the data model
refuses them) are **streaming faults**: the causal methods' streaming forms
(``fuser.stream(...)``) are fed the test recording's measurements once as they are and once with
the bad sample, and compared (ratio of RMSE, the largest pose difference after the bad sample,
exceptions, the fuser's count of skipped samples).

Timings of a fault scale with the part: on the benchmark's 33-40 s test parts the "30 s" EVO
loss lasts 30 s; on the smoke preset's 7-8 s parts it is capped at 70 % of the part.

The report folder (``results.json`` of format ``fusionlab-faults``, ``report.md``,
``faults.png``) is written by :func:`write_fault_report` into a temporary folder beside the
target and renamed into place; an existing target that is not a previous fault report is
refused.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import os
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from fusionlab.errors import ConfigError
from fusionlab.fuser import Fuser, Measurement
from fusionlab.progress import ProgressFn, noop_progress
from fusionlab.sim.magnetics import DEFAULT_MAGNETIC_PARAMS, nominal_sensor_positions
from fusionlab.types import OPTIONAL_RAW_STREAMS, Dataset, Recording, Split, Stream, concat_streams

__all__ = [
    "FAULTS_FORMAT",
    "FAULTS_VERSION",
    "DEFAULT_METHODS",
    "SMOKE_FAULTS",
    "SMOKE_MARGIN",
    "SMOKE_RATIOS",
    "RATIO_AIM",
    "REFERENCE_SLACK",
    "Fault",
    "Injected",
    "flagged",
    "flags_only",
    "attainable_aim",
    "aim_counts",
    "FAULTS",
    "STREAM_FAULTS",
    "fault_names",
    "inject_faults",
    "run_faults",
    "run_stream_fault",
    "FaultResults",
    "write_fault_report",
    "render_markdown",
    "mag_stuck",
    "mag_stuck_noisy",
    "mag_frozen",
    "mag_clock_jump",
    "mag_outlier_bursts",
    "mag_axis_flips",
    "mag_outage",
    "mag_invalid_nan",
    "resolve_mag",
    "inject_fault_pair",
    "hall_dead_sensors",
    "hall_noisy_sensor",
    "hall_saturated_sensor",
    "hall_nan_sensor",
    "hall_gain_drift",
    "evo_tracking_loss",
    "evo_silent_jumps",
    "evo_frozen",
    "evo_invalid_nan",
]

FAULTS_FORMAT = "fusionlab-faults"
FAULTS_VERSION = 2  #: 2: the flagged reference, detection gap, attainable aim
#: The fused methods' plain aim: within this factor of their clean RMSE under every fault.
RATIO_AIM = 1.5
#: The attainable aim: within this factor of the fault's flagged reference (a perfect
#: detector) where that is above RATIO_AIM (:func:`attainable_aim`).
REFERENCE_SLACK = 1.1
_RATIO_CHECKS = ("ratio_ok", "attainable_ok")
DEFAULT_METHODS = ("evo-only", "magnetic-only", "ekf", "ukf", "graph-batch", "graph-isam2")
#: The development check of the robustness (``tests/test_faults.py``, and a tuning trial's
#: constraint, ``evaluation.tuning.development_checks``): translation RMSE ratios (fault / clean,
#: smoke preset seed 0, its test parts, valid frames) of the registered configurations measured
#: after the robustness work, and the margin a regression may use. (Before it: ekf 8.4x stuck,
#: 16x outlier bursts, 13.6x axis flips; graph-batch 40x and graph-isam2 35x silent EVO jumps.)
#: The graphs' evo-invalid-nan rows are those of the EVO dropout test (baselines.common.
#: gap_continuous; before it 1.68x / 1.57x on the benchmark). graph-isam2's mag-stuck-noisy
#: rose from 1.11 to 1.21 with the take-back of the stuck samples: on these 8 s parts the
#: samples it takes back (from an onset estimate 0.2-0.3 s early) cost about what the stuck
#: ones did; on the benchmark's 33-40 s parts the take-back brought 2.08x down to 1.70x.
SMOKE_RATIOS: dict[tuple[str, str], float] = {
    ("ekf", "mag-stuck"): 1.11, ("ekf", "mag-stuck-noisy"): 1.15,
    ("ekf", "mag-clock-jump"): 1.04, ("ekf", "mag-outlier-bursts"): 1.04,
    ("ekf", "mag-axis-flips"): 1.04, ("ekf", "evo-silent-jumps"): 1.48,
    ("graph-batch", "mag-stuck"): 1.38, ("graph-batch", "mag-stuck-noisy"): 1.53,
    ("graph-batch", "mag-clock-jump"): 1.12, ("graph-batch", "mag-outlier-bursts"): 1.18,
    ("graph-batch", "mag-axis-flips"): 1.00, ("graph-batch", "evo-silent-jumps"): 1.13,
    ("graph-batch", "evo-invalid-nan"): 0.84,
    ("graph-isam2", "mag-stuck"): 1.13, ("graph-isam2", "mag-stuck-noisy"): 1.21,
    ("graph-isam2", "mag-clock-jump"): 1.05, ("graph-isam2", "mag-outlier-bursts"): 1.07,
    ("graph-isam2", "mag-axis-flips"): 1.00, ("graph-isam2", "evo-silent-jumps"): 1.47,
    ("graph-isam2", "evo-invalid-nan"): 0.96,
}
SMOKE_MARGIN = 0.15
#: the faults of that check
SMOKE_FAULTS = ("mag-stuck", "mag-stuck-noisy", "mag-clock-jump", "mag-outlier-bursts",
                "mag-axis-flips", "evo-silent-jumps", "evo-invalid-nan")
#: faulty sensor -> healthy one (``hall``: the array's faults, which reach ``mag`` through the
#: solver, :func:`resolve_mag`)
SINGLE_SENSOR = {"mag": "evo-only", "evo": "magnetic-only", "hall": "evo-only"}
#: Streams timestamped by the magnetic system's clock (a clock jump moves them all).
MAG_CLOCK_STREAMS = ("mag", "mag_quality", "hall")
#: The array's white noise per reading (T), the unit of the noisy-sensor fault.
_READING_NOISE_T = DEFAULT_MAGNETIC_PARAMS.array.noise_T
#: How far (m) the solver, re-run on a part's clean readings, may land from its recorded 5-DoF
#: output for :func:`resolve_mag` to trust that it is the solver that made it (the re-run's
#: chains start elsewhere: 8 um measured on the smoke preset).
_RESOLVE_TOL_M = 1e-4


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
class Injected(NamedTuple):
    """What a fault function returns: the faulted recording and, per stream it touched, the
    mask of the samples it corrupted (aligned with the *input* recording's samples of that
    stream; every fault keeps the number of samples).

    Corrupted: a sample whose values the fault replaced (stuck, frozen, outliers, flipped,
    garbage) or that it flagged invalid; for a change of offset (EVO relocalizing in a new frame,
    the magnetic clock jumping) the first sample under the new offset only: the samples after it
    are true measurements under another frame or clock, which no flag can express, and a
    detector sees the discontinuity there. :func:`flagged` turns the mask into the fault's
    attainable reference (a perfect detector's input)."""

    recording: Recording
    corrupted: Mapping[str, np.ndarray]


def flagged(clean: Recording, corrupted: Mapping[str, np.ndarray]) -> Recording:
    """``clean`` with the ``corrupted`` samples flagged invalid and nothing else changed: what a
    perfect detector would hand a method (it knows which samples the fault corrupted)."""
    return _with_streams(clean, **{k: clean.streams[k].with_(valid=clean.streams[k].valid & ~m)
                                   for k, m in corrupted.items()})


def _with_streams(rec: Recording, **streams: Stream) -> Recording:
    s = dict(rec.streams)
    s.update(streams)
    return dataclasses.replace(rec, streams=s)


def _from(n: int, i0: int) -> np.ndarray:
    """Mask of ``n`` samples, True from index ``i0`` on."""
    mask = np.zeros(n, bool)
    mask[i0:] = True
    return mask


def _at(n: int, indices: Sequence[int]) -> np.ndarray:
    """Mask of ``n`` samples, True at ``indices`` (those inside the range)."""
    mask = np.zeros(n, bool)
    idx = [i for i in indices if 0 <= i < n]
    mask[idx] = True
    return mask


def _freeze(stream: Stream, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(values, valid, frozen) of ``stream`` with each run of ``windows`` repeating the last
    valid sample at its start, flagged valid; ``frozen``: the repeats (the window's samples but
    the one repeated)."""
    values, valid = stream.values.copy(), stream.valid.copy()
    frozen = np.zeros(len(stream), bool)
    for start, stop in _runs(windows):
        src = _last_valid_before(stream, start + 1)
        values[start:stop] = values[src]
        valid[start:stop] = True
        frozen[start:stop] = True
        if start <= src < stop:
            frozen[src] = False
    return values, valid, frozen


def _onset(t: np.ndarray, u: float) -> int:
    """Index of the first sample at or after fraction ``u`` of the span of ``t``."""
    t0 = t[0] + u * (t[-1] - t[0])
    return int(np.searchsorted(t, t0, side="left"))


def _duration(rec: Recording) -> float:
    t = rec.frame_times
    return float(t[-1] - t[0]) if len(t) > 1 else 0.0


def _windows(t: np.ndarray, rng: np.random.Generator, n: int, length_s: float,
             lo: float = 0.1, hi: float = 0.95) -> np.ndarray:
    """Mask of ``n`` non-overlapping windows of ``length_s`` inside fractions [lo, hi] of t."""
    mask = np.zeros(len(t), bool)
    if len(t) < 2:
        return mask
    span = t[-1] - t[0]
    a, b = t[0] + lo * span, t[0] + hi * span - length_s
    if b <= a:
        return mask
    # n slots of equal width, one window at a random place in each: never overlapping
    width = (b - a) / n
    for k in range(n):
        s = a + k * width + rng.uniform(0.0, max(width - length_s, 0.0))
        mask |= (t >= s) & (t < s + length_s)
    return mask


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _random_unit(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    return _unit(rng.normal(size=(3,) if n is None else (n, 3)))


def _hall(rec: Recording) -> Stream | None:
    """The recording's raw readings (``hall``) when it has them on the ``mag`` samples' clock
    (the same timestamps, docs/conventions.md, "Streams of a recording"), else None: a
    magnetic fault then has no raw counterpart to write."""
    hall = rec.streams.get("hall")
    if hall is None or rec.mag is None or not np.array_equal(hall.t, rec.mag.t):
        return None
    return hall


def _with_hall(rec: Recording, streams: dict[str, Stream], corrupted: dict[str, np.ndarray],
               values: np.ndarray, valid: np.ndarray, mask: np.ndarray) -> None:
    """In place: ``streams`` and ``corrupted`` gain the ``hall`` stream with ``values`` and
    ``valid`` and its corrupted samples ``mask`` (nothing when ``rec`` has no readings)."""
    hall = _hall(rec)
    if hall is None:
        return
    streams["hall"] = hall.with_(values=values, valid=valid)
    corrupted["hall"] = mask


def _last_valid_before(stream: Stream, i: int) -> int:
    idx = np.flatnonzero(stream.valid[:i])
    if len(idx):
        return int(idx[-1])
    idx = np.flatnonzero(stream.valid)
    return int(idx[0]) if len(idx) else 0


# ----------------------------------------------------------------------------------------------
# the magnetic faults (values in S: px, py, pz, mx, my, mz)
# ----------------------------------------------------------------------------------------------
def mag_stuck(rec: Recording, rng: np.random.Generator) -> Injected:
    """From a random time in the middle fifth of the part (40-60 %) on, the magnetic output is
    constant (its last good sample), every sample flagged valid. The raw readings: the
    acquisition is stuck, so ``hall`` repeats the readings of that last good sample (bit for
    bit) on the same samples."""
    mag = rec.mag
    i0 = _onset(mag.t, rng.uniform(0.4, 0.6))
    values, valid = mag.values.copy(), mag.valid.copy()
    src = _last_valid_before(mag, i0)
    values[i0:] = values[src]
    valid[i0:] = True
    streams = {"mag": mag.with_(values=values, valid=valid)}
    corrupted = {"mag": _from(len(mag), i0)}
    hall = _hall(rec)
    if hall is not None:
        z, ok = hall.values.copy(), hall.valid.copy()
        z[i0:] = z[src] if ok[src] else z[_last_valid_before(hall, i0)]
        ok[i0:] = True
        _with_hall(rec, streams, corrupted, z, ok, _from(len(mag), i0))
    return Injected(_with_streams(rec, **streams), corrupted)


def mag_stuck_noisy(rec: Recording, rng: np.random.Generator) -> Injected:
    """As :func:`mag_stuck`, with white noise on the constant (0.5 mm per axis, 1 deg on the
    axis): a sensor stuck near one output, not bit-identical. The raw readings: ``hall``
    repeats the last good sample's readings plus fresh white noise of the array's reading noise
    (1 uT per reading, ``fusionlab.sim.magnetics.HallArrayParams.noise_T``) on each sample: the
    field held still, the sensors' noise alive (drawn after the 5-DoF noise, so ``mag`` is the
    same as without readings)."""
    mag = rec.mag
    i0 = _onset(mag.t, rng.uniform(0.4, 0.6))
    values, valid = mag.values.copy(), mag.valid.copy()
    n = len(mag) - i0
    src = _last_valid_before(mag, i0)
    base = values[src]
    values[i0:, :3] = base[:3] + rng.normal(0.0, 0.5e-3, size=(n, 3))
    values[i0:, 3:6] = _unit(base[3:6] + rng.normal(0.0, np.deg2rad(1.0), size=(n, 3)))
    valid[i0:] = True
    streams = {"mag": mag.with_(values=values, valid=valid)}
    corrupted = {"mag": _from(len(mag), i0)}
    hall = _hall(rec)
    if hall is not None:
        z, ok = hall.values.copy(), hall.valid.copy()
        row = z[src] if ok[src] else z[_last_valid_before(hall, i0)]
        z[i0:] = row + rng.normal(0.0, _READING_NOISE_T, size=(n, z.shape[1]))
        ok[i0:] = True
        _with_hall(rec, streams, corrupted, z, ok, _from(len(mag), i0))
    return Injected(_with_streams(rec, **streams), corrupted)


def mag_frozen(rec: Recording, rng: np.random.Generator) -> Injected:
    """Three windows (2 s each, at most 8 % of the part) in which the sensor repeats the sample
    at the window's start exactly, flagged valid; then it recovers. The raw readings: the
    acquisition froze, so ``hall`` repeats its readings of the same sample in the same
    windows."""
    mag = rec.mag
    length = min(2.0, 0.08 * _duration(rec))
    windows = _windows(mag.t, rng, 3, length)
    values, valid, frozen = _freeze(mag, windows)
    streams = {"mag": mag.with_(values=values, valid=valid)}
    corrupted = {"mag": frozen}
    hall = _hall(rec)
    if hall is not None:
        z, ok, frozen_z = _freeze(hall, windows)
        _with_hall(rec, streams, corrupted, z, ok, frozen_z)
    return Injected(_with_streams(rec, **streams), corrupted)


def mag_clock_jump(rec: Recording, rng: np.random.Generator, jump_s: float = 0.5) -> Injected:
    """From a random time (30-50 % of the part) on, the magnetic clock reads ``jump_s`` (0.5 s)
    late: every magnetic-clock timestamp (``mag``, ``mag_quality``, ``hall``) from there on is
    shifted by +0.5 s. No sample is lost; the timestamps show a gap. The raw readings: the same
    late clock stamps them, so ``hall`` is shifted with ``mag`` (its first sample under the new
    offset reported corrupted as ``mag``'s)."""
    mag = rec.mag
    i0 = _onset(mag.t, rng.uniform(0.3, 0.5))
    t = mag.t.copy()
    t[i0:] += jump_s
    changed = {k: rec.streams[k].with_(t=t) for k in MAG_CLOCK_STREAMS if k in rec.streams
               and np.array_equal(rec.streams[k].t, mag.t)}
    # an offset change: its first sample is the corrupted one (see Injected)
    return Injected(_with_streams(rec, **changed), {k: _at(len(mag), [i0]) for k in changed})


def mag_outlier_bursts(rec: Recording, rng: np.random.Generator) -> Injected:
    """Four bursts (0.4 s = 20 samples each) of consistent gross errors: within a burst the
    position is off by one 15-30 mm offset and the axis tilted by one 30-90 deg rotation (a
    solver locked onto a wrong solution), plus 1 mm / 2 deg noise; flagged valid. No raw
    counterpart: the solver's error, not the sensors' (the readings are right), so ``hall``
    stays clean and a fuser on the readings does not see it."""
    mag = rec.mag
    mask = _windows(mag.t, rng, 4, 0.4)
    values, valid = mag.values.copy(), mag.valid.copy()
    for start, stop in _runs(mask):
        n = stop - start
        off = _random_unit(rng) * rng.uniform(0.015, 0.030)
        rot = Rotation.from_rotvec(_random_unit(rng) * np.deg2rad(rng.uniform(30, 90)))
        base = values[start:stop].copy()
        good = valid[start:stop]
        if not good.all():  # invalid samples hold NaN: give them the neighbours' value
            base[~good] = values[_last_valid_before(mag, start + 1)]
        values[start:stop, :3] = base[:, :3] + off + rng.normal(0, 1e-3, (n, 3))
        ax = rot.apply(base[:, 3:6]) + rng.normal(0, np.deg2rad(2.0), (n, 3))
        values[start:stop, 3:6] = _unit(ax)
        valid[start:stop] = True
    return Injected(_with_streams(rec, mag=mag.with_(values=values, valid=valid)),
                    {"mag": mask})


def mag_axis_flips(rec: Recording, rng: np.random.Generator) -> Injected:
    """Three windows (1 s each, at most 4 % of the part) in which the solver reports the
    magnet axis sign-flipped (``m -> -m``, position right), flagged valid. No raw counterpart:
    a sign error of the solver's output (the readings fix the axis' sign), so ``hall`` stays
    clean."""
    mag = rec.mag
    mask = _windows(mag.t, rng, 3, min(1.0, 0.04 * _duration(rec))) & mag.valid
    values = mag.values.copy()
    values[mask, 3:6] *= -1.0
    return Injected(_with_streams(rec, mag=mag.with_(values=values)), {"mag": mask})


def mag_outage(rec: Recording, rng: np.random.Generator) -> Injected:
    """A 5 s magnetic outage (at most 15 % of the part): samples invalid, values NaN. The raw
    readings: the acquisition is out, so the ``hall`` samples of the same instants are invalid
    and NaN too."""
    mag = rec.mag
    mask = _windows(mag.t, rng, 1, min(5.0, 0.15 * _duration(rec)), 0.2, 0.9)
    values = mag.values.copy()
    values[mask] = np.nan
    streams = {"mag": mag.with_(values=values, valid=mag.valid & ~mask)}
    corrupted = {"mag": mask}
    hall = _hall(rec)
    if hall is not None:
        z = hall.values.copy()
        z[mask] = np.nan
        _with_hall(rec, streams, corrupted, z, hall.valid & ~mask, mask)
    return Injected(_with_streams(rec, **streams), corrupted)


def mag_invalid_nan(rec: Recording, rng: np.random.Generator) -> Injected:
    """10 % of the samples flagged invalid, holding NaN, inf, zeros or 1e6 m garbage (invalid
    samples may hold anything: a method must not read them). The raw readings: the acquisition
    lost those samples, so the ``hall`` samples of the same instants are invalid and hold the
    same kind of garbage (NaN, inf, zeros or 1e6 T)."""
    mag = rec.mag
    bad = rng.random(len(mag)) < 0.10
    values = mag.values.copy()
    kinds = rng.integers(0, 4, size=int(bad.sum()))
    garbage = np.select([kinds[:, None] == 0, kinds[:, None] == 1, kinds[:, None] == 2],
                        [np.full((len(kinds), 6), np.nan), np.full((len(kinds), 6), np.inf),
                         np.zeros((len(kinds), 6))], np.full((len(kinds), 6), 1e6))
    values[bad] = garbage
    streams = {"mag": mag.with_(values=values, valid=mag.valid & ~bad)}
    corrupted = {"mag": bad}
    hall = _hall(rec)
    if hall is not None:
        z = hall.values.copy()
        z[bad] = np.select([kinds[:, None] == 0, kinds[:, None] == 1, kinds[:, None] == 2],
                           [np.nan, np.inf, 0.0], 1e6) * np.ones((1, z.shape[1]))
        _with_hall(rec, streams, corrupted, z, hall.valid & ~bad, bad)
    return Injected(_with_streams(rec, **streams), corrupted)


# ----------------------------------------------------------------------------------------------
# the array faults (the raw readings, ``hall``: (M, 64) B_z in T)
# ----------------------------------------------------------------------------------------------
def resolve_mag(clean: Recording, rec: Recording, rows: np.ndarray
                ) -> tuple[dict[str, Stream], np.ndarray]:
    """The 5-DoF solver (``fusionlab.sim.mag_solver.solve_batch``, the simulator's: the design
    grid, the capsule's moment ``truth.magnet_moment_Am2``) re-run on ``rec``'s faulty readings
    at the samples ``rows``, so that a fault of the array reaches ``mag`` and ``mag_quality``
    as the same physical fault would (the loose fusers read the solver's output). Returns the
    changed streams and the samples re-solved (``rows``; none when the solver cannot be the
    one that made ``mag``: no ``truth``, another array, or its re-run on the clean readings
    of the part's first 16 valid samples more than 0.1 mm from the recorded output: an imported
    recording's ``mag`` then stays as it is)."""
    from fusionlab.sim.mag_solver import solve_batch

    none: tuple[dict[str, Stream], np.ndarray] = ({}, np.zeros(len(clean.mag), bool))
    hall, mag = _hall(rec), clean.mag
    truth = clean.truth
    grid = nominal_sensor_positions(DEFAULT_MAGNETIC_PARAMS.array)
    if hall is None or truth is None or hall.values.shape[1] != len(grid) or not rows.any():
        return none
    chk = np.flatnonzero(mag.valid & clean.streams["hall"].valid)[:16]
    if not len(chk):
        return none
    ref = solve_batch(clean.streams["hall"].values[chk], grid, truth.magnet_moment_Am2)
    if not (ref.valid.all() and np.abs(ref.positions_S - mag.values[chk, :3]).max()
            <= _RESOLVE_TOL_M):
        return none
    idx = np.flatnonzero(rows)
    z = hall.values[idx]
    ok = hall.valid[idx]
    sol = solve_batch(np.where(ok[:, None], z, np.nan), grid, truth.magnet_moment_Am2)
    values, valid = mag.values.copy(), mag.valid.copy()
    values[idx] = np.c_[sol.positions_S, sol.axes_S]
    valid[idx] = sol.valid & ok
    out = {"mag": mag.with_(values=values, valid=valid)}
    q = clean.streams.get("mag_quality")
    if q is not None and np.array_equal(q.t, mag.t):
        qv, qok = q.values.copy(), q.valid.copy()
        qv[idx] = np.c_[sol.residual_rms_T, sol.iterations.astype(np.float64)]
        qok[idx] = np.isfinite(sol.residual_rms_T)
        out["mag_quality"] = q.with_(values=qv, valid=qok)
    return out, rows.copy()


def _array_fault(rec: Recording, z: np.ndarray, valid: np.ndarray) -> Injected:
    """The recording with ``hall`` holding ``z`` (flagged ``valid``) and ``mag`` re-solved at
    every sample whose readings changed (:func:`resolve_mag`); corrupted: those samples."""
    hall = _hall(rec)
    assert hall is not None
    old = hall.values
    changed = (valid != hall.valid) | ~np.all((z == old) | (np.isnan(z) & np.isnan(old)), axis=1)
    faulted = _with_streams(rec, hall=hall.with_(values=z, valid=valid))
    streams, solved = resolve_mag(rec, faulted, changed)
    corrupted = {"hall": changed}
    if solved.any():
        corrupted["mag"] = solved
        if "mag_quality" in streams:
            corrupted["mag_quality"] = solved
    return Injected(_with_streams(faulted, **streams), corrupted)


def _needs_hall(rec: Recording) -> Stream:
    hall = _hall(rec)
    if hall is None:
        raise ConfigError(f"an array fault needs the raw readings ('hall') on the magnetic "
                          f"samples' clock; recording '{rec.name}' has none")
    return hall


def _sensors(rng: np.random.Generator, k: int, n: int = 1) -> np.ndarray:
    return np.sort(rng.choice(k, size=n, replace=False))


def hall_dead_sensors(rec: Recording, rng: np.random.Generator, n: int = 3) -> Injected:
    """From a random time (40-60 % of the part) on, three random sensors of the array are dead:
    they read a constant 0 T (no field), flagged valid. ``mag`` is re-solved from the faulty
    readings (:func:`resolve_mag`)."""
    hall = _needs_hall(rec)
    i0 = _onset(hall.t, rng.uniform(0.4, 0.6))
    cols = _sensors(rng, hall.values.shape[1], n)
    z = hall.values.copy()
    rows = hall.valid.copy()
    rows[:i0] = False
    z[np.ix_(rows, cols)] = 0.0
    return _array_fault(rec, z, hall.valid.copy())


def hall_noisy_sensor(rec: Recording, rng: np.random.Generator, factor: float = 20.0
                      ) -> Injected:
    """One random sensor 20x noisier than the array's 1 uT per reading over the whole part
    (white noise of ``sqrt(20^2 - 1)`` uT added), flagged valid; ``mag`` re-solved."""
    hall = _needs_hall(rec)
    col = int(_sensors(rng, hall.values.shape[1])[0])
    z = hall.values.copy()
    rows = hall.valid
    sd = _READING_NOISE_T * math.sqrt(factor * factor - 1.0)
    z[rows, col] += rng.normal(0.0, sd, size=int(rows.sum()))
    return _array_fault(rec, z, hall.valid.copy())


def hall_saturated_sensor(rec: Recording, rng: np.random.Generator, rail: float = 0.7
                          ) -> Injected:
    """One sensor, drawn among the four that read the strongest field over the part, saturates:
    its readings clipped at a rail of +-70 % of its largest absolute reading in the part,
    flagged valid (a sensor set to too sensitive a range); ``mag`` re-solved at the clipped
    samples."""
    hall = _needs_hall(rec)
    z = hall.values.copy()
    ok = hall.valid
    peak = np.where(ok[:, None], np.abs(z), 0.0).max(axis=0)
    col = int(rng.choice(np.argsort(peak)[-4:]))
    lim = rail * peak[col]
    z[ok, col] = np.clip(z[ok, col], -lim, lim)
    return _array_fault(rec, z, hall.valid.copy())


def hall_nan_sensor(rec: Recording, rng: np.random.Generator, fraction: float = 0.25
                    ) -> Injected:
    """From a random time (40-60 % of the part) on, one random sensor returns NaN on a quarter
    of the samples (failed reads). A recording cannot hold a valid sample with a non-finite
    value (``fusionlab.types.Stream``: hall is valid where every reading is finite), so those
    samples are flagged invalid, for every method: the 5-DoF solver cannot solve them either
    (``mag`` invalid, NaN, at the same samples). A NaN reading *inside a valid* sample can only
    reach a streaming form: ``stream-hall-nan-sensor``."""
    hall = _needs_hall(rec)
    i0 = _onset(hall.t, rng.uniform(0.4, 0.6))
    col = int(_sensors(rng, hall.values.shape[1])[0])
    bad = (rng.random(len(hall)) < fraction) & hall.valid
    bad[:i0] = False
    z = hall.values.copy()
    z[bad, col] = np.nan
    return _array_fault(rec, z, hall.valid & ~bad)


def hall_gain_drift(rec: Recording, rng: np.random.Generator, drift: float = 0.2) -> Injected:
    """One random sensor's gain drifts linearly over the part, from its calibrated value at the
    first sample to +20 % at the last (a temperature drift), flagged valid; ``mag``
    re-solved."""
    hall = _needs_hall(rec)
    col = int(_sensors(rng, hall.values.shape[1])[0])
    t = hall.t
    span = float(t[-1] - t[0]) if len(t) > 1 else 1.0
    gain = 1.0 + drift * (t - t[0]) / span
    z = hall.values.copy()
    ok = hall.valid
    z[ok, col] *= gain[ok]
    return _array_fault(rec, z, hall.valid.copy())


# ----------------------------------------------------------------------------------------------
# the EVO faults (values: pose of C in V, x y z qx qy qz qw)
# ----------------------------------------------------------------------------------------------
def _left_multiply(values: np.ndarray, rows: np.ndarray, rot: Rotation, centre: np.ndarray,
                   shift: np.ndarray) -> None:
    """In place: the poses ``rows`` of ``values`` rotated by ``rot`` about ``centre`` and
    shifted by ``shift`` (a change of EVO's frame V: ``T_V'C = E T_VC``)."""
    p = values[rows, :3]
    values[rows, :3] = rot.apply(p - centre) + centre + shift
    values[rows, 3:7] = (rot * Rotation.from_quat(values[rows, 3:7])).as_quat()


def evo_tracking_loss(rec: Recording, rng: np.random.Generator,
                      duration_s: float = 30.0) -> Injected:
    """EVO loses track for 30 s (at most 70 % of the part), starting at 10-20 % of the part:
    frames invalid, values NaN. It then relocalizes in its own frame with the simulator's
    relocalization error (1.5 deg about the camera, 1 mm), unflagged."""
    evo = rec.evo
    d = min(duration_s, 0.7 * _duration(rec))
    t0 = evo.t[0] + rng.uniform(0.1, 0.2) * _duration(rec)
    lost = (evo.t >= t0) & (evo.t < t0 + d)
    values = evo.values.copy()
    after = np.flatnonzero(evo.t >= t0 + d)
    after = after[evo.valid[after]]
    corrupted = lost.copy()
    if len(after):
        rot = Rotation.from_rotvec(_random_unit(rng) * np.deg2rad(1.5))
        _left_multiply(values, after, rot, values[after[0], :3].copy(),
                       _random_unit(rng) * 1.0e-3)
        corrupted[after[0]] = True  # the relocalization: a change of frame (see Injected)
    values[lost] = np.nan
    return Injected(_with_streams(rec, evo=evo.with_(values=values, valid=evo.valid & ~lost)),
                    {"evo": corrupted})


def evo_silent_jumps(rec: Recording, rng: np.random.Generator, jump_m: float = 0.020
                     ) -> Injected:
    """Three silent relocalizations: at random frames (20-90 % of the part) EVO's frame jumps by
    20 mm (random direction) and 2 deg (about the camera), kept from then on; every frame stays
    flagged valid."""
    evo = rec.evo
    values = evo.values.copy()
    span = _duration(rec)
    times = np.sort(evo.t[0] + span * rng.uniform(0.2, 0.9, size=3))
    jumps = np.zeros(len(evo), bool)
    for tj in times:
        rows = np.flatnonzero((evo.t >= tj) & evo.valid)
        if not len(rows):
            continue
        rot = Rotation.from_rotvec(_random_unit(rng) * np.deg2rad(2.0))
        _left_multiply(values, rows, rot, values[rows[0], :3].copy(), _random_unit(rng) * jump_m)
        jumps[rows[0]] = True  # a change of frame: its first frame (see Injected)
    return Injected(_with_streams(rec, evo=evo.with_(values=values)), {"evo": jumps})


def evo_frozen(rec: Recording, rng: np.random.Generator) -> Injected:
    """Three windows (2 s each, at most 8 % of the part) in which EVO repeats its last pose,
    flagged valid (a tracker stuck on one keyframe); it then resumes in the same frame V, so
    the motion of the window shows up as one jump."""
    evo = rec.evo
    values, valid, frozen = _freeze(evo, _windows(evo.t, rng, 3,
                                                  min(2.0, 0.08 * _duration(rec))))
    return Injected(_with_streams(rec, evo=evo.with_(values=values, valid=valid)),
                    {"evo": frozen})


def evo_invalid_nan(rec: Recording, rng: np.random.Generator) -> Injected:
    """5 % of the frames (single frames) flagged invalid, holding NaN, inf, zero quaternions
    or 1e6 m garbage (invalid samples may hold anything: a method must not read them)."""
    evo = rec.evo
    bad = rng.random(len(evo)) < 0.05
    bad[1:] &= ~bad[:-1]  # isolated frames
    bad[0] = False
    values = evo.values.copy()
    n = int(bad.sum())
    kinds = rng.integers(0, 4, size=n)
    g = np.full((n, 7), 1e6)
    g[kinds == 0] = np.nan
    g[kinds == 1] = np.inf
    g[kinds == 2] = 0.0
    values[bad] = g
    return Injected(_with_streams(rec, evo=evo.with_(values=values, valid=evo.valid & ~bad)),
                    {"evo": bad})


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True in a boolean mask."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(int))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(),
                    strict=True))


# ----------------------------------------------------------------------------------------------
# the catalogue
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Fault:
    """One fault: ``inject(recording, rng)`` (an :class:`Injected`: the faulted recording and the
    samples it corrupted) for a recording fault, or ``stream_kind`` for a streaming fault (a bad
    sample that a Recording cannot hold). ``sensor`` is the faulty sensor (``mag``, ``evo`` or
    ``hall``, the array): :data:`SINGLE_SENSOR` names the healthy single sensor."""

    name: str
    sensor: str
    description: str
    inject: Callable[[Recording, np.random.Generator], Injected] | None = None
    stream_kind: str | None = None

    @property
    def streaming(self) -> bool:
        return self.stream_kind is not None

    def apply(self, rec: Recording, rng: np.random.Generator) -> Recording:
        """The faulted recording alone."""
        if self.inject is None:
            raise ConfigError(f"fault '{self.name}' is a streaming fault: see run_stream_fault")
        return self.inject(rec, rng).recording

    @property
    def healthy_method(self) -> str:
        return SINGLE_SENSOR[self.sensor]


def _doc(fn: Callable[..., Any]) -> str:
    """A function's docstring as one plain line (no reST markup)."""
    import re

    text = " ".join((fn.__doc__ or "").split())
    text = re.sub(r":\w+:`([^`]*)`", r"\1", text)
    return text.replace("``", "")


_RECORDING_FAULTS = (
    ("mag-stuck", "mag", mag_stuck),
    ("mag-stuck-noisy", "mag", mag_stuck_noisy),
    ("mag-frozen", "mag", mag_frozen),
    ("mag-clock-jump", "mag", mag_clock_jump),
    ("mag-outlier-bursts", "mag", mag_outlier_bursts),
    ("mag-axis-flips", "mag", mag_axis_flips),
    ("mag-outage", "mag", mag_outage),
    ("mag-invalid-nan", "mag", mag_invalid_nan),
    ("hall-dead-sensors", "hall", hall_dead_sensors),
    ("hall-noisy-sensor", "hall", hall_noisy_sensor),
    ("hall-saturated-sensor", "hall", hall_saturated_sensor),
    ("hall-nan-sensor", "hall", hall_nan_sensor),
    ("hall-gain-drift", "hall", hall_gain_drift),
    ("evo-loss-30s", "evo", evo_tracking_loss),
    ("evo-silent-jumps", "evo", evo_silent_jumps),
    ("evo-frozen", "evo", evo_frozen),
    ("evo-invalid-nan", "evo", evo_invalid_nan),
)

#: Streaming faults: (name, faulty sensor, kind, description).
STREAM_FAULTS = (
    ("stream-mag-zero-axis", "mag", "mag-zero-axis",
     "one valid magnetic sample whose axis is (0, 0, 0)"),
    ("stream-evo-zero-quat", "evo", "evo-zero-quat",
     "one valid EVO frame whose quaternion is (0, 0, 0, 0)"),
    ("stream-huge-position", "mag", "huge-position",
     "one valid magnetic sample at 1e6 m and one valid EVO frame at 1e6 m"),
    ("stream-malformed", "mag", "malformed",
     "a valid magnetic sample and a valid EVO frame of 3 values, and a NaN magnetic sample "
     "flagged valid"),
    ("stream-hall-nan-sensor", "hall", "hall-nan-sensor",
     "from 40 % of the part on, one sensor's reading NaN in every valid raw reading row, the "
     "row flagged valid (only the methods that read the readings)"),
)

FAULTS: dict[str, Fault] = {
    **{n: Fault(n, s, _doc(fn), inject=fn) for n, s, fn in _RECORDING_FAULTS},
    **{n: Fault(n, s, d, stream_kind=k) for n, s, k, d in STREAM_FAULTS},
}


def fault_names() -> list[str]:
    return list(FAULTS)


def parse_faults(names: Sequence[str] | None) -> list[Fault]:
    if names is None:
        return list(FAULTS.values())
    out = []
    for n in names:
        if n not in FAULTS:
            raise ConfigError(f"unknown fault '{n}'; known: {', '.join(FAULTS)}")
        out.append(FAULTS[n])
    if not out:
        raise ConfigError("no faults to inject")
    return out


def fault_rng(seed: int, fault: str, recording: str) -> np.random.Generator:
    """The generator of one fault on one recording: the same draws whatever else runs."""
    return np.random.default_rng([int(seed), zlib.crc32(fault.encode()),
                                  zlib.crc32(recording.encode())])


# ----------------------------------------------------------------------------------------------
# injection into a dataset's test parts
# ----------------------------------------------------------------------------------------------
def _splice(full: Stream, part: Stream, t_start: float, t_end: float) -> Stream:
    """``full`` with its samples in [t_start, t_end) replaced by ``part``'s in that range."""
    inside = (part.t >= t_start) & (part.t < t_end)
    pieces = [full.select(full.t < t_start), part.select(inside), full.select(full.t >= t_end)]
    return concat_streams([p for p in pieces if len(p)] or [part.select(inside)])


def inject_fault_pair(dataset: Dataset, split: str, fault: Fault, seed: int = 0
                      ) -> tuple[Dataset, Dataset]:
    """``dataset`` with ``fault`` applied to every test part of ``split`` (in place in the
    full recordings, so the harness slices the faulty part exactly where it took the clean one;
    training and validation parts are untouched; ground truth never changes), and the fault's
    attainable reference: each clean test part with the samples the fault corrupts (the same
    draws) flagged invalid (:func:`flagged`). The fault is drawn and injected once for both (an
    array fault re-runs the solver on every changed sample)."""
    if fault.inject is None:
        raise ConfigError(f"fault '{fault.name}' is a streaming fault: see run_stream_fault")
    sp = dataset.split(split)
    faulty, reference = dict(dataset.recordings), dict(dataset.recordings)
    for part in sp.test:
        clean = dataset.recordings[part.recording].slice_time(part.t_start, part.t_end)
        bad, corrupted = fault.inject(clean, fault_rng(seed, fault.name, part.recording))
        for recs, rec in ((faulty, bad), (reference, flagged(clean, corrupted))):
            full = recs[part.recording]  # a recording's earlier test parts already in it
            streams = {k: _splice(full.streams[k], rec.streams[k], part.t_start, part.t_end)
                       for k in full.streams}
            recs[part.recording] = dataclasses.replace(full, streams=streams)
    name = f"{dataset.name}+{fault.name}"
    return (Dataset(name, faulty, dataset.splits, dataset.attrs),
            Dataset(name + "+flagged", reference, dataset.splits, dataset.attrs))


def inject_faults(dataset: Dataset, split: str, fault: Fault, seed: int = 0, *,
                  flag: bool = False) -> Dataset:
    """The faulty dataset of :func:`inject_fault_pair`, or with ``flag=True`` its attainable
    reference."""
    return inject_fault_pair(dataset, split, fault, seed)[1 if flag else 0]


def _same_where_valid(a: Recording, b: Recording) -> bool:
    """Whether two recordings hand a method the same data: the same streams, timestamps and
    validity, and the same values wherever a sample is valid (invalid ones may hold anything)."""
    if a.streams.keys() != b.streams.keys():
        return False
    for k, sa in a.streams.items():
        sb = b.streams[k]
        if not (np.array_equal(sa.t, sb.t) and np.array_equal(sa.valid, sb.valid)
                and np.array_equal(sa.values[sa.valid], sb.values[sb.valid], equal_nan=True)):
            return False
    return True


def flags_only(faulted: Dataset, reference: Dataset, split: str) -> bool:
    """Whether a fault only flags samples invalid: its faulted test parts equal its flagged
    reference's wherever valid (:func:`inject_faults` with and without ``flag``), so the fault
    run is its own attainable reference."""
    names = {p.recording for p in faulted.split(split).test}
    return all(_same_where_valid(faulted[n], reference[n]) for n in sorted(names))


# ----------------------------------------------------------------------------------------------
# streaming faults
# ----------------------------------------------------------------------------------------------
def _bad_measurements(kind: str, measurements: list[Measurement], at: float
                      ) -> tuple[list[Measurement], list[Measurement], float]:
    """(with the bad sample(s), the reference without them, time of the first bad sample).

    A bad magnetic sample is *inserted* between two samples (the reference simply lacks it); a
    bad EVO frame *replaces* a frame's values (the reference pushes that frame as untracked,
    ``valid=False``: a frame without a sample)."""
    if kind == "hall-nan-sensor":
        return _hall_nan_rows(measurements, at)
    evo_idx = [i for i, m in enumerate(measurements) if m.stream == "evo" and m.valid]
    mag_idx = [i for i, m in enumerate(measurements) if m.stream == "mag" and m.valid]
    if not evo_idx or len(mag_idx) < 2:
        raise ConfigError("a streaming fault needs valid EVO frames and magnetic samples")
    n = len(measurements)
    k = min(range(n), key=lambda i: abs(i - at * n))
    ie = min(evo_idx, key=lambda i: abs(i - k))
    im = min((i for i in mag_idx if i + 1 < n), key=lambda i: abs(i - k))
    bad = list(measurements)
    ref = list(measurements)
    inserts: list[tuple[int, Measurement]] = []
    m0 = measurements[im]
    t_ins = float(m0.t) + 1e-4  # just after a real sample: a distinct timestamp
    v = np.array(m0.values, dtype=float)
    e = measurements[ie]
    if kind == "mag-zero-axis":
        z = v.copy()
        z[3:6] = 0.0
        inserts.append((im + 1, Measurement("mag", t_ins, z, True)))
    elif kind == "evo-zero-quat":
        z = np.array(e.values, dtype=float)
        z[3:7] = 0.0
        bad[ie] = Measurement("evo", e.t, z, True)
        ref[ie] = Measurement("evo", e.t, np.array(e.values), False)
    elif kind == "huge-position":
        z = v.copy()
        z[:3] = 1e6
        inserts.append((im + 1, Measurement("mag", t_ins, z, True)))
        ze = np.array(e.values, dtype=float)
        ze[:3] = 1e6
        bad[ie] = Measurement("evo", e.t, ze, True)
        ref[ie] = Measurement("evo", e.t, np.array(e.values), False)
    elif kind == "malformed":
        inserts.append((im + 1, Measurement("mag", t_ins, v[:3].copy(), True)))
        inserts.append((im + 1, Measurement("mag", t_ins + 1e-4, np.full(6, np.nan), True)))
        bad[ie] = Measurement("evo", e.t, np.array(e.values, dtype=float)[:3], True)
        ref[ie] = Measurement("evo", e.t, np.array(e.values), False)
    else:
        raise ConfigError(f"unknown streaming fault kind '{kind}'")
    times = [m.t for _, m in inserts] + ([float(e.t)] if bad[ie] is not measurements[ie]
                                         else [])
    for pos, m in sorted(inserts, key=lambda x: -x[0]):
        bad.insert(pos, m)
    t_first = float(min(times))
    return bad, ref, t_first


#: The sensor whose readings ``stream-hall-nan-sensor`` makes NaN (one in the array's middle).
_STREAM_NAN_SENSOR = 27


def _hall_nan_rows(measurements: list[Measurement], at: float
                   ) -> tuple[list[Measurement], list[Measurement], float]:
    """``stream-hall-nan-sensor``: from fraction ``at`` of the measurements on, every valid
    ``hall`` row holds NaN at one sensor and stays flagged valid (what a recording cannot
    hold); the reference is the measurements as they are."""
    n = len(measurements)
    bad = list(measurements)
    t_first = math.inf
    for i in range(int(at * n), n):
        m = measurements[i]
        if m.stream != "hall" or not m.valid:
            continue
        z = np.array(m.values, dtype=float).reshape(-1)
        if len(z) <= _STREAM_NAN_SENSOR:
            continue
        z[_STREAM_NAN_SENSOR] = np.nan
        bad[i] = Measurement("hall", m.t, z, True)
        t_first = min(t_first, float(m.t))
    if not math.isfinite(t_first):
        raise ConfigError("stream-hall-nan-sensor needs the raw readings ('hall') in the "
                          "measurements")
    return bad, list(measurements), t_first


def _skipped(stream: Any) -> int | None:
    for attr in ("skipped", "n_skipped"):
        v = getattr(stream, attr, None)
        if isinstance(v, int | np.integer):
            return int(v)
    c = getattr(stream, "counters", None)
    if isinstance(c, Mapping) and "skipped" in c:
        return int(c["skipped"])
    return None


def _run_stream(fuser: Any, rec: Recording, measurements: list[Measurement]
                ) -> tuple[list[tuple[float, np.ndarray, np.ndarray]], str | None, int | None]:
    """Push every measurement; ``(frame time, position, quaternion)`` per frame output, the
    exception (one line) if one was raised, the stream's skipped count."""
    test = rec.stripped()
    assert rec.gt is not None
    T0 = rec.gt.poses[0]
    kwargs: dict[str, Any] = {"initial_pose": T0}
    params = inspect.signature(fuser.stream).parameters
    if "recording" in params:
        kwargs["recording"] = test
    out: list[tuple[float, np.ndarray, np.ndarray]] = []
    try:
        stream = fuser.stream(**kwargs)
    except Exception as e:
        return out, f"stream: {type(e).__name__}: {e}".splitlines()[0], None
    try:
        for m in measurements:
            pose = stream.push(m)
            if pose is not None and m.stream == "evo":
                out.append((float(m.t), np.array(pose.translation, float),
                            np.array(pose.rotation.as_quat(), float)))
    except Exception as e:
        return out, f"{type(e).__name__}: {e}".splitlines()[0], _skipped(stream)
    return out, None, _skipped(stream)


def _stream_errors(out: list[tuple[float, np.ndarray, np.ndarray]], rec: Recording
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Translation (mm) and rotation (deg) errors of a stream's outputs against the gt."""
    assert rec.gt is not None
    if not out:
        return np.zeros(0), np.zeros(0)
    t = np.array([o[0] for o in out])
    idx = np.searchsorted(rec.gt.t, t)
    idx = np.clip(idx, 0, len(rec.gt.t) - 1)
    p = np.array([o[1] for o in out])
    q = np.array([o[2] for o in out])
    finite = np.isfinite(p).all(axis=1) & np.isfinite(q).all(axis=1)
    et = np.full(len(out), np.nan)
    er = np.full(len(out), np.nan)
    et[finite] = 1e3 * np.linalg.norm(p[finite] - rec.gt.positions_m[idx[finite]], axis=1)
    qn = q[finite] / np.linalg.norm(q[finite], axis=1, keepdims=True)
    er[finite] = np.degrees((Rotation.from_quat(qn).inv()
                             * rec.gt.rotations[idx[finite]]).magnitude())
    return et, er


def run_stream_fault(fuser: Any, fault: Fault, recordings: Sequence[Recording],
                     at: float = 0.4) -> dict[str, Any]:
    """A streaming fault on a fitted causal ``fuser``: each recording's measurements pushed once
    without and once with the bad sample(s). Returns RMSEs (mm, deg) of both runs, their ratio,
    the largest pose difference after the bad sample (mm), exceptions, non-finite outputs and
    the stream's skipped count."""
    from baselines.calibration import clock_for
    from baselines.calibration.types import Calibration
    from baselines.common import recording_measurements

    assert fault.stream_kind is not None
    et_bad, er_bad, et_ref, er_ref = [], [], [], []
    errors: dict[str, str] = {}
    n_nan = 0
    max_diff = 0.0
    skipped_total: int | None = 0
    for rec in recordings:
        calib = getattr(fuser, "calibration", None)
        test = rec.stripped()
        clock = clock_for(calib, test) if isinstance(calib, Calibration) else None
        if "hall" in getattr(fuser, "raw_streams", ()):  # the tight fusers: the readings too
            from baselines.tight import tight_measurements

            ms = tight_measurements(test, clock)
        else:
            ms = recording_measurements(test, clock)
        bad, ref, t_bad = _bad_measurements(fault.stream_kind, ms, at)
        out_ref, err_ref, _ = _run_stream(fuser, rec, ref)
        out_bad, err_bad, skipped = _run_stream(fuser, rec, bad)
        if err_ref is not None:
            errors[rec.name] = f"reference run: {err_ref}"
        if err_bad is not None:
            errors[rec.name] = err_bad
        if skipped is None or skipped_total is None:
            skipped_total = None
        else:
            skipped_total += skipped
        n_nan += sum(int((~np.isfinite(o[1])).sum() + (~np.isfinite(o[2])).sum())
                     for o in out_bad)
        if out_bad and out_ref and len(out_bad) == len(out_ref):
            after = [i for i, o in enumerate(out_ref) if o[0] >= t_bad]
            if after:
                d = [np.linalg.norm(out_bad[i][1] - out_ref[i][1]) for i in after]
                max_diff = max(max_diff, 1e3 * float(np.nanmax(d)) if np.isfinite(d).any()
                               else math.inf)
        for out, et_l, er_l in ((out_bad, et_bad, er_bad), (out_ref, et_ref, er_ref)):
            et, er = _stream_errors(out, rec)
            et_l.append(et)
            er_l.append(er)

    def rmse(xs: list[np.ndarray]) -> float:
        x = np.concatenate(xs) if xs else np.zeros(0)
        x = x[np.isfinite(x)]
        return float(np.sqrt(np.mean(x ** 2))) if len(x) else math.nan

    t_bad_rmse, t_ref_rmse = rmse(et_bad), rmse(et_ref)
    r_bad_rmse, r_ref_rmse = rmse(er_bad), rmse(er_ref)
    return {
        "status": "ok" if not errors else ("failed" if len(errors) == len(recordings)
                                           else "partial"),
        "translation_rmse_mm": t_bad_rmse, "rotation_rmse_deg": r_bad_rmse,
        "clean_translation_rmse_mm": t_ref_rmse, "clean_rotation_rmse_deg": r_ref_rmse,
        "translation_ratio": _ratio(t_bad_rmse, t_ref_rmse),
        "rotation_ratio": _ratio(r_bad_rmse, r_ref_rmse),
        "max_diff_after_mm": max_diff, "n_nan": n_nan, "n_exceptions": len(errors),
        "errors": errors, "skipped": skipped_total,
        "recordings": [r.name for r in recordings],
    }


def _ratio(a: float | None, b: float | None) -> float:
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or b <= 0:
        return math.nan
    return a / b


# ----------------------------------------------------------------------------------------------
# the benchmark
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class FaultResults:
    """Everything :func:`run_faults` measured (``to_dict`` is ``results.json``)."""

    dataset: Mapping[str, Any]
    split: str
    seed: int
    methods: tuple[str, ...]
    faults: tuple[Fault, ...]
    clean: Mapping[str, Mapping[str, Any]]  #: method -> clean scores
    cells: Mapping[str, Mapping[str, Mapping[str, Any]]]  #: fault -> method -> scores
    wall_time_s: float
    notes: tuple[str, ...] = ()

    def cell(self, fault: str, method: str) -> Mapping[str, Any]:
        return self.cells[fault][method]

    def to_dict(self) -> dict[str, Any]:
        from .scoring import json_clean

        d = json_clean({
            "format": FAULTS_FORMAT, "version": FAULTS_VERSION,
            "dataset": dict(self.dataset), "split": self.split, "seed": self.seed,
            "ratio_aim": RATIO_AIM, "reference_slack": REFERENCE_SLACK,
            "methods": list(self.methods),
            "faults": [{"name": f.name, "sensor": f.sensor, "streaming": f.streaming,
                        "healthy_method": f.healthy_method, "description": f.description}
                       for f in self.faults],
            "clean": {k: dict(v) for k, v in self.clean.items()},
            "cells": {f: {m: dict(c) for m, c in ms.items()} for f, ms in self.cells.items()},
            "wall_time_s": self.wall_time_s, "notes": list(self.notes),
        })
        d["summary"] = aim_counts(d)
        return d


def _method_scores(m: Any) -> dict[str, Any]:
    """One harness MethodResult as a fault-table cell (before the ratios)."""
    p = m.pooled
    n_nan = 0
    for est in m.estimates.values():
        n_nan += int((~np.isfinite(est.trajectory.positions_m)).sum())
        n_nan += int((~np.isfinite(est.trajectory.quats_xyzw)).sum())
    errors = dict(m.recording_errors)
    if m.status.value == "failed" and not errors and m.error:
        errors["*"] = m.error
    return {
        "status": m.status.value, "error": m.error, "group": m.group,
        "translation_rmse_mm": None if p is None else p.translation_mm.rmse,
        "rotation_rmse_deg": None if p is None or p.rotation_deg is None else p.rotation_deg.rmse,
        "direction_rmse_deg": None if p is None else p.direction_deg.rmse,
        "coverage": None if p is None else p.coverage,
        "n_nan": n_nan, "n_exceptions": len(errors), "errors": errors,
        "skipped": sum(int(e.info.get("skipped", 0) or 0) for e in m.estimates.values()
                       if isinstance(e.info, Mapping)),
    }


def _fused(group: str | None, name: str) -> bool:
    return name not in ("evo-only", "magnetic-only") and group != "single-sensor"


def attainable_aim(reference_ratio: float | None) -> float:
    """The ratio a method must stay within under a fault: :data:`RATIO_AIM` (1.5x its clean
    RMSE), or :data:`REFERENCE_SLACK` (10 %) above what a perfect detector attains (the fault's
    flagged reference, ``reference_ratio``: flagged / clean) when that is higher."""
    if reference_ratio is None or not math.isfinite(reference_ratio):
        return RATIO_AIM
    return max(RATIO_AIM, REFERENCE_SLACK * reference_ratio)


def _verdict(cell: dict[str, Any], healthy: float | None, fused: bool) -> dict[str, Any]:
    """Add ``fused``, ``checks``, ``attainable_aim``, ``passed`` (the aim: within the attainable
    aim, no NaN, no exception, not worse than the healthy single sensor) and ``passed_plain``
    (the same with the plain 1.5x in place of the attainable aim) to ``cell``."""
    ratio = cell.get("translation_ratio")
    t = cell.get("translation_rmse_mm")
    aim = attainable_aim(cell.get("reference_translation_ratio"))
    finite = ratio is not None and math.isfinite(ratio)
    checks = {
        "ratio_ok": finite and ratio <= RATIO_AIM,
        "attainable_ok": finite and ratio <= aim,
        "no_nan": cell.get("n_nan", 0) == 0,
        "no_exception": cell.get("n_exceptions", 0) == 0 and cell.get("status") == "ok",
    }
    if fused and healthy is not None and t is not None and math.isfinite(healthy):
        checks["beats_healthy_sensor"] = bool(t <= healthy)
    rest = all(ok for k, ok in checks.items() if k not in _RATIO_CHECKS)
    cell["fused"] = fused
    cell["attainable_aim"] = aim
    cell["checks"] = checks
    cell["passed"] = bool(checks["attainable_ok"] and rest)
    cell["passed_plain"] = bool(checks["ratio_ok"] and rest)
    return cell


def _fused_cell(c: Any) -> bool:
    """Whether a scored cell is a fused method's (the ones the aims count)."""
    return isinstance(c, Mapping) and bool(c.get("fused")) and "passed" in c


def aim_counts(d: Mapping[str, Any]) -> dict[str, int]:
    """Fused cells of ``results.json``'s content (streaming ones included) and how many miss
    the plain aim (``passed_plain``) and the attainable aim (``passed``)."""
    fused = [c for row in d["cells"].values() for c in row.values() if _fused_cell(c)]
    return {"fused_cells": len(fused),
            "miss_plain_aim": sum(1 for c in fused if c.get("passed_plain") is False),
            "miss_attainable_aim": sum(1 for c in fused if c.get("passed") is False)}


class Prefitted(Fuser):
    """A method fitted once (on the clean training part) and reused for every fault: the
    harness's ``fit`` is a no-op, ``estimate`` and ``stream`` are the fitted method's. Every
    fault then sees the very same fitted method, and the calibration runs once, not once per
    fault and worker."""

    def __init__(self, inner: Fuser) -> None:
        super().__init__(None)
        self.inner = inner
        self.name = inner.name
        self.causal = bool(getattr(inner, "causal", False))
        self.raw_streams = tuple(getattr(inner, "raw_streams", ()))
        self._fitted = True

    def _fit(self, train: list[Recording]) -> None:
        return None

    def _estimate(self, recording: Recording, initial_pose: Any) -> Any:
        return self.inner._estimate(recording, initial_pose)

    def stream(self, **kwargs: Any) -> Any:
        return self.inner.stream(**kwargs)

    @property
    def calibration(self) -> Any:
        return getattr(self.inner, "calibration", None)


def fit_method(name: str, dataset: Dataset, split: str,
               config: Mapping[str, Any] | None = None) -> Fuser:
    """A registry method (its options over the registered ones: ``config``) fitted on
    ``split``'s clean training part (validation part passed to a ``fit`` that accepts it), as
    the harness fits it."""
    from fusionlab.registry import make_method

    fuser = make_method(name, dict(config) if config else None)
    train = dataset.parts(split, "train")
    if "validation" in inspect.signature(fuser.fit).parameters:
        fuser.fit(train, validation=dataset.parts(split, "validation"))
    else:
        fuser.fit(train)
    return fuser


def raw_streams_read(fusers: Sequence[Any]) -> tuple[str, ...]:
    """The optional raw streams (``fusionlab.types.OPTIONAL_RAW_STREAMS``) that one of
    ``fusers`` reads (``Fuser.raw_streams``, as ``evaluation.harness`` reads it)."""
    read = {s for f in fusers for s in getattr(f, "raw_streams", ())}
    return tuple(s for s in OPTIONAL_RAW_STREAMS if s in read)


def without_streams(dataset: Dataset, drop: Sequence[str]) -> Dataset:
    """``dataset`` with the streams in ``drop`` removed from every recording."""
    if not drop:
        return dataset
    recs = {n: r.without_streams(drop) for n, r in dataset.recordings.items()}
    return Dataset(dataset.name, recs, dataset.splits, dataset.attrs)


def trimmed_to_test(dataset: Dataset, split: str, *, drop: Sequence[str] = ("hall",)) -> Dataset:
    """The test parts of ``split`` as a dataset of their own (same recording names and time
    ranges, so a fitted method finds its per-recording clocks; no training part), without the
    streams in ``drop`` (by default the raw Hall readings: :func:`run_faults` keeps them when a
    method of the run reads them or an array fault needs them)."""
    sp = dataset.split(split)
    recs: dict[str, Recording] = {}
    for part in sp.test:
        if part.recording in recs:
            raise ConfigError("a recording with two test parts cannot be trimmed")
        r = dataset[part.recording].slice_time(part.t_start, part.t_end)
        recs[r.name] = r.without_streams(drop)
    return Dataset(dataset.name, recs, {split: Split(split, (), (), sp.test, sp.description)},
                   dataset.attrs)


def run_faults(
    dataset: Dataset,
    methods: Sequence[str] | None = None,
    faults: Sequence[str] | None = None,
    split: str = "paper",
    *,
    seed: int = 0,
    workers: int | None = None,
    stream_recordings: int = 2,
    progress: ProgressFn = noop_progress,
    dataset_info: Mapping[str, Any] | None = None,
    configs: Mapping[str, Mapping[str, Any]] | None = None,
) -> FaultResults:
    """Run ``methods`` on ``split`` of ``dataset`` clean and under each fault; see the module
    docstring. ``stream_recordings``: how many test parts each streaming fault runs on;
    ``configs``: a classical method's options over its registered ones (a tuning trial's).

    Classical and single-sensor methods are fitted once on the clean training part
    (:class:`Prefitted`) and the harness then runs them on a dataset of the test parts alone
    (:func:`trimmed_to_test`), clean and with each fault; deep methods (registry group ``deep``) go
    through the harness by name on the full dataset (its checkpoint policy, training part
    clean)."""
    from fusionlab.registry import resolve

    from .harness import MethodEntry, compare

    t0 = time.perf_counter()
    methods = tuple(DEFAULT_METHODS if methods is None else methods)
    groups = {m: resolve(m)[0].group for m in methods}
    if len(set(methods)) != len(methods):
        raise ConfigError("a method is listed twice")
    chosen = parse_faults(faults)
    dataset.split(split)
    rec_faults = [f for f in chosen if not f.streaming]
    str_faults = [f for f in chosen if f.streaming]
    deep = [m for m in methods if groups[m] == "deep"]
    configs = dict(configs or {})
    if set(configs) - set(methods) or set(configs) & set(deep):
        raise ConfigError("configs: only for the classical methods run here")
    total = len(methods) - len(deep) + 1 + 2 * len(rec_faults) + len(str_faults)
    step = 0
    notes: list[str] = []
    fitted: dict[str, Fuser] = {}
    for name in methods:
        if name in deep:
            continue
        progress(step, total, f"fit {name} on the clean training part")
        try:
            fitted[name] = fit_method(name, dataset, split, configs.get(name))
        except Exception as e:  # the harness reports it as failed below
            notes.append(f"{name} could not be fitted: {type(e).__name__}: {e}".splitlines()[0])
        step += 1
    # the raw readings: kept where a method reads them (the tight fusers) or an array fault
    # corrupts them (then dropped after the injection unless a method reads them: memory)
    read = raw_streams_read(list(fitted.values()))
    needed = {"hall"} if any(f.sensor == "hall" for f in rec_faults) else set()
    drop = tuple(s for s in OPTIONAL_RAW_STREAMS if s not in read and s not in needed)
    after = tuple(s for s in OPTIONAL_RAW_STREAMS if s not in read and s in needed)
    base = trimmed_to_test(dataset, split, drop=drop) if not deep else dataset

    def entries() -> list[Any]:
        out: list[Any] = []
        for name in methods:
            if name in fitted:
                out.append(MethodEntry.from_fuser(Prefitted(fitted[name]), name,
                                                  group=groups[name]))
            else:
                out.append(name)
        return out

    def run(ds: Dataset, label: str) -> dict[str, dict[str, Any]]:
        def sub(done: int, n: int, what: str) -> None:
            progress(step, total, f"{label}: {what} ({done}/{n})")

        res = compare(ds, entries(), split, workers=workers, progress=sub)
        return {m.name: _method_scores(m) for m in res.methods}

    progress(step, total, "clean")
    clean = run(without_streams(base, after) if not deep else base, "clean")
    step += 1
    cells: dict[str, dict[str, dict[str, Any]]] = {}
    for f in rec_faults:
        progress(step, total, f.name)
        faulted, reference = inject_fault_pair(base, split, f, seed)
        if not deep:
            faulted, reference = without_streams(faulted, after), without_streams(reference,
                                                                                   after)
        scores = run(faulted, f.name)
        step += 1
        if flags_only(faulted, reference, split):
            ref_kind, ref_scores = "self", scores
        else:
            progress(step, total, f"{f.name} flagged")
            ref_kind, ref_scores = "flagged", run(reference, f"{f.name} flagged")
        step += 1
        healthy = scores.get(f.healthy_method, {}).get("translation_rmse_mm")
        row = {}
        for name, cell in scores.items():
            c = clean.get(name, {})
            r = ref_scores.get(name, {})
            cell["clean_translation_rmse_mm"] = c.get("translation_rmse_mm")
            cell["clean_rotation_rmse_deg"] = c.get("rotation_rmse_deg")
            cell["translation_ratio"] = _ratio(cell["translation_rmse_mm"],
                                               c.get("translation_rmse_mm"))
            cell["rotation_ratio"] = _ratio(cell["rotation_rmse_deg"],
                                            c.get("rotation_rmse_deg"))
            cell["reference"] = ref_kind
            cell["reference_status"] = r.get("status")
            cell["reference_translation_rmse_mm"] = r.get("translation_rmse_mm")
            cell["reference_coverage"] = r.get("coverage")
            cell["reference_translation_ratio"] = _ratio(r.get("translation_rmse_mm"),
                                                         c.get("translation_rmse_mm"))
            cell["detection_gap"] = _ratio(cell["translation_ratio"],
                                           cell["reference_translation_ratio"])
            cell["healthy_method"] = f.healthy_method
            cell["healthy_translation_rmse_mm"] = healthy
            row[name] = _verdict(cell, healthy, _fused(groups.get(name), name))
        cells[f.name] = row
    if str_faults:
        test = dataset.parts(split, "test")[:max(1, int(stream_recordings))]
        for f in str_faults:
            row = {}
            for name in methods:
                fuser = fitted.get(name)
                if name in deep:
                    row[name] = {"status": "n/a", "note": "deep methods: not run here"}
                elif fuser is None:
                    row[name] = {"status": "unavailable"}
                elif not getattr(fuser, "causal", False):
                    row[name] = {"status": "n/a", "note": "no streaming form"}
                elif f.sensor == "hall" and "hall" not in fuser.raw_streams:
                    row[name] = {"status": "n/a", "note": "does not read the raw readings"}
                else:
                    progress(step, total, f"{f.name}: {name}")
                    row[name] = _verdict(run_stream_fault(fuser, f, test), None,
                                         _fused(groups.get(name), name))
            cells[f.name] = row
            step += 1
    progress(total, total, "done")
    info = dict(dataset_info or {})
    info.setdefault("name", dataset.name)
    info.setdefault("fingerprint", dataset.fingerprint())
    return FaultResults(info, split, seed, methods, tuple(chosen), clean, cells,
                        time.perf_counter() - t0, tuple(notes))


# ----------------------------------------------------------------------------------------------
# the report
# ----------------------------------------------------------------------------------------------
def _f(x: Any, spec: str = ".3g") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return format(x, spec)


def _ratio_cell(c: Mapping[str, Any], fused: bool) -> str:
    """A ratio-table cell: ``1.67x``, NaN / exception / status notes, **bold** where a fused
    method misses the attainable aim, a dagger where it misses the plain 1.5x."""
    text = f"{_f(c.get('translation_ratio'), '.2f')}x"
    extra = []
    if c.get("n_nan"):
        extra.append(f"{c['n_nan']} NaN")
    if c.get("n_exceptions"):
        extra.append(f"{c['n_exceptions']} exc")
    if c.get("status") not in ("ok", None):
        extra.append(c["status"])
    if extra:
        text += " (" + ", ".join(extra) + ")"
    if fused and c.get("passed") is False:
        text = f"**{text}**"
    if fused and c.get("passed_plain") is False:
        text += " †"
    return text


def _miss_line(fault: str, m: str, c: Mapping[str, Any], plain: bool) -> str:
    skip = "attainable_ok" if plain else "ratio_ok"
    why = [k for k, ok in c.get("checks", {}).items() if not ok and k != skip]
    return (f"- {fault} / {m}: {', '.join(why)} (ratio {_f(c.get('translation_ratio'), '.2f')}"
            f", reference {_f(c.get('reference_translation_ratio'), '.2f')}, gap "
            f"{_f(c.get('detection_gap'), '.2f')}, attainable aim "
            f"{_f(c.get('attainable_aim'), '.2f')}; T {_f(c.get('translation_rmse_mm'))} mm, "
            f"healthy sensor {_f(c.get('healthy_translation_rmse_mm'))} mm)")


def render_markdown(d: Mapping[str, Any], figure: str | None = "faults.png",
                    command: str = "fusionlab faults") -> str:
    """The report's text from ``results.json``'s content."""
    methods = d["methods"]
    aim, slack = d["ratio_aim"], d.get("reference_slack", REFERENCE_SLACK)
    counts = aim_counts(d)
    lines = [
        "# Fault-injection benchmark",
        "",
        f"Dataset `{d['dataset'].get('name')}` (fingerprint `{d['dataset'].get('fingerprint')}`"
        f"), split `{d['split']}`, seed {d['seed']}; written by `{command}` in "
        f"{_f(d['wall_time_s'], '.0f')} s.",
        "",
        "Each fault is injected into the split's **test parts only**; every method is fitted on "
        "the clean training part. Per method and fault:",
        "",
        "- **ratio**: translational RMSE under the fault / the same method on clean data (valid "
        "frames);",
        "- **reference ratio** (the attainable reference): the same method on the clean test "
        "parts with exactly the samples the fault corrupted *flagged invalid* (a perfect "
        "detector: the injector knows which samples it corrupted or froze; for a change of "
        "frame or clock, the first sample under the new offset), / clean. A fault that only "
        "flags samples invalid (outage, invalid NaN) is its own reference (`self`);",
        "- **detection gap**: ratio / reference ratio; 1.00 means the method does as well as a "
        "perfect detector.",
        "",
        "A fused method's aim, counted both ways: the **plain aim**, ratio <= "
        f"{_f(aim, 'g')}; the **attainable aim**, ratio <= max({_f(aim, 'g')}, {_f(slack, 'g')}"
        f" x reference ratio): within {_f(aim, 'g')}x of clean, or within "
        f"{_f(100 * (slack - 1), '.0f')} % of what a perfect detector attains where that is "
        f"above {_f(aim, 'g')}x. Both also ask: not worse than the healthy single sensor, no "
        "NaN, no exception. In the ratio table **bold** marks a miss of the attainable aim and "
        f"† a miss of the plain {_f(aim, 'g')}x. Streaming faults (`stream-*`) run the causal "
        "methods' streaming forms on the first test parts, with and without the bad sample "
        "(no reference: the aim there is the plain one).",
        "",
        "## Aims",
        "",
        "| aim | fused cells missing it |",
        "|---|---|",
        f"| plain: ratio <= {_f(aim, 'g')} | {counts['miss_plain_aim']} of "
        f"{counts['fused_cells']} |",
        f"| attainable: ratio <= max({_f(aim, 'g')}, {_f(slack, 'g')} x reference ratio) | "
        f"{counts['miss_attainable_aim']} of {counts['fused_cells']} |",
        "",
        "## Clean",
        "",
        "| method | T RMSE mm | R RMSE deg | coverage |",
        "|---|---|---|---|",
    ]
    for m in methods:
        c = d["clean"].get(m, {})
        lines.append(f"| {m} | {_f(c.get('translation_rmse_mm'))} | "
                     f"{_f(c.get('rotation_rmse_deg'))} | "
                     f"{_f(100 * c['coverage'], '.1f') + ' %' if c.get('coverage') else '–'} |")
    lines += ["", "## Translation RMSE ratio (fault / clean)", "",
              "| fault | healthy sensor (T mm) | " + " | ".join(methods) +
              f" | fused misses ({_f(aim, 'g')}x / attainable) |",
              "|---|---|" + "---|" * (len(methods) + 1)]
    for f in d["faults"]:
        row = d["cells"].get(f["name"], {})
        healthy = "–"
        if not f["streaming"]:
            h = next((c.get("healthy_translation_rmse_mm") for c in row.values()
                      if isinstance(c, Mapping) and "healthy_translation_rmse_mm" in c), None)
            healthy = f"{f['healthy_method']} ({_f(h)})"
        cells = []
        for m in methods:
            c = row.get(m, {})
            if c.get("status") in ("n/a", "unavailable"):
                cells.append(c["status"])
                continue
            cells.append(_ratio_cell(c, _fused_cell(c)))
        fused = [c for m, c in row.items() if _fused_cell(c)]
        n_plain = sum(1 for c in fused if c.get("passed_plain") is False)
        n_att = sum(1 for c in fused if c.get("passed") is False)
        lines.append(f"| {f['name']} | {healthy} | " + " | ".join(cells) +
                     f" | {n_plain} / {n_att} |")
    rec_rows = [f for f in d["faults"] if not f["streaming"]]
    lines += ["", "## Attainable reference (flagged / clean) and detection gap", "",
              "Reference ratio per method, then the detection gap (ratio / reference ratio) in "
              "parentheses and the reference run's coverage in brackets where below 99.5 %; the "
              "reference column says whether the fault run is its own reference (`self`) or a "
              "run on the flagged copy (`flagged`).", "",
              "| fault | reference | " + " | ".join(methods) + " |",
              "|---|---|" + "---|" * len(methods)]
    for f in rec_rows:
        row = d["cells"].get(f["name"], {})
        kind = next((c.get("reference") for c in row.values()
                     if isinstance(c, Mapping) and c.get("reference")), "–")
        cells = []
        for m in methods:
            c = row.get(m, {})
            text = (f"{_f(c.get('reference_translation_ratio'), '.2f')}x "
                    f"({_f(c.get('detection_gap'), '.2f')})")
            cov = c.get("reference_coverage")
            if cov is not None and cov < 0.995:
                text += f" [{100 * cov:.0f} %]"
            if _fused_cell(c) and c.get("passed") is False:
                text = f"**{text}**"
            cells.append(text)
        lines.append(f"| {f['name']} | {kind} | " + " | ".join(cells) + " |")
    lines += ["", "## Translation RMSE (mm) under each fault", "",
              "| fault | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for f in d["faults"]:
        row = d["cells"].get(f["name"], {})
        cells = []
        for m in methods:
            c = row.get(m, {})
            t = c.get("translation_rmse_mm")
            cov = c.get("coverage")
            text = _f(t)
            if cov is not None and cov < 0.995:
                text += f" ({100 * cov:.0f} %)"
            cells.append(text)
        lines.append(f"| {f['name']} | " + " | ".join(cells) + " |")
    lines += ["", "Coverage (valid frames) in parentheses where below 99.5 %.", "",
              "## Rotation RMSE ratio (fault / clean)", "",
              "| fault | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for f in d["faults"]:
        row = d["cells"].get(f["name"], {})
        lines.append(f"| {f['name']} | " + " | ".join(
            _f(row.get(m, {}).get("rotation_ratio"), ".2f") for m in methods) + " |")
    stream_rows = [f for f in d["faults"] if f["streaming"]]
    if stream_rows:
        lines += ["", "## Streaming faults", "",
                  "| fault | method | exceptions | skipped | max pose change after (mm) | "
                  "T ratio |", "|---|---|---|---|---|---|"]
        for f in stream_rows:
            for m, c in d["cells"].get(f["name"], {}).items():
                if c.get("status") in ("n/a", "unavailable"):
                    continue
                err = "; ".join(f"{k}: {v}" for k, v in (c.get("errors") or {}).items())
                lines.append(f"| {f['name']} | {m} | {c.get('n_exceptions')}"
                             f"{' (' + err + ')' if err else ''} | {_f(c.get('skipped'))} | "
                             f"{_f(c.get('max_diff_after_mm'), '.2g')} | "
                             f"{_f(c.get('translation_ratio'), '.3f')} |")
    attainable, plain = [], []
    for f in d["faults"]:
        for m, c in d["cells"].get(f["name"], {}).items():
            if not _fused_cell(c):
                continue
            if c.get("passed") is False:
                attainable.append(_miss_line(f["name"], m, c, plain=False))
            if c.get("passed_plain") is False:
                plain.append(_miss_line(f["name"], m, c, plain=True))
    lines += ["", "## Misses", "", "### The attainable aim", ""]
    lines += attainable or ["None: every fused method met the attainable aim under every "
                            "fault."]
    lines += ["", f"### The plain {_f(aim, 'g')}x aim", ""]
    lines += plain or [f"None: every fused method met the plain {_f(aim, 'g')}x aim under "
                       "every fault."]
    lines += ["", "## Faults", ""]
    for f in d["faults"]:
        lines.append(f"- **{f['name']}** ({f['sensor']}): {f['description']}")
    if d.get("notes"):
        lines += ["", "## Notes", ""] + [f"- {n}" for n in d["notes"]]
    if figure:
        lines += ["", f"![translation RMSE ratio per method and fault]({figure})"]
    return "\n".join(lines) + "\n"


def plot_faults(d: Mapping[str, Any], path: Path) -> None:
    """Grouped bars: translation RMSE ratio per fault (x) and method (bars), log scale, a line
    at the plain aim (1.5x); a black dash on each bar marks the fault's attainable reference
    (the method on the flagged copy / clean: a perfect detector)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    faults = [f["name"] for f in d["faults"]]
    methods = d["methods"]
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(max(8.0, 0.9 * len(faults) + 2), 4.8))
    x = np.arange(len(faults))
    def values(m: str, key: str) -> list[float]:
        out = []
        for f in faults:
            r = d["cells"].get(f, {}).get(m, {}).get(key)
            out.append(np.nan if r is None else float(r))
        return out

    for j, m in enumerate(methods):
        xs = x + (j - (len(methods) - 1) / 2) * width
        ax.bar(xs, values(m, "translation_ratio"), width, label=m)
        ax.hlines(values(m, "reference_translation_ratio"), xs - width / 2, xs + width / 2,
                  colors="k", lw=1.6, zorder=3,
                  label="flagged reference (perfect detector)" if j == 0 else None)
    ax.axhline(d["ratio_aim"], color="k", ls="--", lw=1, label=f"{d['ratio_aim']}x plain aim")
    ax.axhline(1.0, color="0.6", lw=0.8)
    ax.set_yscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels(faults, rotation=35, ha="right", fontsize=8)
    ax.set_ylabel("translation RMSE, fault / clean")
    ax.set_title(f"Fault injection: {d['dataset'].get('name')} ({d['split']})")
    ax.legend(fontsize=7, ncol=min(4, len(methods) + 1))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _check_target(out: Path) -> None:
    if not os.path.lexists(out):
        return
    res = out / "results.json"
    try:
        ok = out.is_dir() and json.loads(res.read_text()).get("format") == FAULTS_FORMAT
    except (OSError, ValueError, AttributeError):
        ok = False
    if not ok:
        raise ConfigError(f"'{out}' exists and is not a fault report (no results.json of format "
                          f"{FAULTS_FORMAT}); choose another --out, or remove it yourself")


def check_fault_target(out: str | os.PathLike[str]) -> None:
    """Raise the ConfigError :func:`write_fault_report` would raise, before a long run."""
    _check_target(Path(out))


def write_fault_report(results: FaultResults, out_dir: str | os.PathLike[str], *,
                       figure: bool = True, command: str = "fusionlab faults") -> Path:
    """Write ``results.json``, ``report.md`` and ``faults.png`` into ``out_dir`` atomically
    (a temporary folder beside it, renamed into place); an existing ``out_dir`` must be a
    previous fault report. Returns the path of ``report.md``."""
    from fusionlab.io.atomic import publish_directory

    out = Path(out_dir)
    _check_target(out)
    d = results.to_dict()
    with publish_directory(out, kind="faults", force=True,
                           legacy_formats={FAULTS_FORMAT: "faults"}) as tmp:
        (tmp / "results.json").write_text(json.dumps(d, indent=1, allow_nan=False) + "\n")
        if figure:
            plot_faults(d, tmp / "faults.png")
        (tmp / "report.md").write_text(render_markdown(d, "faults.png" if figure else None,
                                                       command))
    return out / "report.md"

