"""Recordings in, a dataset out: what ``fusionlab import`` does (docs/own-recordings.md).

:func:`import_recordings` reads a manifest (:mod:`fusionlab.io.manifest`) and every file it
names, and builds the :class:`~fusionlab.types.Dataset` that ``fusionlab compare --dataset``
runs on, with the streams of docs/conventions.md ("Streams of a recording"):

- ``evo``: the EVO poses (TUM or CSV) of C in EVO's own frame V, at the camera frames (the EVO
  file's timestamps, or a frame list beside a TUM file: a frame without a pose is a tracking
  loss, invalid and NaN; in a CSV a row with empty pose fields is one);
- ``mag`` (and ``mag_quality`` when the file has the solver's diagnostics): the 5-DoF magnetic
  localization in S, from a CSV, or solved here from raw Hall readings with the project's own
  solver (:func:`fusionlab.sim.mag_solver.solve_batch`) and the array's geometry, the readings
  then kept as the ``hall`` stream;
- ``gt``: B in W at the camera frames, from TUM, EndoSLAM CSV or a motion-capture CSV, taken as
  it is where its timestamps are the frames' and interpolated onto them otherwise (linear in
  position, slerp in rotation) across gaps of at most ``max_gap_s``.

Every stream keeps its own clock: the magnetic timestamps are the magnetic system's, and no
synchronization is assumed (the classical methods fit the clock from the training part). Units
are converted to SI. Bad input is a :class:`~fusionlab.errors.FusionlabError` of one line that
names the file (data files by line), the recording and the stream; nothing is written here.
Checks beyond the data model: rates against the timestamps (a time unit mistaken is a rate off
by 1000), the magnetic stream overlapping the camera frames, the ground truth covering them,
and (``unit_checks``) magnitudes that betray a length or field unit mistaken.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ConfigError, FusionlabError, ValidationError
from ..progress import ProgressFn, noop_progress
from ..types import (
    EVO_COLUMNS,
    MAG_COLUMNS,
    MAG_QUALITY_COLUMNS,
    Dataset,
    Recording,
    RecordingMeta,
    Split,
    SplitPart,
    Stream,
    Trajectory,
)
from .endoslam import read_endoslam_csv
from .manifest import (
    COLUMN_ROLES,
    FIELD_UNITS,
    LENGTH_UNITS,
    TIME_UNITS,
    Manifest,
    RecordingSpec,
    SplitSpec,
    StreamFile,
    read_manifest,
)
from .poses import QUAT_NORM_TOL, DuplicatePolicy, build_rows
from .tables import Table, check_increasing, plain_copy, read_frame_list, read_table
from .tum import read_tum

__all__ = ["ImportResult", "import_recordings", "check_import_target", "SAME_TIME_S",
           "MIN_FRAMES"]

#: Timestamps closer than this (s) are the same instant (a pose at a camera frame).
SAME_TIME_S = 1e-6
#: The fewest camera frames a recording may have.
MIN_FRAMES = 10
#: Plausible stream rates (Hz): outside, the time unit is taken to be mistaken.
_RATE_RANGE = {"evo": (0.5, 1000.0), "mag": (0.5, 20000.0), "hall": (0.5, 20000.0)}
#: A stated rate may differ from the timestamps' median rate by this factor at most.
_RATE_SLACK = 1.25
#: The magnetic stream must overlap this fraction of the camera frames' time span.
_MIN_OVERLAP = 0.5
#: Unit checks: the median distance of the magnet from the array (m) lies in this range ...
_MAG_RANGE_M = (3e-3, 1.0)
#: ... the median |B| of the Hall readings (T) in this one, the sensor pitch (m) in this one ...
_FIELD_RANGE_T = (1e-9, 5e-2)
_PITCH_RANGE_M = (1e-3, 0.2)
#: ... and the motion extents of two streams differ by less than these factors (warn, refuse).
_EXTENT_WARN, _EXTENT_REFUSE = 4.0, 30.0
_EXTENT_FLOOR_M = 1e-3
_OFF = "(unit_checks = false in the manifest turns this check off)"

PathLike = str | os.PathLike[str]


@dataclass(frozen=True, eq=False)
class ImportResult:
    """The dataset, and what the import noted (warnings and defaults taken, one line each)."""

    dataset: Dataset
    notes: tuple[str, ...]
    manifest: Manifest
    wall_time_s: float


def import_recordings(manifest: PathLike | Manifest, *,
                      progress: ProgressFn = noop_progress) -> ImportResult:
    """Build the dataset a manifest describes (see the module docstring); writes nothing."""
    t0 = time.perf_counter()
    m = manifest if isinstance(manifest, Manifest) else read_manifest(manifest)
    notes: list[str] = []
    recordings: dict[str, Recording] = {}
    total = len(m.recordings)
    progress(0, total, "recordings")
    for i, spec in enumerate(m.recordings):
        recordings[spec.name] = _Importer(spec, m.unit_checks, notes).recording()
        progress(i + 1, total, spec.name)
    splits = {s.name: _split(s, recordings) for s in m.splits}
    if m.default_split:
        notes.append("the manifest names no split: split 'paper' by time (the last third of "
                     "each recording tests, the last tenth before it validates)")
    attrs = {"source": "fusionlab import", "manifest": m.path.name}
    if m.description:
        attrs["description"] = m.description
    try:
        dataset = Dataset(m.name, recordings, splits, attrs)
    except FusionlabError as e:
        raise e.located(file=str(m.path)) from None
    return ImportResult(dataset, tuple(notes), m, time.perf_counter() - t0)


def check_import_target(out: PathLike, manifest: Manifest, *, force: bool) -> None:
    """Refuse an ``out`` that exists (without ``force``), is one of the manifest's input files
    (even with ``force``), is a directory or another non-regular file, or lies in a folder
    that does not exist: a :class:`~fusionlab.errors.ConfigError` naming ``out``, before any
    data file is read."""
    from .hdf5 import check_output_path

    target = Path(out)
    if target.exists():
        for p in manifest.inputs():
            if p.exists() and os.path.samefile(p, target):
                raise ConfigError("is one of the manifest's input files; refusing to replace "
                                  "it", file=str(out))
        if target.is_file() and not force:
            raise ConfigError("exists; give --force to replace it", file=str(out))
    check_output_path(target)


# ------------------------------------------------------------------------------------------------
# one recording
# ------------------------------------------------------------------------------------------------


def _median_rate(t: np.ndarray) -> float:
    return float(1.0 / np.median(np.diff(t))) if len(t) > 1 else math.nan


def _closest_unit(value: float, target: float, units: Mapping[str, float], declared: str,
                  ) -> str | None:
    """The unit that brings ``value`` (read in ``declared``) nearest ``target`` on a log scale,
    when it is not ``declared``."""
    if not (value > 0 and math.isfinite(value)):
        return None
    best = min(units, key=lambda u: abs(math.log(value * units[declared] / units[u] / target)))
    return None if best == declared else best


class _Importer:
    """Reads one recording's files (``spec``), checks them against each other, builds it."""

    def __init__(self, spec: RecordingSpec, unit_checks: bool, notes: list[str]) -> None:
        self.spec = spec
        self.rec = spec.name
        self.unit_checks = unit_checks
        self.notes = notes

    # -- errors ------------------------------------------------------------------------------

    def fail(self, sf: StreamFile, what: str, cls: type[FusionlabError] = ValidationError
             ) -> FusionlabError:
        return cls(what, file=str(sf.file), recording=self.rec, stream=sf.stream)

    def read(self, sf: StreamFile, fn: Callable[[], object]) -> object:
        try:
            return fn()
        except FusionlabError as e:
            raise e.located(recording=self.rec, stream=sf.stream) from None

    # -- the recording -----------------------------------------------------------------------

    def recording(self) -> Recording:
        spec = self.spec
        evo = self.evo(spec.evo)
        streams = {"evo": evo}
        mag = self.mag(spec.mag) if spec.mag is not None else None
        if spec.hall is not None:
            hall_streams = self.hall(spec.hall, mag)
            streams.update(hall_streams)
        else:
            assert mag is not None
            streams.update(mag)
        self.check_overlap(streams["mag"], evo, spec.mag or spec.hall)
        gt = self.gt(spec.gt, evo)
        if self.unit_checks:
            self.check_extents(streams["mag"], evo, gt)
        meta = RecordingMeta(stomach=spec.stomach, camera=spec.camera,
                             trajectory_kind=spec.kind, camera_rate_hz=evo.rate_hz, seed=None,
                             source="import")
        try:
            return Recording(self.rec, streams, gt=gt, meta=meta)
        except FusionlabError as e:
            raise e.located(file=str(spec.evo.file)) from None

    def rate(self, sf: StreamFile, t: np.ndarray) -> float:
        """The stream's rate: the stated one, checked against the timestamps, else theirs."""
        measured = _median_rate(t)
        lo, hi = _RATE_RANGE[sf.stream]
        if sf.rate_hz is not None:
            if not 1 / _RATE_SLACK <= sf.rate_hz / measured <= _RATE_SLACK:
                u = _closest_unit(1 / measured, 1 / sf.rate_hz, TIME_UNITS, sf.time_unit)
                hint = f": time_unit '{u}' rather than '{sf.time_unit}'?" if u else ""
                raise self.fail(sf, f"rate_hz is {sf.rate_hz:g} but the timestamps step by a "
                                f"median {1 / measured:.6g} s ({measured:.6g} Hz){hint}",
                                ConfigError)
            return float(sf.rate_hz)
        if not lo <= measured <= hi:
            u = _closest_unit(1 / measured, 1 / math.sqrt(lo * hi) if sf.stream == "evo"
                              else 0.02, TIME_UNITS, sf.time_unit)
            hint = f": time_unit '{u}' rather than '{sf.time_unit}'?" if u else ""
            raise self.fail(sf, f"the timestamps step by a median {1 / measured:.6g} s "
                            f"({measured:.6g} Hz, outside {lo:g}-{hi:g} Hz){hint}", ConfigError)
        return float(f"{measured:.6g}")

    # -- EVO ---------------------------------------------------------------------------------

    def evo(self, sf: StreamFile) -> Stream:
        if sf.format == "tum":
            traj = self.read(sf, lambda: _read_tum(sf.file))
            assert isinstance(traj, Trajectory)
            t = sf.times(traj.t)
            values = np.c_[traj.positions_m / sf.per_si, traj.quats_xyzw]
            valid = np.ones(len(t), dtype=bool)
            if sf.frames is not None:
                t, values, valid = self.onto_frames(sf, t, values)
        else:
            table = self.read(sf, lambda: read_table(sf.file, COLUMN_ROLES[("evo", "csv")][:8],
                                                     optional=("valid",), names=sf.columns))
            assert isinstance(table, Table)
            t = self.times(sf, table)
            pose = table.values[:, 1:8].copy()
            valid = self.valid_rows(sf, table, pose, "pose", 7)
            pose[valid, :3] /= sf.per_si
            pose[valid, 3:] = self.unit_rows(sf, table, pose[valid, 3:], valid, "quaternion")
            values = pose
        if len(t) < MIN_FRAMES:
            raise self.fail(sf, f"{len(t)} camera frames: a recording needs at least "
                            f"{MIN_FRAMES}")
        if not valid.any():
            raise self.fail(sf, "no camera frame has a pose")
        rate = self.rate(sf, t)
        return self.stream(sf, lambda: Stream("evo", t, values, valid, frame="V", units="m",
                                              rate_hz=rate, dof=6, columns=EVO_COLUMNS))

    def onto_frames(self, sf: StreamFile, t: np.ndarray, values: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Poses placed at the frames of the frame list; frames without one are invalid."""
        assert sf.frames is not None
        frames = self.read(sf, lambda: read_frame_list(sf.frames))
        assert isinstance(frames, Table)
        t_frames = sf.times(frames.column("t"))
        k = np.clip(np.searchsorted(t_frames, t), 1, len(t_frames) - 1)
        k = np.where(np.abs(t_frames[k - 1] - t) <= np.abs(t_frames[k] - t), k - 1, k)
        off = np.abs(t_frames[k] - t)
        bad = off > SAME_TIME_S
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise self.fail(sf, f"pose {i} at {float(t[i])!r} s is at no frame of "
                            f"'{sf.frames}' (the nearest is {float(off[i]):.6g} s away)")
        out = np.full((len(t_frames), 7), np.nan)
        out[k] = values
        valid = np.zeros(len(t_frames), dtype=bool)
        valid[k] = True
        return t_frames, out, valid

    # -- shared row checks -------------------------------------------------------------------

    def times(self, sf: StreamFile, table: Table) -> np.ndarray:
        t_file = table.column("t")
        self.read(sf, lambda: check_increasing(t_file, table.where, table.file))
        return sf.times(t_file)

    def valid_rows(self, sf: StreamFile, table: Table, values: np.ndarray, what: str,
                   width: int) -> np.ndarray:
        """Which rows hold a sample. With a ``valid`` column (0 or 1), its rows of 1 must have
        every field; without, a row with every field empty (or NaN) is a lost sample and one
        with only some empty an error. The values of the other rows become NaN."""
        empty = np.isnan(values)
        if "valid" in table.columns:
            v = table.column("valid")
            bad = ~np.isin(v, (0.0, 1.0))
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise self.fail(sf, f"{table.where(i)}: valid must be 0 or 1, got "
                                f"{float(v[i])!r}")
            valid = v == 1
            wrong = valid & empty.any(axis=1)
            if wrong.any():
                i = int(np.flatnonzero(wrong)[0])
                raise self.fail(sf, f"{table.where(i)}: valid is 1 but the {what} has empty or "
                                "NaN fields")
        else:
            valid = ~empty.all(axis=1)
            partial = empty.any(axis=1) & valid
            if partial.any():
                i = int(np.flatnonzero(partial)[0])
                raise self.fail(sf, f"{table.where(i)}: the {what} has empty or NaN fields (a "
                                f"lost sample leaves all {width} empty)")
        values[~valid] = np.nan
        return valid

    def unit_rows(self, sf: StreamFile, table: Table, vecs: np.ndarray, valid: np.ndarray,
                  what: str) -> np.ndarray:
        """Unit vectors (quaternions, axes) within QUAT_NORM_TOL of norm 1, normalised."""
        norm = np.linalg.norm(vecs, axis=1)
        off = np.abs(norm - 1.0)
        if (off > QUAT_NORM_TOL).any():
            i = int(np.flatnonzero(valid)[np.flatnonzero(off > QUAT_NORM_TOL)[0]])
            j = int(np.flatnonzero(off > QUAT_NORM_TOL)[0])
            raise self.fail(sf, f"{table.where(i)}: the {what} is not unit (norm "
                            f"{norm[j]:.6g}, tolerance {QUAT_NORM_TOL:g})")
        out = np.array(vecs)
        fix = off > 1e-12  # only what needs it: exactly written unit vectors stay bit-identical
        out[fix] /= norm[fix, None]
        return out

    def stream(self, sf: StreamFile, make: Callable[[], Stream]) -> Stream:
        try:
            return make()
        except FusionlabError as e:
            raise e.located(file=str(sf.file), recording=self.rec, stream=sf.stream) from None

    # -- magnetic ----------------------------------------------------------------------------

    def mag(self, sf: StreamFile) -> dict[str, Stream]:
        roles = COLUMN_ROLES[("mag", "csv")]
        table = self.read(sf, lambda: read_table(sf.file, roles[:7], optional=roles[7:],
                                                 names=sf.columns))
        assert isinstance(table, Table)
        quality = [c for c in ("residual_rms_T", "iterations") if c in table.columns]
        if len(quality) == 1:
            other = ({"residual_rms_T", "iterations"} - set(quality)).pop()
            raise self.fail(sf, f"the file has column '{quality[0]}' but not '{other}' (the "
                            "solver's diagnostics come as a pair)", ConfigError)
        t = self.times(sf, table)
        values = table.values[:, 1:7].copy()
        valid = self.valid_rows(sf, table, values, "magnetic sample", 6)
        values[valid, :3] /= sf.per_si
        values[valid, 3:] = self.unit_rows(sf, table, values[valid, 3:], valid, "magnet axis")
        if not valid.any():
            raise self.fail(sf, "no magnetic sample is valid")
        if self.unit_checks:
            self.check_range(sf, np.linalg.norm(values[valid, :3], axis=1),
                             "magnet's distance from the array", _MAG_RANGE_M, "m",
                             LENGTH_UNITS)
        rate = self.rate(sf, t)
        out = {"mag": self.stream(sf, lambda: Stream(
            "mag", t, values, valid, frame="S", units="m", rate_hz=rate, dof=5,
            columns=MAG_COLUMNS))}
        if quality:
            q = np.c_[table.column("residual_rms_T"), table.column("iterations")]
            out["mag_quality"] = self.stream(sf, lambda: Stream(
                "mag_quality", t, q, np.isfinite(q).all(axis=1), frame="S", units="T,1",
                rate_hz=rate, dof=0, columns=MAG_QUALITY_COLUMNS))
        return out

    def hall(self, sf: StreamFile, mag: dict[str, Stream] | None) -> dict[str, Stream]:
        from ..sim.mag_solver import SolverOptions, solve_batch

        names, sensors = self.geometry(sf)
        t_name = sf.columns.get("t", "t")
        table = self.read(sf, lambda: read_table(sf.file, ("t", *names),
                                                 names={"t": t_name}))
        assert isinstance(table, Table)
        extra = len(table.header) - 1 - len(names)
        if extra:
            raise self.fail(sf, f"the header has {len(table.header)} columns: expected '{t_name}' "
                            f"and the {len(names)} sensors of '{sf.geometry}' "
                            f"({extra} other)", ConfigError)
        t = self.times(sf, table)
        bz = table.values[:, 1:] / sf.per_si
        valid = np.isfinite(bz).all(axis=1)
        if not valid.any():
            raise self.fail(sf, "no Hall sample has every sensor's reading")
        if self.unit_checks:
            self.check_range(sf, np.abs(bz[valid]).ravel(), "readings' magnitude",
                             _FIELD_RANGE_T, "T", FIELD_UNITS)
        rate = self.rate(sf, t)
        if mag is not None:
            t_mag = mag["mag"].t
            if len(t_mag) != len(t) or np.abs(t_mag - t).max() > SAME_TIME_S:
                raise self.fail(sf, "the Hall readings and the 5-DoF file must have the same "
                                f"timestamps ({len(t)} and {len(t_mag)} samples)")
            return {**mag, "hall": self.stream(sf, lambda: Stream(
                "hall", t_mag, bz, valid, frame="S", units="T", rate_hz=mag["mag"].rate_hz))}
        options = SolverOptions() if sf.noise_T is None else SolverOptions(noise_T=sf.noise_T)
        assert sf.moment_Am2 is not None
        t0 = time.perf_counter()
        sol = solve_batch(bz, sensors, sf.moment_Am2, options=options)
        n_ok = int(sol.valid.sum())
        self.notes.append(f"recording '{self.rec}': {len(t)} Hall samples solved to 5-DoF in "
                          f"{time.perf_counter() - t0:.1f} s, {n_ok} valid")
        if n_ok < 0.5 * len(t):
            self.notes.append(
                f"warning: recording '{self.rec}': only {n_ok} of {len(t)} Hall samples solve "
                "to a valid 5-DoF pose: check geometry_unit, unit, moment_Am2 and the array's "
                "frame S (sensors in z = 0, the magnet below them at z < 0)")
        if n_ok == 0:
            raise self.fail(sf, "no Hall sample solves to a valid 5-DoF pose (check "
                            "geometry_unit, unit, moment_Am2 and that the magnet lies at z < 0 "
                            "in the geometry's frame)")
        return {
            "mag": Stream("mag", t, np.c_[sol.positions_S, sol.axes_S], sol.valid, frame="S",
                          units="m", rate_hz=rate, dof=5, columns=MAG_COLUMNS),
            "mag_quality": Stream("mag_quality", t,
                                  np.c_[sol.residual_rms_T, sol.iterations.astype(np.float64)],
                                  np.isfinite(sol.residual_rms_T), frame="S", units="T,1",
                                  rate_hz=rate, dof=0, columns=MAG_QUALITY_COLUMNS),
            "hall": self.stream(sf, lambda: Stream("hall", t, bz, valid, frame="S", units="T",
                                                   rate_hz=rate, dof=0)),
        }

    def geometry(self, sf: StreamFile) -> tuple[tuple[str, ...], np.ndarray]:
        """The sensors' names and positions in S (m) from the geometry file."""
        assert sf.geometry is not None
        geo = self.read(sf, lambda: read_table(sf.geometry, ("x", "y", "z"),
                                               text_columns=("sensor",)))
        assert isinstance(geo, Table)
        def fail(what: str) -> FusionlabError:
            return ValidationError(what, file=str(sf.geometry), recording=self.rec,
                                   stream="hall")

        names = geo.text["sensor"]
        for i, n in enumerate(names):
            if not n:
                raise fail(f"{geo.where(i)}: the sensor has no name")
            if n in names[:i]:
                raise fail(f"{geo.where(i)}: sensor '{n}' is named twice")
        if np.isnan(geo.values).any():
            i = int(np.flatnonzero(np.isnan(geo.values).any(axis=1))[0])
            raise fail(f"{geo.where(i)}: the sensor's position has empty or NaN fields")
        if len(names) < 6:
            raise fail(f"{len(names)} sensors: a 5-DoF solve needs at least 6")
        pos = geo.values / LENGTH_UNITS[sf.geometry_unit]
        d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
        np.fill_diagonal(d, np.inf)
        if (d == 0).any():
            i, j = np.argwhere(d == 0)[0]
            raise fail(f"sensors '{names[i]}' and '{names[j]}' are at the same position")
        if self.unit_checks:
            self.check_range(sf, d.min(axis=1), "sensor spacing", _PITCH_RANGE_M, "m",
                             LENGTH_UNITS, key="geometry_unit", declared=sf.geometry_unit,
                             file=sf.geometry)
        return names, pos

    # -- ground truth ------------------------------------------------------------------------

    def gt(self, sf: StreamFile, evo: Stream) -> Trajectory:
        if sf.format == "tum":
            traj = self.read(sf, lambda: _read_tum(sf.file))
        elif sf.format == "endoslam":
            traj = self.read(sf, lambda: _read_endoslam(sf.file, sf.unit))
        else:
            traj = self.read(sf, lambda: self.mocap(sf))
        assert isinstance(traj, Trajectory)
        t = sf.times(traj.t)
        p = traj.positions_m if sf.format == "endoslam" else traj.positions_m / sf.per_si
        p_f, q_f = self.at_frames(sf, t, p, traj.quats_xyzw, evo.t)
        return self.stream(sf, lambda: Trajectory(evo.t, p_f, q_f, name="gt"))  # type: ignore

    def mocap(self, sf: StreamFile) -> Trajectory:
        """A motion-capture CSV: rows with every pose field empty (marker drop-outs) are gaps."""
        table = read_table(sf.file, COLUMN_ROLES[("gt", "mocap")], names=sf.columns)
        self.times(sf, table)
        pose = table.values[:, 1:]
        keep = self.valid_rows(sf, table, pose, "pose", 7)
        heads = tuple(sf.columns.get(c, c) for c in COLUMN_ROLES[("gt", "mocap")])
        # already in seconds (times() above): time_unit "s" skips the plausibility guess
        rows = build_rows(table.values[keep, 0], pose[keep, :3], pose[keep, 3:],
                          table.lines[keep].tolist(), file=table.file, name="gt",
                          columns=heads, format="mocap", time_unit="s")
        return rows.to_trajectory(DuplicatePolicy.ERROR)

    def at_frames(self, sf: StreamFile, t: np.ndarray, p: np.ndarray, q: np.ndarray,
                  frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The ground truth at the camera frames: its own sample where one is at the frame,
        else interpolated between its neighbours (linear, slerp) no more than max_gap_s apart."""
        if frames[0] < t[0] - SAME_TIME_S or frames[-1] > t[-1] + SAME_TIME_S:
            i = 0 if frames[0] < t[0] - SAME_TIME_S else len(frames) - 1
            ratio = (frames[-1] - frames[0]) / max(t[-1] - t[0], 1e-300)
            hint = ("; check time_unit" if ratio > 100 or ratio < 0.01 else
                    "; check time_origin" if frames[0] > t[-1] or frames[-1] < t[0] else "")
            raise self.fail(sf, f"the ground truth spans [{t[0]:.6g}, {t[-1]:.6g}] s but camera "
                            f"frame {i} is at {frames[i]:.6g} s: the ground truth must cover "
                            f"every camera frame (frames [{frames[0]:.6g}, {frames[-1]:.6g}] "
                            f"s){hint}")
        n = len(t)
        hi = np.clip(np.searchsorted(t, frames), 0, n - 1)
        lo = np.clip(hi - 1, 0, n - 1)
        at_hi = np.abs(t[hi] - frames) <= SAME_TIME_S
        at_lo = ~at_hi & (np.abs(frames - t[lo]) <= SAME_TIME_S)
        same = np.where(at_hi, hi, lo)
        between = ~(at_hi | at_lo)
        gap = t[hi] - t[lo]
        too_far = between & (gap > sf.max_gap_s)
        if too_far.any():
            i = int(np.flatnonzero(too_far)[0])
            raise self.fail(sf, f"camera frame {i} at {frames[i]:.6g} s falls in a gap of "
                            f"{gap[i]:.6g} s in the ground truth (max_gap_s = {sf.max_gap_s:g})")
        p_out = p[same].copy()
        q_out = q[same].copy()
        if between.any():
            a = (frames[between] - t[lo[between]]) / gap[between]
            p_out[between] = p[lo[between]] + a[:, None] * (p[hi[between]] - p[lo[between]])
            r_lo = Rotation.from_quat(q[lo[between]])
            delta = (r_lo.inv() * Rotation.from_quat(q[hi[between]])).as_rotvec()
            r = r_lo * Rotation.from_rotvec(a[:, None] * delta)
            q_out[between] = r.as_quat(canonical=False)
        return p_out, q_out

    # -- checks across files -----------------------------------------------------------------

    def check_overlap(self, mag: Stream, evo: Stream, sf: StreamFile | None) -> None:
        assert sf is not None
        f0, f1 = float(evo.t[0]), float(evo.t[-1])
        m0, m1 = float(mag.t[0]), float(mag.t[-1])
        overlap = max(0.0, min(f1, m1) - max(f0, m0)) / (f1 - f0)
        if overlap < _MIN_OVERLAP:
            raise self.fail(sf, f"the magnetic timestamps span [{m0:.6g}, {m1:.6g}] s and the "
                            f"camera frames [{f0:.6g}, {f1:.6g}] s: they overlap on "
                            f"{100 * overlap:.0f} % of the frames' span. The magnetic clock is "
                            "its own (nothing is synchronized), but it must count from about "
                            "the same origin: the calibration finds offsets up to 0.5 s (check "
                            "time_unit, or set time_origin)", ConfigError)

    def check_range(self, sf: StreamFile, x: np.ndarray, what: str,
                    bounds: tuple[float, float], si: str, units: Mapping[str, float], *,
                    key: str = "unit", declared: str | None = None, file: Path | None = None
                    ) -> None:
        """The median of ``x`` (SI) within ``bounds``, else a unit is taken to be mistaken."""
        declared = declared or sf.unit
        med = float(np.median(x))
        lo, hi = bounds
        if lo <= med <= hi:
            return
        u = _closest_unit(med, math.sqrt(lo * hi), units, declared)
        hint = f": {key} '{u}' rather than '{declared}'?" if u else ""
        raise ValidationError(f"the {what} is a median {med:.3g} {si}, outside {lo:g}-{hi:g} "
                              f"{si}{hint} {_OFF}", file=str(file or sf.file), recording=self.rec,
                              stream=sf.stream)

    def check_extents(self, mag: Stream, evo: Stream, gt: Trajectory) -> None:
        """The ground truth moves as far as the magnet does (the same capsule, both metric);
        EVO as far within its scale error."""
        def extent(x: np.ndarray) -> float:
            return float(np.linalg.norm(np.percentile(x, 95, axis=0) - np.percentile(x, 5, axis=0)))

        e_gt = extent(gt.positions_m)
        e_mag = extent(mag.values[mag.valid, :3])
        e_evo = extent(evo.values[evo.valid, :3])
        sf_gt = self.spec.gt
        ratio = (e_gt + _EXTENT_FLOOR_M) / (e_mag + _EXTENT_FLOOR_M)
        if max(ratio, 1 / ratio) >= _EXTENT_WARN:
            what = (f"the ground truth moves over {e_gt * 1e3:.3g} mm, the magnet over "
                    f"{e_mag * 1e3:.3g} mm (a ratio of {ratio:.3g})")
            if max(ratio, 1 / ratio) >= _EXTENT_REFUSE:
                u = _closest_unit(e_gt, e_mag, LENGTH_UNITS, sf_gt.unit)
                hint = f": unit '{u}' rather than '{sf_gt.unit}'?" if u else ""
                raise self.fail(sf_gt, f"{what}{hint} {_OFF}")
            self.notes.append(f"warning: recording '{self.rec}': {what}: check the units")
        ratio = (e_evo + _EXTENT_FLOOR_M) / (e_gt + _EXTENT_FLOOR_M)
        if max(ratio, 1 / ratio) >= _EXTENT_WARN:
            self.notes.append(f"warning: recording '{self.rec}': EVO moves over "
                              f"{e_evo * 1e3:.3g} mm, the ground truth over {e_gt * 1e3:.3g} mm "
                              f"(a ratio of {ratio:.3g}): the calibration fits EVO's scale, but "
                              "check the EVO file's unit")


# The manifest states each file's time unit, and the import converts (StreamFile.times): the
# readers take the numbers as they are (time_unit "s": no conversion, no guess) and refuse a
# repeated timestamp rather than drop it.
def _read_tum(path: Path) -> Trajectory:
    with plain_copy(path) as p:
        return read_tum(p, time_unit="s", duplicates="error")


def _read_endoslam(path: Path, unit: str) -> Trajectory:
    with plain_copy(path) as p:
        return read_endoslam_csv(p, unit=unit, time_unit="s", duplicates="error")


# ------------------------------------------------------------------------------------------------
# splits
# ------------------------------------------------------------------------------------------------


def _end(t: np.ndarray) -> float:
    """One frame period past the last frame: the end of a part that runs to the end."""
    return float(t[-1] + (t[-1] - t[-2]))


def _split(spec: SplitSpec, recs: Mapping[str, Recording]) -> Split:
    if spec.by == "time":
        from ..sim.simulate import make_splits

        chosen = [recs[n] for n in (spec.recordings or tuple(recs))]
        assert spec.test_fraction is not None and spec.validation_fraction is not None
        paper = make_splits(chosen, test_fraction=spec.test_fraction,
                            validation_fraction=spec.validation_fraction,
                            unseen_test_stomachs=())["paper"]
        description = spec.description or (
            f"by time inside each recording: the last {spec.test_fraction:.3g} of the frames "
            f"test, the last {spec.validation_fraction:.3g} of the rest validates")
        return replace(paper, name=spec.name, description=description)
    train: list[SplitPart] = []
    validation = [SplitPart(n, float(recs[n].frame_times[0]), _end(recs[n].frame_times))
                  for n in spec.validation]
    for n in spec.train:
        t = recs[n].frame_times
        if spec.validation_fraction is None:
            train.append(SplitPart(n, float(t[0]), _end(t)))
            continue
        j = int(round(len(t) * (1.0 - spec.validation_fraction)))
        train.append(SplitPart(n, float(t[0]), float(t[j])))
        validation.append(SplitPart(n, float(t[j]), _end(t)))
    test = [SplitPart(n, float(recs[n].frame_times[0]), _end(recs[n].frame_times))
            for n in spec.test]
    description = spec.description or (
        f"whole recordings: train {', '.join(spec.train)}; test {', '.join(spec.test)}")
    return Split(spec.name, tuple(train), tuple(validation), tuple(test), description)

