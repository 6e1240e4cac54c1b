"""Ground truth from EndoSLAM-style CSV: header ``tX,tY,tZ,rX,rY,rZ,rW,time(s)``.

Columns are found by their header names, in any order; names are matched ignoring case and
whitespace (``" time (s) "`` is ``time(s)``), and other columns are ignored. ``tX, tY, tZ`` are
the position in the unit given to :func:`read_endoslam_csv` (converted to metres), ``rX..rW`` the
scalar-last quaternion, ``time(s)`` the timestamp in seconds. Errors name the file and the 1-based
line, as in :mod:`fusionlab.io.tum`, and numbers and files are checked as there (plain decimals
only; only regular files are read).
"""

from __future__ import annotations

import csv
import io
import os
from enum import StrEnum
from pathlib import Path

import numpy as np

from ..errors import ConfigError, DatasetFormatError
from ..types import Trajectory
from .tum import parse_number, read_text, trajectory_from_rows

__all__ = ["ENDOSLAM_COLUMNS", "LengthUnit", "read_endoslam_csv"]

#: The required header names, in the order t, x, y, z, qx, qy, qz, qw of a Trajectory row.
ENDOSLAM_COLUMNS = ("time(s)", "tX", "tY", "tZ", "rX", "rY", "rZ", "rW")

PathLike = str | os.PathLike[str]


class LengthUnit(StrEnum):
    """The unit of positions in a file; dividing by :attr:`per_m` converts to metres."""

    M = "m"
    CM = "cm"
    MM = "mm"

    @property
    def per_m(self) -> float:
        """How many of this unit make a metre (x_m = x / per_m, exact for integers)."""
        return {"m": 1.0, "cm": 100.0, "mm": 1000.0}[self.value]

    @classmethod
    def parse(cls, unit: LengthUnit | str) -> LengthUnit:
        try:
            return cls(unit)
        except ValueError:
            raise ConfigError(f"unknown length unit {unit!r} "
                              f"(one of {', '.join(u.value for u in cls)})") from None


def _key(header: str) -> str:
    return "".join(header.split()).lower()


def read_endoslam_csv(path: PathLike, unit: LengthUnit | str = LengthUnit.MM,
                      name: str | None = None) -> Trajectory:
    """Read EndoSLAM-style CSV ground truth; positions in ``unit`` become metres.

    ``name`` defaults to the file's stem. Quaternions within ``1e-3`` of unit norm are
    normalised; timestamps must increase strictly.
    """
    per_m = LengthUnit.parse(unit).per_m
    file = str(path)
    reader = csv.reader(io.StringIO(read_text(path), newline=""), skipinitialspace=True)
    header: list[str] | None = None
    header_line = 0
    col_index: list[int] = []
    rows: list[list[float]] = []
    line_nos: list[int] = []
    try:
        for fields in reader:
            line_no = reader.line_num
            if not fields or all(not f.strip() for f in fields):
                continue  # blank line
            if header is None:
                header, header_line = fields, line_no
                col_index = _find_columns(header, file, line_no)
                continue
            while len(fields) > len(header) and not fields[-1].strip():
                fields = fields[:-1]  # tolerate trailing commas
            if len(fields) != len(header):
                raise DatasetFormatError(f"line {line_no}: {len(fields)} fields, the header "
                                         f"(line {header_line}) has {len(header)}", file=file)
            rows.append([_parse(fields[j], ENDOSLAM_COLUMNS[k], line_no, file)
                         for k, j in enumerate(col_index)])
            line_nos.append(line_no)
    except csv.Error as e:
        raise DatasetFormatError(f"line {reader.line_num}: malformed CSV ({e})",
                                 file=file) from None
    if header is None:
        raise DatasetFormatError("empty file (no header)", file=file)
    if not rows:
        raise DatasetFormatError("no poses after the header", file=file)
    data = np.array(rows, dtype=np.float64)
    return trajectory_from_rows(data[:, 0], data[:, 1:4] / per_m, data[:, 4:8], line_nos,
                                file=file, name=Path(path).stem if name is None else name,
                                columns=ENDOSLAM_COLUMNS)


def _find_columns(header: list[str], file: str, line_no: int) -> list[int]:
    """Index in ``header`` of each of :data:`ENDOSLAM_COLUMNS`."""
    keys = [_key(h) for h in header]
    found = []
    for col in ENDOSLAM_COLUMNS:
        hits = [j for j, k in enumerate(keys) if k == _key(col)]
        if not hits:
            raise DatasetFormatError(
                f"line {line_no}: header has no column '{col}' (needs "
                f"{','.join(ENDOSLAM_COLUMNS[1:] + ENDOSLAM_COLUMNS[:1])}; found "
                f"{','.join(h.strip() for h in header)})", file=file)
        if len(hits) > 1:
            raise DatasetFormatError(f"line {line_no}: header has column '{col}' "
                                     f"{len(hits)} times", file=file)
        found.append(hits[0])
    return found


def _parse(token: str, column: str, line_no: int, file: str) -> float:
    try:
        return parse_number(token)
    except ValueError:
        raise DatasetFormatError(f"line {line_no}: column '{column}' is not a number: "
                                 f"{token!r}", file=file) from None
