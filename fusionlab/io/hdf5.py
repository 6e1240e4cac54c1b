"""Datasets in HDF5 (h5py): schema-versioned, compressed, lossless, no pickle.

Layout of schema version 1 (every JSON value is a UTF-8 string attribute)::

    /                       attrs: format="fusionlab-dataset", schema_version=1, name,
                                   fingerprint (Dataset.fingerprint()), attrs (JSON object)
    /splits                 attrs: <split name> = JSON of Split.to_dict()
    /recordings/<rec>/      attrs: meta (JSON of RecordingMeta.to_dict()), [truth (JSON)]
        streams/<stream>/   attrs: frame, units, rate_hz, dof, columns (JSON list)
            t               (N,)   float64, camera or magnetic clock (s)
            values          (N, D) float64
            valid           (N,)   bool
        gt/                 attrs: name                              (optional group)
            t               (N,)   float64
            positions_m     (N, 3) float64
            quats_xyzw      (N, 4) float64
            covariances     (N, 6, 6) float64                        (optional)

Arrays are chunked and gzip-compressed with the shuffle filter and Fletcher-32 checksums; the
filters are lossless, so float64 round-trips bit for bit. Groups keep creation order
(``track_order``) and datasets carry no timestamps, so one dataset always gives the same bytes.
Writes are atomic (:func:`fusionlab.io.atomic.atomic_write`).

Reading validates: a file that is not HDF5, is truncated, or is not a fusionlab dataset of a
supported schema raises :class:`DatasetFormatError`; content that violates the data model (missing
``evo``/``mag``, wrong shapes, NaN in valid samples, unsorted or duplicate timestamps, non-unit
quaternions) raises the core's :class:`ValidationError`. Both name the file, and where they apply
the recording, stream and first bad index.

The reader never leaves the file it was given and never reads more than the file holds:

- only a regular file is opened (a directory, FIFO, device or socket is refused before any
  ``open``, so nothing blocks), and one that cannot be read is refused;
- the file may hold hard links only: a soft link, an external link (to another file, a FIFO,
  ...) or a user-defined link anywhere in it is refused, nothing is followed; a dataset whose
  data lie outside the file (external storage, virtual datasets) is refused before it is read;
- every stream's attributes ``frame``, ``units``, ``rate_hz``, ``dof`` and ``columns`` must be
  there; the documented streams must have their documented columns and ``dof``
  (:data:`fusionlab.types.STREAM_SPECS`), and every rate must be finite and > 0;
- the shapes of a stream's (or the ground truth's) arrays are checked against each other, and
  the size each array declares against the bytes the file stores for it (gzip expands at most
  about 1000:1), before any array is read: a header that declares 10^12 rows is refused, not
  allocated.
"""

from __future__ import annotations

import errno
import json
import os
import stat
from collections.abc import Collection, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import h5py
import numpy as np

from ..errors import ConfigError, DatasetFormatError, FusionlabError, ValidationError
from ..types import (
    REQUIRED_STREAMS,
    Dataset,
    Recording,
    RecordingMeta,
    RecordingSource,
    Split,
    Stream,
    Trajectory,
    Truth,
    _show,
    check_stream_contract,
)
from .atomic import atomic_write

__all__ = [
    "FORMAT",
    "SCHEMA_VERSION",
    "DatasetHeader",
    "save_dataset",
    "load_dataset",
    "open_dataset",
    "read_dataset_attrs",
    "check_output_path",
]

#: Value of the root attribute ``format`` that marks a fusionlab dataset.
FORMAT = "fusionlab-dataset"
#: The schema this module writes, and the only one it reads.
SCHEMA_VERSION = 1

_CHUNK_BYTES = 1 << 16  # 64 KiB chunks: small enough to stream, large enough to compress
_FILTERS: dict[str, Any] = {
    "compression": "gzip", "compression_opts": 4, "shuffle": True, "fletcher32": True,
}
_GT_ARRAYS = ("t", "positions_m", "quats_xyzw")
_STREAM_ATTRS = ("frame", "units", "rate_hz", "dof", "columns")
#: A stored array may declare at most this many times the bytes the file holds for it (deflate's
#: largest ratio is 1032:1) ...
_MAX_EXPANSION = 1100
#: ... unless it declares at most this many bytes (small arrays are harmless to read anyway).
_SMALL_ARRAY_BYTES = 1 << 20

