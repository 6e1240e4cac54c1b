"""Trajectories in TUM format: one pose a line, ``t x y z qx qy qz qw`` (what ``evo`` reads).

Values are separated by whitespace; ``#`` starts a comment (whole line or the rest of a line);
blank lines are skipped. Positions are in metres (another unit, a time unit and a change of axes
can be given: :mod:`fusionlab.io.poses`), quaternions scalar-last and unit. :func:`write_tum`
writes every number with Python's shortest round-trip ``repr``, so
``read_tum(write_tum(traj))`` returns the same float64 values bit for bit.

Errors name the file and the 1-based line: malformed lines and wrong column counts raise
:class:`DatasetFormatError`; non-finite numbers, quaternions further than ``1e-3`` from unit norm
and timestamps that go backwards raise :class:`ValidationError`. A timestamp equal to the one
before it is kept by :func:`read_tum_rows` (as evo keeps it) and, by default, dropped with a
warning by :func:`read_tum` (the first pose kept). A number is a plain decimal (``-1.5``,
``2e-3``, ``.5``; ``nan`` and ``inf`` parse, then fail as not finite): Python's extras such as
``1_000`` or non-ASCII digits are refused. Only regular files are read: a directory, FIFO or
device is refused before it is opened, so nothing blocks.
"""

from __future__ import annotations

import gzip
import os
import stat
import zlib
from pathlib import Path

import numpy as np

from ..errors import DatasetFormatError, ValidationError
from ..types import Trajectory
from .atomic import atomic_write
from .poses import (
    QUAT_NORM_TOL,
    AxisConvention,
    DuplicatePolicy,
    LengthUnit,
    PoseRows,
    TimeUnit,
    build_rows,
)

__all__ = ["TUM_COLUMNS", "QUAT_NORM_TOL", "write_tum", "read_tum", "read_tum_rows"]

#: The columns of a TUM line.
TUM_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")

PathLike = str | os.PathLike[str]


def write_tum(trajectory: Trajectory, path: PathLike, *, header: bool = True) -> None:
    """Write ``trajectory`` to ``path`` in TUM format, atomically.

    ``header`` adds a ``#`` comment line naming the columns (TUM readers skip it). Covariances are
    not part of the format and are dropped. An empty trajectory raises :class:`ValidationError`:
    a TUM file without poses is not readable back.
    """
    if len(trajectory) == 0:
        raise ValidationError("empty trajectory: nothing to write", file=str(path),
                              recording=trajectory.recording, stream=trajectory.name)
    rows = np.column_stack([trajectory.t, trajectory.positions_m, trajectory.quats_xyzw])
    lines = [" ".join(map(repr, row)) for row in rows.tolist()]  # repr: shortest exact float
    text = ("# " + " ".join(TUM_COLUMNS) + "\n" if header else "") + "\n".join(lines) + "\n"
    with atomic_write(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)


def read_tum_rows(path: PathLike, name: str | None = None, *,
                  unit: LengthUnit | str = LengthUnit.M, time_unit: TimeUnit | str | None = None,
                  axes: AxisConvention | str | None = None) -> PoseRows:
    """The poses of a TUM file in file order, duplicated timestamps kept (as evo reads it).

    ``name`` defaults to the file's stem; ``unit``, ``time_unit`` and ``axes`` convert as
    :func:`fusionlab.io.poses.build_rows` says.
    """
    file = str(path)
    text = read_text(path)
    t_rows: list[list[float]] = []
    line_nos: list[int] = []
    for line_no, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tokens = line.split()
        if len(tokens) != len(TUM_COLUMNS):
            raise DatasetFormatError(
                f"line {line_no}: expected {len(TUM_COLUMNS)} values "
                f"({' '.join(TUM_COLUMNS)}), got {len(tokens)}", file=file)
        t_rows.append([_parse_float(tok, col, line_no, file)
                       for tok, col in zip(tokens, TUM_COLUMNS, strict=True)])
        line_nos.append(line_no)
    if not t_rows:
        raise DatasetFormatError("no poses in the file", file=file)
    data = np.array(t_rows, dtype=np.float64)
    return build_rows(data[:, 0], data[:, 1:4], data[:, 4:8], line_nos, file=file,
                      name=Path(path).stem if name is None else name, columns=TUM_COLUMNS,
                      format="tum", unit=unit, time_unit=time_unit, axes=axes)


def read_tum(path: PathLike, name: str | None = None, *,
             unit: LengthUnit | str = LengthUnit.M, time_unit: TimeUnit | str | None = None,
             axes: AxisConvention | str | None = None,
             duplicates: DuplicatePolicy | str = DuplicatePolicy.FIRST) -> Trajectory:
    """Read a TUM trajectory file; ``name`` defaults to the file's stem.

    Quaternions within :data:`QUAT_NORM_TOL` of unit norm are normalised; others are an error.
    Duplicated timestamps: the first pose kept with a warning, or refused with
    ``duplicates="error"``.
    """
    rows = read_tum_rows(path, name, unit=unit, time_unit=time_unit, axes=axes)
    return rows.to_trajectory(duplicates)


def check_regular_file(path: PathLike) -> None:
    """Refuse a path that is not a regular file (a directory, FIFO, device or socket) before
    anything opens it: a FIFO would block the reader. A missing file is FileNotFoundError."""
    file = str(path)
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise
    except OSError as e:
        raise DatasetFormatError(f"cannot be read ({e.strerror or e})", file=file) from None
    if stat.S_ISDIR(mode):
        raise DatasetFormatError("is a directory, not a file", file=file)
    if not stat.S_ISREG(mode):
        raise DatasetFormatError("is not a regular file (a FIFO, device or socket): only "
                                 "regular files are read", file=file)


def read_text(path: PathLike) -> str:
    """A text file's content as UTF-8 (a leading BOM is dropped); binary files are an error.
    A file whose name ends in ``.gz`` is read through gzip (every text reader of fusionlab:
    TUM, CSV, the importer's tables, ``fusionlab evaluate``).

    Only a regular file is opened: a directory, FIFO, device or socket is refused first.
    """
    file = str(path)
    check_regular_file(path)
    if file.endswith(".gz"):
        try:
            with gzip.open(path, "rb") as f:
                data = f.read()
        except (OSError, EOFError, zlib.error) as e:
            raise DatasetFormatError(f"not a readable gzip file ({e})", file=file) from None
        try:
            return data.decode("utf-8-sig")
        except UnicodeDecodeError as e:
            raise DatasetFormatError(f"not a UTF-8 text file (byte {e.start} of its content)",
                                     file=file) from None
    try:
        with open(path, encoding="utf-8-sig") as f:
            return f.read()
    except UnicodeDecodeError as e:
        raise DatasetFormatError(f"not a UTF-8 text file (byte {e.start})", file=file) from None
    except IsADirectoryError:
        raise DatasetFormatError("is a directory, not a file", file=file) from None


def parse_number(token: str) -> float:
    """A plain decimal number (see the module docstring); ``ValueError`` for anything else.

    On ASCII text without ``_``, :func:`float` accepts exactly the decimal literals, ``nan`` and
    ``inf``/``infinity`` (signed): refusing the rest first keeps this as fast as ``float``.
    """
    text = token.strip()
    if "_" in text or not text.isascii():
        raise ValueError(f"not a number: {token!r}")
    return float(text)


def _parse_float(token: str, column: str, line_no: int, file: str) -> float:
    try:
        return parse_number(token)
    except ValueError:
        raise DatasetFormatError(f"line {line_no}: column '{column}' is not a number: "
                                 f"{token!r}", file=file) from None
