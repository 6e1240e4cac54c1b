"""Numeric tables in delimited text: the CSV files of imported recordings (docs/own-recordings.md).

A table is optional ``#`` comment lines, one header line naming the columns, then one row per
line. The delimiter is found in the header: a comma, else a semicolon, else a tab, else runs of
whitespace (:data:`DELIMITERS`); the header's delimiter must then be the rows' delimiter.
Columns are found by their header names, in any order, matched ignoring case and whitespace
(``" Time (s) "`` is ``time(s)``); other columns are ignored. Fields are plain decimals
(:func:`fusionlab.io.tum.parse_number`: ``1_0`` and non-ASCII digits are refused); an empty
field and ``nan`` are NaN, which the caller judges (a lost frame, a failed solve, a marker
drop-out); ``inf`` is always an error. A file whose name ends in ``.gz`` is read through gzip.
Only regular files are read: a directory, FIFO or device is refused before it is opened.

Errors are :class:`~fusionlab.errors.DatasetFormatError` (malformed) or
:class:`~fusionlab.errors.ValidationError` (numbers that break a rule) and name the file and
the 1-based line. :func:`write_table` writes atomically, with Python's shortest round-trip
``repr`` unless a format is given, gzip-compressed (reproducibly: no name, no time stamp)
when the name ends in ``.gz``.
"""

from __future__ import annotations

import contextlib
import csv
import gzip
import io
import os
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

from ..errors import DatasetFormatError, FusionlabError, ValidationError
from .atomic import atomic_write
from .tum import parse_number, read_text

__all__ = [
    "DELIMITERS",
    "Table",
    "read_table",
    "read_text_file",
    "read_frame_list",
    "write_table",
    "write_text",
    "plain_copy",
    "check_increasing",
    "header_key",
]

#: The delimiters a header is searched for, in this order (``None``: runs of whitespace).
DELIMITERS: tuple[str | None, ...] = (",", ";", "\t", None)

PathLike = str | os.PathLike[str]
T = TypeVar("T")


def header_key(name: str) -> str:
    """How header names are compared: case and whitespace ignored."""
    return "".join(name.split()).lower()


def read_text_file(path: PathLike) -> str:
    """The UTF-8 text of a file (through gzip when its name ends in ``.gz``):
    :func:`fusionlab.io.tum.read_text`, which every text reader shares."""
    return read_text(path)


@contextlib.contextmanager
def plain_copy(path: PathLike) -> Iterator[Path]:
    """``path`` itself, or for a ``.gz`` file its content in a temporary file of the same name
    less ``.gz`` (for readers that take a path); errors raised inside name ``path``."""
    if not str(path).endswith(".gz"):
        yield Path(path)
        return
    text = read_text_file(path)
    with tempfile.TemporaryDirectory(prefix="fusionlab-") as tmp:
        plain = Path(tmp) / Path(path).name[:-3]
        plain.write_text(text, encoding="utf-8")
        try:
            yield plain
        except FusionlabError as e:
            raise type(e)(e.reason.replace(str(plain), str(path)), file=str(path),
                          recording=e.recording, stream=e.stream, index=e.index) from None


@dataclass(frozen=True, eq=False)
class Table:
    """The columns a caller asked for, as read: ``values`` (N, K) float64 (NaN for empty and
    ``nan`` fields) in the order asked, ``text`` the text columns asked for, ``lines`` (N,) the
    1-based line of each row, ``header`` every header name of the file."""

    file: str
    columns: tuple[str, ...]
    values: np.ndarray
    lines: np.ndarray
    text: Mapping[str, tuple[str, ...]]
    header: tuple[str, ...] = ()  #: every header name of the file, as written

    def __len__(self) -> int:
        return len(self.lines)

    def column(self, name: str) -> np.ndarray:
        return self.values[:, self.columns.index(name)]

    def where(self, row: int) -> str:
        """``line N`` of row ``row``."""
        return f"line {int(self.lines[row])}"