PathLike = str | os.PathLike[str]


@dataclass(frozen=True)
class DatasetHeader:
    """What :func:`read_dataset_attrs` reads without loading any array."""

    path: str
    name: str
    schema_version: int
    fingerprint: str
    recordings: tuple[str, ...]
    splits: tuple[str, ...]
    n_frames: int  #: camera frames (``evo`` samples) over all recordings
    attrs: Mapping[str, Any] = field(default_factory=dict)

    @property
    def n_recordings(self) -> int:
        return len(self.recordings)

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": self.path, "name": self.name, "schema_version": self.schema_version,
            "fingerprint": self.fingerprint, "recordings": list(self.recordings),
            "n_recordings": self.n_recordings, "splits": list(self.splits),
            "n_frames": self.n_frames, "attrs": dict(self.attrs),
        }


# ------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------


def save_dataset(dataset: Dataset, path: PathLike) -> None:
    """Write ``dataset`` to ``path`` (HDF5, schema :data:`SCHEMA_VERSION`), atomically.

    Raises :class:`ValidationError` (before anything is written) for a recording or stream name
    that cannot be an HDF5 group name, a stream that :func:`load_dataset` would refuse
    (:func:`~fusionlab.types.check_stream_contract`), or attributes that are not
    JSON-serialisable; :class:`ConfigError` for a ``path`` that is a directory or another
    non-regular file, or whose directory does not exist. Errors name ``path``, never the
    temporary file.
    """
    check_output_path(path)
    for rec_name, rec in dataset.recordings.items():
        _check_name(rec_name, recording=rec_name)
        for key, stream in rec.streams.items():
            _check_name(key, recording=rec_name, stream=key)
            check_stream_contract(stream)
    root_attrs = {
        "format": FORMAT,
        "schema_version": np.int64(SCHEMA_VERSION),
        "name": dataset.name,
        "fingerprint": dataset.fingerprint(),
        "attrs": _to_json(dict(dataset.attrs), "dataset attrs"),
    }
    splits = {k: _to_json(s.to_dict(), f"split '{k}'") for k, s in dataset.splits.items()}
    tmp_name = None
    try:
        with atomic_write(path) as tmp:
            tmp_name = str(tmp)
            with h5py.File(tmp, "w", track_order=True) as f:
                for key, value in root_attrs.items():
                    f.attrs[key] = value
                g_splits = f.create_group("splits", track_order=True)
                for key, text in splits.items():
                    g_splits.attrs[key] = text
                g_recs = f.create_group("recordings", track_order=True)
                for rec in dataset.recordings.values():
                    _write_recording(g_recs, rec)
    except OSError as e:  # name the user's path, not the temporary file beside it
        text = _reason(e) if e.strerror is None else e.strerror
        if tmp_name is not None:
            text = text.replace(tmp_name, str(path))
        raise OSError(e.errno or errno.EIO, text, str(path)) from None


def check_output_path(path: PathLike) -> None:
    """Refuse a target that is a directory (``--out ""`` is ``.``), a FIFO or device, or lies in a
    directory that does not exist, before anything is written."""
    file = str(path)
    target = Path(path)
    try:
        mode = os.stat(target).st_mode
    except FileNotFoundError:
        mode = None
    except OSError as e:
        raise ConfigError(f"cannot write here ({e.strerror or e})", file=file) from None
    if mode is not None and stat.S_ISDIR(mode):
        raise ConfigError("is a directory; give the path of the dataset file to write",
                          file=file)
    if mode is not None and not stat.S_ISREG(mode):
        raise ConfigError(f"is {_file_kind(mode)}, not a regular file; refusing to replace it",
                          file=file)
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise ConfigError(f"directory '{directory}' does not exist", file=file)


def _write_recording(parent: h5py.Group, rec: Recording) -> None:
    g = parent.create_group(rec.name, track_order=True)
    g.attrs["meta"] = _to_json(rec.meta.to_dict(), "meta", recording=rec.name)
    if rec.truth is not None:
        g.attrs["truth"] = _to_json(rec.truth.to_dict(), "truth", recording=rec.name)
    g_streams = g.create_group("streams", track_order=True)
    for stream in rec.streams.values():
        _write_stream(g_streams, stream)
    if rec.gt is not None:
        _write_gt(g, rec.gt)


