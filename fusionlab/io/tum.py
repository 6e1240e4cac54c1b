"""Trajectories in TUM format: one pose a line, ``t x y z qx qy qz qw`` (what ``evo`` reads).

Values are separated by whitespace; ``#`` starts a comment (whole line or the rest of a line);
blank lines are skipped. Positions are in metres, quaternions scalar-last and unit, timestamps
strictly increasing. :func:`write_tum` writes every number with Python's shortest round-trip
``repr``, so ``read_tum(write_tum(traj))`` returns the same float64 values bit for bit.

Errors name the file and the 1-based line: malformed lines and wrong column counts raise
:class:`DatasetFormatError`; non-finite numbers, quaternions further than ``1e-3`` from unit norm
and timestamps that do not increase raise :class:`ValidationError`. A number is a plain decimal
(``-1.5``, ``2e-3``, ``.5``; ``nan`` and ``inf`` parse, then fail as not finite): Python's extras
such as ``1_000`` or non-ASCII digits are refused. Only regular files are read: a directory,
FIFO or device is refused before it is opened, so nothing blocks.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import DatasetFormatError, ValidationError
from ..types import Trajectory
from .atomic import atomic_write

__all__ = ["TUM_COLUMNS", "QUAT_NORM_TOL", "write_tum", "read_tum"]

#: The columns of a TUM line.
TUM_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
#: How far from unit norm a quaternion read from text may be and still be normalised.
QUAT_NORM_TOL = 1e-3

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


def read_tum(path: PathLike, name: str | None = None) -> Trajectory:
    """Read a TUM trajectory file; ``name`` defaults to the file's stem.

    Quaternions within :data:`QUAT_NORM_TOL` of unit norm are normalised; others are an error.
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
    return trajectory_from_rows(data[:, 0], data[:, 1:4], data[:, 4:8], line_nos, file=file,
                                name=Path(path).stem if name is None else name,
                                columns=TUM_COLUMNS)


def read_text(path: PathLike) -> str:
    """A text file's content as UTF-8 (a leading BOM is dropped); binary files are an error.

    Only a regular file is opened: a directory, FIFO, device or socket is refused first.
    """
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


def trajectory_from_rows(
    t: np.ndarray,
    positions_m: np.ndarray,
    quats_xyzw: np.ndarray,
    line_nos: Sequence[int],
    *,
    file: str,
    name: str,
    columns: Sequence[str],
) -> Trajectory:
    """Check parsed rows line by line, normalise near-unit quaternions, build the Trajectory.

    ``columns`` names the file's columns in the order ``t, x, y, z, qx, qy, qz, qw`` (used in
    messages); ``line_nos[i]`` is the 1-based line of row ``i``. Shared with the CSV reader.
    """
    data = np.column_stack([t, positions_m, quats_xyzw])
    bad = ~np.isfinite(data)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValidationError(f"line {line_nos[i]}: column '{columns[j]}' is not finite "
                              f"({float(data[i, j])!r})", file=file)
    norm = np.linalg.norm(quats_xyzw, axis=1)
    off = np.abs(norm - 1.0)
    if (off > QUAT_NORM_TOL).any():
        i = int(np.flatnonzero(off > QUAT_NORM_TOL)[0])
        raise ValidationError(f"line {line_nos[i]}: quaternion is not unit (norm {norm[i]:.6g}, "
                              f"tolerance {QUAT_NORM_TOL:g})", file=file)
    # Normalise only what needs it, so exactly written unit quaternions come back bit-identical.
    fix = off > 1e-12
    q = np.array(quats_xyzw, dtype=np.float64)
    q[fix] /= norm[fix, None]
    if len(t) > 1:
        d = np.diff(t)
        if (d <= 0).any():
            i = int(np.flatnonzero(d <= 0)[0]) + 1
            what = "duplicate timestamp" if d[i - 1] == 0 else "timestamp goes backwards"
            raise ValidationError(f"line {line_nos[i]}: {what} ({float(t[i])!r} after "
                                  f"{float(t[i - 1])!r} on line {line_nos[i - 1]})", file=file)
    try:
        return Trajectory(t, positions_m, q, name=name)
    except ValidationError as e:  # not expected after the checks above; still name the file
        raise e.located(file=file) from None
