"""Any trajectory file, TUM or EndoSLAM-style CSV, its format chosen by its content.

:func:`read_pose_rows` and :func:`read_trajectory` read either format with the options of
:mod:`fusionlab.io.poses` (length unit, time unit, axes, duplicated timestamps) and, for CSV, a
delimiter. The format (:class:`TrajectoryFormat`) is ``auto`` unless given: the first line that is
neither blank nor a ``#`` comment decides. Eight whitespace-separated numbers are a TUM pose;
otherwise a ``,`` or ``;`` (or a tab beside a word) makes it a CSV header; otherwise the file's
name decides (``.csv`` is CSV, anything else TUM, whose reader then names the bad line). When the
content decides against the name (a CSV named ``.txt``, a TUM file named ``.csv``) a
:class:`~fusionlab.errors.FusionlabWarning` says so. A format given explicitly that the content
contradicts is refused with a line naming the format the content has.

The length unit defaults to the format's own: metres for TUM, EndoSLAM's millimetres for CSV
(docs/conventions.md, "Trajectory files").
"""

from __future__ import annotations

import os
import warnings
from enum import StrEnum
from pathlib import Path

from ..errors import ConfigError, FusionlabWarning
from ..types import Trajectory
from .endoslam import read_endoslam_rows
from .poses import AxisConvention, DuplicatePolicy, LengthUnit, PoseRows, TimeUnit, parse_choice
from .tum import TUM_COLUMNS, parse_number, read_text, read_tum_rows

__all__ = ["TrajectoryFormat", "DEFAULT_UNITS", "detect_format", "read_pose_rows",
           "read_trajectory"]

PathLike = str | os.PathLike[str]


class TrajectoryFormat(StrEnum):
    """The trajectory file formats: ``auto`` (by content), ``tum``, ``csv`` (EndoSLAM-style)."""

    AUTO = "auto"
    TUM = "tum"
    CSV = "csv"

    @classmethod
    def parse(cls, value: TrajectoryFormat | str) -> TrajectoryFormat:
        return parse_choice(cls, value, "trajectory format")


#: The position unit of each format when none is given.
DEFAULT_UNITS = {TrajectoryFormat.TUM: LengthUnit.M, TrajectoryFormat.CSV: LengthUnit.MM}


def _is_number(token: str) -> bool:
    try:
        parse_number(token)
    except ValueError:
        return False
    return True


def _first_content_line(text: str) -> str | None:
    for raw in text.splitlines():
        line = raw.strip()
        if line and not line.startswith("#"):
            return line
    return None


def _content_format(text: str) -> TrajectoryFormat | None:
    """The format the first content line has (see the module docstring), None if neither."""
    line = _first_content_line(text)
    if line is None:
        return None
    tokens = line.split("#", 1)[0].split()
    if len(tokens) == len(TUM_COLUMNS) and all(_is_number(tok) for tok in tokens):
        return TrajectoryFormat.TUM
    if "," in line or ";" in line:
        return TrajectoryFormat.CSV
    if "\t" in line and not all(_is_number(tok) for tok in tokens):
        return TrajectoryFormat.CSV
    return None


def _name_format(path: PathLike) -> TrajectoryFormat:
    p = Path(path)
    suffix = Path(p.stem).suffix if p.suffix.lower() == ".gz" else p.suffix  # x.csv.gz: CSV
    return TrajectoryFormat.CSV if suffix.lower() == ".csv" else TrajectoryFormat.TUM


def detect_format(path: PathLike, text: str, given: TrajectoryFormat | str = "auto"
                  ) -> TrajectoryFormat:
    """The format to read ``text`` (the content of ``path``) in; see the module docstring."""
    fmt = TrajectoryFormat.parse(given)
    content = _content_format(text)
    if fmt is not TrajectoryFormat.AUTO:
        if content is not None and content is not fmt:
            line = _first_content_line(text) or ""
            shown = line if len(line) <= 60 else line[:57] + "..."
            raise ConfigError(f"--format {fmt.value}, but the content is {content.value} (first "
                              f"line {shown!r}); give --format {content.value} or auto",
                              file=str(path))
        return fmt
    by_name = _name_format(path)
    if content is None:
        return by_name
    if content is not by_name:
        warnings.warn(FusionlabWarning(
            f"file '{path}': read as {content.value.upper()}, as its content says, although its "
            f"name suggests {by_name.value.upper()} (--format to choose)"), stacklevel=3)
    return content


def read_pose_rows(path: PathLike, *, format: TrajectoryFormat | str = "auto",
                   unit: LengthUnit | str | None = None,
                   time_unit: TimeUnit | str | None = None,
                   axes: AxisConvention | str | None = None, delimiter: str | None = None,
                   name: str | None = None) -> PoseRows:
    """The poses of a TUM or CSV file in file order, duplicated timestamps kept.

    ``unit=None`` is the format's own (:data:`DEFAULT_UNITS`); ``delimiter`` is refused for TUM
    (whitespace-separated by definition).
    """
    try:  # an option that does not parse is named with the file it was given for
        length = None if unit is None else LengthUnit.parse(unit)
        tu = None if time_unit is None else TimeUnit.parse(time_unit)
        ax = None if axes is None else AxisConvention.parse(axes)
        TrajectoryFormat.parse(format)
    except ConfigError as e:
        raise e.located(file=str(path)) from None
    fmt = detect_format(path, read_text(path), format)
    if fmt is TrajectoryFormat.CSV:
        return read_endoslam_rows(path, length or DEFAULT_UNITS[fmt], name, time_unit=tu,
                                  axes=ax, delimiter=delimiter)
    if delimiter is not None:
        raise ConfigError("--delimiter applies to CSV files; a TUM file is separated by "
                          "whitespace", file=str(path))
    return read_tum_rows(path, name, unit=length or DEFAULT_UNITS[fmt], time_unit=tu, axes=ax)


def read_trajectory(path: PathLike, *, format: TrajectoryFormat | str = "auto",
                    unit: LengthUnit | str | None = None,
                    time_unit: TimeUnit | str | None = None,
                    axes: AxisConvention | str | None = None, delimiter: str | None = None,
                    duplicates: DuplicatePolicy | str = DuplicatePolicy.FIRST,
                    name: str | None = None) -> Trajectory:
    """A TUM or CSV file as a :class:`Trajectory` (duplicated timestamps: the first pose kept
    with a warning, or refused with ``duplicates="error"``)."""
    rows = read_pose_rows(path, format=format, unit=unit, time_unit=time_unit, axes=axes,
                          delimiter=delimiter, name=name)
    return rows.to_trajectory(duplicates)