def _write_stream(parent: h5py.Group, s: Stream) -> None:
    g = parent.create_group(s.name, track_order=True)
    g.attrs["frame"] = s.frame
    g.attrs["units"] = s.units
    g.attrs["rate_hz"] = np.float64(s.rate_hz)
    g.attrs["dof"] = np.int64(s.dof)
    g.attrs["columns"] = json.dumps(list(s.columns))
    _write_array(g, "t", s.t)
    _write_array(g, "values", s.values)
    _write_array(g, "valid", s.valid)


def _write_gt(parent: h5py.Group, gt: Trajectory) -> None:
    g = parent.create_group("gt", track_order=True)
    g.attrs["name"] = gt.name
    _write_array(g, "t", gt.t)
    _write_array(g, "positions_m", gt.positions_m)
    _write_array(g, "quats_xyzw", gt.quats_xyzw)
    if gt.covariances is not None:
        _write_array(g, "covariances", gt.covariances)


def _write_array(parent: h5py.Group, name: str, arr: np.ndarray) -> None:
    arr = np.ascontiguousarray(arr)
    kwargs: dict[str, Any] = {}
    if arr.size:  # HDF5 cannot chunk a dimension of length 0; empty arrays stay contiguous
        row_bytes = max(1, arr.itemsize * int(np.prod(arr.shape[1:])))
        rows = int(min(arr.shape[0], max(1, _CHUNK_BYTES // row_bytes)))
        kwargs = {"chunks": (rows, *arr.shape[1:]), **_FILTERS}
    parent.create_dataset(name, data=arr, track_times=False, track_order=True, **kwargs)


def _check_name(name: str, *, recording: str | None, stream: str | None = None) -> None:
    if not isinstance(name, str) or not name or "/" in name or name in (".", ".."):
        raise ValidationError(f"name {name!r} cannot be stored in HDF5 (empty, '.', or has '/')",
                              recording=recording, stream=stream)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (tuple, set, frozenset)):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON-serialisable")


def _to_json(obj: Any, what: str, *, recording: str | None = None) -> str:
    try:
        return json.dumps(obj, sort_keys=True, default=_json_default)
    except (TypeError, ValueError) as e:
        raise ValidationError(f"{what} cannot be stored as JSON ({e})",
                              recording=recording) from None


# ------------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------------


def load_dataset(path: PathLike, *, verify_fingerprint: bool = True) -> Dataset:
    """Read a dataset written by :func:`save_dataset`, validating everything.

    ``verify_fingerprint`` recomputes :meth:`Dataset.fingerprint` and refuses a file whose stored
    fingerprint differs (it was edited after it was written). Raises ``FileNotFoundError`` for a
    missing file, :class:`DatasetFormatError` for a file that is not a readable fusionlab dataset
    of this schema (a directory, FIFO or device, an unreadable file, links, external data, sizes
    the file does not hold: see the module's docstring), :class:`ValidationError` for content
    that breaks the data model.
    """
    file = str(path)
    with _open(path) as f:
        header = _read_header(f)
        dataset = _read_dataset(f, header)
    if verify_fingerprint and dataset.fingerprint() != header["fingerprint"]:
        raise DatasetFormatError(
            f"fingerprint mismatch: stored {header['fingerprint']}, content hashes to "
            f"{dataset.fingerprint()} (file changed after it was written?)", file=file)
    return dataset


class _FileRecordings(RecordingSource):
    """The recordings of a dataset file, each read (and validated) when asked for."""

    def __init__(self, path: PathLike, names: Sequence[str], stored_fingerprint: str) -> None:
        super().__init__(names)
        self.path = str(path)
        self.stored_fingerprint = stored_fingerprint

    def load(self, name: str, skip_streams: Collection[str] = ()) -> Recording:
        if name not in self:
            raise KeyError(name)
        with _open(self.path) as f:
            header = _read_header(f)
            if header["fingerprint"] != self.stored_fingerprint:
                raise DatasetFormatError(
                    f"dataset file changed while it was read (fingerprint "
                    f"{header['fingerprint']}, opened as {self.stored_fingerprint})",
                    file=self.path)
            g = _group(_group(f, "recordings"), name, recording=name)
            return _read_recording(g, name, skip_streams=skip_streams)


def open_dataset(path: PathLike, *, verify_fingerprint: bool = True) -> Dataset:
    """A dataset whose recordings stay in the file and are read one at a time when asked for
    (:class:`~fusionlab.types.RecordingSource`): memory bounded by the recordings a reader
    holds, not by the dataset. The header and splits are read and validated now, each
    recording when it is read (as :func:`load_dataset` validates it).

    ``verify_fingerprint`` reads every recording once now (one at a time) and refuses a file
    whose content does not hash to its stored fingerprint; the dataset's
    :meth:`~fusionlab.types.Dataset.fingerprint` is then the verified one, without reading
    again. Every later read checks that the file's stored fingerprint is still the one opened
    (a file replaced under a running comparison is refused, not mixed in).
    """
    file = str(path)
    with _open(path) as f:
        header = _read_header(f)
        names = tuple(_group(f, "recordings").keys())
        splits = _read_splits(f)
    source = _FileRecordings(path, names, header["fingerprint"])
    dataset = Dataset(header["name"], source, splits=splits, attrs=header["attrs"])
    if verify_fingerprint:
        content = dataset.content_fingerprint()
        if content != header["fingerprint"]:
            raise DatasetFormatError(
                f"fingerprint mismatch: stored {header['fingerprint']}, content hashes to "
                f"{content} (file changed after it was written?)", file=file)
        source.fingerprint = content
    return dataset


def read_dataset_attrs(path: PathLike) -> DatasetHeader:
    """The header of a dataset file (name, schema, fingerprint, counts) without reading arrays."""
    with _open(path) as f:
        header = _read_header(f)
        g_recs = _group(f, "recordings")
        names = tuple(g_recs.keys())
        n_frames = 0
        for name in names:
            evo = g_recs.get(f"{name}/streams/evo/t")  # only hard links: _open checked them
            if isinstance(evo, h5py.Dataset) and evo.ndim == 1:
                n_frames += int(evo.shape[0])
        splits = tuple(_group(f, "splits").attrs.keys())
    return DatasetHeader(path=str(path), name=header["name"],
                         schema_version=header["schema_version"],
                         fingerprint=header["fingerprint"], recordings=names, splits=splits,
                         n_frames=n_frames, attrs=MappingProxyType(header["attrs"]))


@contextmanager
def _open(path: PathLike) -> Iterator[h5py.File]:
    """Open for reading; every failure inside is re-raised as a FusionlabError naming the file.

    Only a regular file that this process can read is opened (checked with ``os.stat`` and a
    non-blocking ``os.open`` first, so a FIFO or device never blocks the reader), and only when
    it holds no links and no external data (:func:`_check_self_contained`). The file is closed
    (``with``) before any error leaves, so a failed read holds no handle.
    """
    p = Path(path)
    file = str(path)
    try:
        mode = os.stat(p).st_mode
    except FileNotFoundError:
        raise FileNotFoundError(errno.ENOENT, "no such dataset file", file) from None
    except OSError as e:
        raise DatasetFormatError(f"cannot be read ({_strerror(e)})", file=file) from None
    if stat.S_ISDIR(mode):
        raise DatasetFormatError("is a directory, not a dataset file", file=file)
    if not stat.S_ISREG(mode):
        raise DatasetFormatError(f"is {_file_kind(mode)}, not a regular file: only regular "
                                 "files are read", file=file)
    try:  # can we read it? (root reads anything; O_NONBLOCK: never wait on a swapped-in FIFO)
        os.close(os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)))
    except OSError as e:
        raise DatasetFormatError(f"cannot be read ({_strerror(e)})", file=file) from None
    try:
        f = h5py.File(p, "r")
    except OSError as e:
        raise DatasetFormatError(f"not a readable HDF5 file ({_reason(e)})", file=file) from None
    try:
        with f:
            _check_self_contained(f)
            yield f
    except FusionlabError as e:
        raise e.located(file=file).with_traceback(e.__traceback__) from None
    except (OSError, RuntimeError, KeyError, ValueError, MemoryError) as e:
        # h5py's own failures while reading: corrupt chunk, checksum, truncated data, ...
        raise DatasetFormatError(f"cannot read the file ({_reason(e)})", file=file) from e