def _split_lines(text: str) -> Iterator[tuple[int, str]]:
    for line_no, raw in enumerate(text.splitlines(), start=1):
        if raw.strip() and not raw.lstrip().startswith("#"):
            yield line_no, raw


def _delimiter(header: str) -> str | None:
    for d in DELIMITERS:
        if d is None or d in header:
            return d
    return None


def _fields(line: str, delimiter: str | None, file: str, line_no: int) -> list[str]:
    if delimiter is None:
        return line.split()
    try:
        row = next(csv.reader([line], delimiter=delimiter, skipinitialspace=True))
    except csv.Error as e:
        raise DatasetFormatError(f"line {line_no}: malformed CSV ({e})", file=file) from None
    return [f.strip() for f in row]


def read_table(
    path: PathLike,
    columns: Sequence[str],
    *,
    optional: Sequence[str] = (),
    text_columns: Sequence[str] = (),
    names: Mapping[str, str] | None = None,
) -> Table:
    """Read the numeric ``columns`` (and ``optional`` ones when the header has them) of a table.

    ``names`` maps a column to its header name in the file (default: the column's own name).
    ``text_columns`` are kept as text (stripped), not parsed. Every row has as many fields as
    the header; the first row's trailing empty fields past the header (a trailing delimiter)
    are tolerated on every row.
    """
    file = str(path)
    names = dict(names or {})
    lines = _split_lines(read_text_file(path))
    first = next(lines, None)
    if first is None:
        raise DatasetFormatError("empty file (no header)", file=file)
    header_line, header_raw = first
    delimiter = _delimiter(header_raw)
    header = _fields(header_raw, delimiter, file, header_line)
    keys = [header_key(h) for h in header]

    def find(col: str, required: bool) -> int | None:
        want = names.get(col, col)
        hits = [j for j, k in enumerate(keys) if k == header_key(want)]
        if len(hits) > 1:
            raise DatasetFormatError(f"line {header_line}: header has column '{want}' "
                                     f"{len(hits)} times", file=file)
        if not hits:
            if not required:
                return None
            shown = ",".join(header) if len(header) <= 12 else ",".join(header[:12]) + ",..."
            sep = {",": "comma", ";": "semicolon", "\t": "tab", None: "whitespace"}[delimiter]
            raise DatasetFormatError(f"line {header_line}: header has no column '{want}' "
                                     f"(found {len(header)} {sep}-separated: {shown})",
                                     file=file)
        return hits[0]

    wanted = [(c, find(c, True)) for c in columns]
    wanted += [(c, j) for c in optional if (j := find(c, False)) is not None]
    texts = [(c, find(c, True)) for c in text_columns]
    width = len(header)
    rows: list[list[float]] = []
    text_rows: list[list[str]] = []
    line_nos: list[int] = []
    for line_no, raw in lines:
        fields = _fields(raw, delimiter, file, line_no)
        while len(fields) > width and not fields[-1]:
            fields.pop()
        if len(fields) != width:
            raise DatasetFormatError(f"line {line_no}: {len(fields)} fields, the header (line "
                                     f"{header_line}) has {width}", file=file)
        row = []
        for col, j in wanted:
            tok = fields[j]
            if not tok:
                row.append(np.nan)
                continue
            try:
                x = parse_number(tok)
            except ValueError:
                hint = " (a decimal comma? write decimal points)" if "," in tok else ""
                raise DatasetFormatError(f"line {line_no}: column '{names.get(col, col)}' is not "
                                         f"a number: {tok!r}{hint}", file=file) from None
            if np.isinf(x):
                raise ValidationError(f"line {line_no}: column '{names.get(col, col)}' is not "
                                      f"finite ({tok!r})", file=file)
            row.append(x)
        rows.append(row)
        text_rows.append([fields[j] for _, j in texts])
        line_nos.append(line_no)
    if not rows:
        raise DatasetFormatError("no rows after the header", file=file)
    values = np.array(rows, dtype=np.float64).reshape(len(rows), len(wanted))
    text = {c: tuple(r[i] for r in text_rows) for i, (c, _) in enumerate(texts)}
    return Table(file, tuple(c for c, _ in wanted), values, np.array(line_nos), text,
                 tuple(header))