def _strerror(e: OSError) -> str:
    return e.strerror or _reason(e)


def _file_kind(mode: int) -> str:
    for test, what in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return "a special file"


def _check_self_contained(f: h5py.File) -> None:
    """Refuse any link other than a hard link (soft, external, user-defined), anywhere in ``f``.

    The walk is HDF5's own link iteration (H5Lvisit, low level for speed): it recurses through
    hard links only, each group once (so a hard-link cycle ends), and resolves no soft or
    external link, so an external link to a FIFO cannot block it. Datasets whose data lie
    outside the file (external storage, virtual) are refused by :func:`_dataset`, before they
    are read.
    """
    found: list[tuple[bytes, int]] = []

    def visit(name: bytes, info: Any) -> int | None:
        if info.type != h5py.h5l.TYPE_HARD:
            found.append((name, info.type))
            return 1  # stop at the first
        return None

    f.id.links.visit(visit, info=True)
    if not found:
        return
    name, kind = found[0]
    where = "/" + name.decode("utf-8", "replace")
    if kind == h5py.h5l.TYPE_SOFT:
        what = f"a soft link to '{f.id.links.get_val(name).decode('utf-8', 'replace')}'"
    elif kind == h5py.h5l.TYPE_EXTERNAL:
        file, path = (x.decode("utf-8", "replace") for x in f.id.links.get_val(name))
        what = f"an external link to '{path}' in file '{file}'"
    else:
        what = "a user-defined link"
    raise DatasetFormatError(f"'{where}' is {what}; a dataset file holds hard links only")