def check_increasing(t: np.ndarray, where: Callable[[int], str], file: str,
                     what: str = "timestamp") -> None:
    """Timestamps finite and strictly increasing; errors name the row by ``where(i)``."""
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValidationError(f"{where(i)}: {what} is missing or not a number", file=file)
    if len(t) > 1:
        d = np.diff(t)
        if (d <= 0).any():
            i = int(np.flatnonzero(d <= 0)[0]) + 1
            kind = "duplicate timestamp" if d[i - 1] == 0 else "timestamp goes backwards"
            raise ValidationError(f"{where(i)}: {kind} ({float(t[i])!r} after "
                                  f"{float(t[i - 1])!r} on {where(i - 1)})", file=file)


def read_frame_list(path: PathLike) -> Table:
    """A list of camera frames: the first field of every line is a timestamp, the rest is
    ignored (TUM RGB-D's ``rgb.txt``: ``timestamp filename``); ``#`` starts a comment line."""
    file = str(path)
    t: list[float] = []
    line_nos: list[int] = []
    for line_no, raw in _split_lines(read_text_file(path)):
        tok = raw.split()[0].rstrip(",;")
        try:
            x = parse_number(tok)
        except ValueError:
            raise DatasetFormatError(f"line {line_no}: the timestamp is not a number: {tok!r}",
                                     file=file) from None
        t.append(x)
        line_nos.append(line_no)
    if not t:
        raise DatasetFormatError("no frames in the file", file=file)
    table = Table(file, ("t",), np.array(t, dtype=np.float64)[:, None], np.array(line_nos), {})
    check_increasing(table.column("t"), table.where, file)
    return table


def write_text(path: PathLike, text: str) -> None:
    """Write ``text`` atomically (gzip-compressed, reproducibly, when the name ends in ``.gz``)."""
    data = text.encode("utf-8")
    with atomic_write(path) as tmp, open(tmp, "wb") as f:
        if str(path).endswith(".gz"):
            with gzip.GzipFile(filename="", mode="wb", fileobj=f, mtime=0,
                               compresslevel=9) as gz:
                gz.write(data)
        else:
            f.write(data)


def write_table(path: PathLike, header: Sequence[str] | None, columns: Sequence[np.ndarray], *,
                formats: Sequence[Callable[[float], str] | None] | None = None,
                delimiter: str = ",", comment: str | None = None) -> None:
    """Write equally long columns, under ``header`` (None: no header line), NaN as an empty
    field; ``comment`` lines first, each after ``# ``.

    ``formats[i]`` formats column ``i`` (None: ``repr``, the shortest exact text).
    """
    cols = [np.asarray(c, dtype=np.float64) for c in columns]
    n = len(cols[0])
    if any(len(c) != n for c in cols) or (header is not None and len(cols) != len(header)):
        raise ValueError("columns must be equally long, one per header name")
    fmts = list(formats or [None] * len(cols))

    def fmt(f: Callable[[float], str] | None, x: float) -> str:
        if x != x:
            return ""
        return repr(x) if f is None else f(x)

    lists = [c.tolist() for c in cols]
    out = io.StringIO()
    if comment:
        out.write("".join(f"# {line}\n" for line in comment.splitlines()))
    if header is not None:
        out.write(delimiter.join(header) + "\n")
    for i in range(n):
        out.write(delimiter.join(fmt(f, c[i]) for f, c in zip(fmts, lists, strict=True)) + "\n")
    write_text(path, out.getvalue())