def _reason(e: BaseException) -> str:
    text = str(e).strip() or type(e).__name__
    return text.splitlines()[0]


def _read_header(f: h5py.File) -> dict[str, Any]:
    attrs = f.attrs
    if "format" not in attrs:
        raise DatasetFormatError("not a fusionlab dataset (no 'format' attribute)")
    fmt = _as_str(attrs["format"], "format")
    if fmt != FORMAT:
        raise DatasetFormatError(f"not a fusionlab dataset (format is {fmt!r}, "
                                 f"expected {FORMAT!r})")
    if "schema_version" not in attrs:
        raise DatasetFormatError("no 'schema_version' attribute")
    version = attrs["schema_version"]
    if not (isinstance(version, (int, np.integer)) and not isinstance(version, (bool, np.bool_))):
        raise DatasetFormatError(f"schema_version must be an integer, got {_show(version)}")
    version = int(version)
    if version != SCHEMA_VERSION:
        newer = " (written by a newer fusionlab)" if version > SCHEMA_VERSION else ""
        raise DatasetFormatError(f"schema version {version} is not supported{newer}; "
                                 f"this fusionlab reads version {SCHEMA_VERSION}")
    for key in ("name", "fingerprint"):
        if key not in attrs:
            raise DatasetFormatError(f"no '{key}' attribute")
    ds_attrs = _json_attr(attrs, "attrs", dict, "dataset attrs") if "attrs" in attrs else {}
    return {"name": _as_str(attrs["name"], "name"), "schema_version": version,
            "fingerprint": _as_str(attrs["fingerprint"], "fingerprint"), "attrs": ds_attrs}


def _read_dataset(f: h5py.File, header: Mapping[str, Any]) -> Dataset:
    g_recs = _group(f, "recordings")
    recordings = {}
    for rec_name in g_recs:
        recordings[rec_name] = _read_recording(_group(g_recs, rec_name, recording=rec_name),
                                               rec_name)
    return Dataset(header["name"], recordings, splits=_read_splits(f), attrs=header["attrs"])


def _read_splits(f: h5py.File) -> dict[str, Split]:
    g_splits = _group(f, "splits")
    splits = {}
    for key in g_splits.attrs:
        d = _json_attr(g_splits.attrs, key, dict, f"split '{key}'")
        try:
            split = Split.from_dict(d)
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetFormatError(f"split '{key}' is malformed ({type(e).__name__}: {e})") \
                from None
        if split.name != key:
            raise DatasetFormatError(f"split stored as '{key}' is named '{split.name}'")
        splits[key] = split
    return splits


def _read_recording(g: h5py.Group, name: str, *, skip_streams: Collection[str] = ()) -> Recording:
    meta_d = _json_attr(g.attrs, "meta", dict, "meta", recording=name)
    try:
        meta = RecordingMeta.from_dict(meta_d)
    except FusionlabError as e:
        raise e.located(recording=name) from None
    truth = None
    if "truth" in g.attrs:
        truth_d = _json_attr(g.attrs, "truth", dict, "truth", recording=name)
        try:
            truth = Truth.from_dict(truth_d)
        except FusionlabError as e:
            raise e.located(recording=name) from None
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetFormatError(f"truth is malformed ({type(e).__name__}: {e})",
                                     recording=name) from None
    g_streams = _group(g, "streams", recording=name)
    skip = set(skip_streams) - set(REQUIRED_STREAMS)
    streams = {key: _read_stream(_group(g_streams, key, recording=name, stream=key), key, name)
               for key in g_streams if key not in skip}
    gt = _read_gt(_group(g, "gt", recording=name), name) if "gt" in g else None
    return Recording(name, streams, gt=gt, meta=meta, truth=truth)


def _read_stream(g: h5py.Group, key: str, rec: str) -> Stream:
    loc = {"recording": rec, "stream": key}
    a = g.attrs
    for attr in _STREAM_ATTRS:
        if attr not in a:
            raise DatasetFormatError(f"missing attribute '{attr}'", **loc)
    columns: list[Any] = _json_attr(a, "columns", list, "columns", **loc)
    if not all(isinstance(c, str) for c in columns):
        raise DatasetFormatError("columns must be a JSON list of strings", **loc)
    frame = _as_str(a["frame"], "frame", **loc)
    units = _as_str(a["units"], "units", **loc)
    rate_hz = _as_number(a["rate_hz"], "rate_hz", float, **loc)
    dof = int(_as_number(a["dof"], "dof", int, **loc))
    # shapes and sizes first, so nothing is read that does not fit (or is not there)
    t_ds, v_ds, m_ds = (_dataset(g, k, kinds, **loc)
                        for k, kinds in (("t", "f"), ("values", "f"), ("valid", "biu")))
    if t_ds.ndim != 1:
        raise ValidationError(f"timestamps must be 1-D, got shape {t_ds.shape}", **loc)
    n = t_ds.shape[0]
    if v_ds.ndim != 2 or v_ds.shape[0] != n:
        raise ValidationError(f"values must have shape (N, D) with N = {n} timestamps, got "
                              f"{v_ds.shape}", **loc)
    if m_ds.shape != (n,):
        raise ValidationError(f"valid mask must have shape ({n},), got {m_ds.shape}", **loc)
    if columns and len(columns) != v_ds.shape[1]:  # no names: raw readings (hall)
        raise ValidationError(f"{len(columns)} column names for {v_ds.shape[1]} value columns",
                              **loc)
    t, values, valid = (_read(ds, **loc) for ds in (t_ds, v_ds, m_ds))
    if valid.dtype.kind != "b":
        if not np.isin(valid, (0, 1)).all():
            raise ValidationError("valid mask holds values other than 0 and 1", **loc)
        valid = valid.astype(bool)
    stream = Stream(key, t, values, valid, frame=frame, units=units, rate_hz=rate_hz, dof=dof,
                    columns=tuple(columns), recording=rec)
    check_stream_contract(stream)
    return stream


def _read_gt(g: h5py.Group, rec: str) -> Trajectory:
    loc = {"recording": rec, "stream": "gt"}
    keys = [*_GT_ARRAYS, *(("covariances",) if "covariances" in g else ())]
    shapes = {"t": (), "positions_m": (3,), "quats_xyzw": (4,), "covariances": (6, 6)}
    datasets = {k: _dataset(g, k, "f", **loc) for k in keys}
    if datasets["t"].ndim != 1:
        raise ValidationError(f"timestamps must be 1-D, got shape {datasets['t'].shape}", **loc)
    n = datasets["t"].shape[0]
    for k, ds in datasets.items():
        want = (n, *shapes[k])
        if ds.shape != want:
            raise ValidationError(f"{k} must have shape {want}, got {ds.shape}", **loc)
    arrays = {k: _read(ds, **loc) for k, ds in datasets.items()}
    t, p, q = (arrays[k] for k in _GT_ARRAYS)
    cov = arrays.get("covariances")
    name = _as_str(g.attrs.get("name", "gt"), "name", **loc)
    try:
        return Trajectory(t, p, q, covariances=cov, name=name, recording=rec)
    except ValidationError as e:  # the trajectory's own name may differ from where it lies
        raise ValidationError(e.reason, recording=rec, stream="gt", index=e.index) from None


def _group(parent: h5py.Group, key: str, *, recording: str | None = None,
           stream: str | None = None) -> h5py.Group:
    if key not in parent:
        raise DatasetFormatError(f"missing group '{key}' under '{parent.name}'",
                                 recording=recording, stream=stream)
    obj = parent[key]
    if not isinstance(obj, h5py.Group):
        raise DatasetFormatError(f"'{obj.name}' must be a group", recording=recording,
                                 stream=stream)
    return obj


def _dataset(g: h5py.Group, key: str, kinds: str, *, recording: str | None,
             stream: str | None) -> h5py.Dataset:
    """A numeric dataset, checked (exists, plain numeric dtype, a shape) but not read."""
    loc = {"recording": recording, "stream": stream}
    if key not in g:
        raise DatasetFormatError(f"missing dataset '{key}'", **loc)
    ds = g[key]
    if not isinstance(ds, h5py.Dataset):
        raise DatasetFormatError(f"'{key}' must be a dataset, not a group", **loc)
    if ds.dtype.kind not in kinds or ds.dtype.names is not None or ds.dtype.subdtype is not None:
        want = {"f": "floating point", "biu": "bool or integer 0/1"}.get(kinds, kinds)
        raise DatasetFormatError(f"dataset '{key}' has dtype {ds.dtype}, expected {want}", **loc)
    if ds.shape is None:
        raise DatasetFormatError(f"dataset '{key}' is empty (no dataspace)", **loc)
    dcpl = ds.id.get_create_plist()
    if dcpl.get_layout() == h5py.h5d.VIRTUAL:
        raise DatasetFormatError(f"dataset '{key}' is virtual (its data lie in other files); a "
                                 "dataset file holds its own data", **loc)
    if dcpl.get_external_count() > 0:
        raise DatasetFormatError(f"dataset '{key}' has external storage (its data lie in other "
                                 "files); a dataset file holds its own data", **loc)
    return ds


def _read(ds: h5py.Dataset, *, recording: str | None, stream: str | None) -> np.ndarray:
    """Read a dataset whole, once the file is known to hold the bytes its shape declares."""
    declared = int(ds.size) * ds.dtype.itemsize
    if declared > _SMALL_ARRAY_BYTES:
        stored = int(ds.id.get_storage_size())
        if declared > _MAX_EXPANSION * stored:
            key = ds.name.rsplit("/", 1)[-1]
            raise DatasetFormatError(
                f"dataset '{key}' declares shape {ds.shape} ({declared} bytes) but the file "
                f"holds only {stored} bytes of it (unwritten or cut off)",
                recording=recording, stream=stream)
    arr = ds[()]
    if arr.dtype.kind == "f" and arr.dtype != np.float64:
        arr = arr.astype(np.float64)
    return np.asarray(arr)


def _as_str(value: Any, what: str = "attribute", *, recording: str | None = None,
            stream: str | None = None) -> str:
    if isinstance(value, bytes | np.bytes_):
        try:
            return bytes(value).decode("utf-8")
        except UnicodeDecodeError:
            pass
    elif isinstance(value, str):
        return value
    raise DatasetFormatError(f"attribute '{what}' must be a string, got {_show(value)}",
                             recording=recording, stream=stream)


def _as_number(value: Any, what: str, kind: type, *, recording: str | None,
               stream: str | None) -> float | int:
    ok = (np.integer, int) if kind is int else (np.integer, np.floating, int, float)
    if isinstance(value, ok) and not isinstance(value, bool | np.bool_):
        return kind(value)
    want = "an integer" if kind is int else "a number"
    raise DatasetFormatError(f"attribute '{what}' must be {want}, got {_show(value)}",
                             recording=recording, stream=stream)


def _json_attr(attrs: h5py.AttributeManager, key: str, kind: type, what: str, *,
               recording: str | None = None, stream: str | None = None) -> Any:
    loc = {"recording": recording, "stream": stream}
    if key not in attrs:
        raise DatasetFormatError(f"missing attribute '{key}'", **loc)
    text = _as_str(attrs[key], key, **loc)
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetFormatError(f"{what} is not valid JSON ({e})", **loc) from None
    if not isinstance(value, kind):
        raise DatasetFormatError(f"{what} must be a JSON {'object' if kind is dict else 'list'}",
                                 **loc)
    return value
