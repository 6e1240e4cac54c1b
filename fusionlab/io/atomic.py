"""Atomic file output: write to a temporary file beside the target, fsync, then ``os.replace``.

Bad input or an interruption never leaves a half-written output. A reader of
the target sees either the old file or the complete new one, never a mixture; on any exception
(``KeyboardInterrupt`` included) the temporary file is removed and an existing target is left
untouched.

:func:`publish_directory` does the same for a whole report folder, under the rule that fusionlab
never deletes or overwrites a file it did not write (see its docstring).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

from fusionlab.errors import ConfigError

__all__ = ["atomic_write", "publish_directory", "check_publish_target", "REPORT_MARKER",
           "MARKER_FORMAT", "MARKER_VERSION"]

#: The file fusionlab writes into every report folder it creates: it says that the folder is a
#: fusionlab report, of which kind, and which files in it fusionlab wrote.
REPORT_MARKER = ".fusionlab-report.json"
MARKER_FORMAT = "fusionlab-report"
MARKER_VERSION = 1


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Context manager yielding a temporary path to write instead of ``path``.

    The temporary file exists (empty) and lies in the target's directory, so the final
    ``os.replace`` is a rename on one file system. When the ``with`` block ends normally the file
    is fsynced, given the target's permissions (an existing target's mode, else ``0o666`` less the
    umask) and moved onto ``path``; when it raises, the temporary file is deleted and the
    exception propagates.

    >>> with atomic_write("out.txt") as tmp:          # doctest: +SKIP
    ...     tmp.write_text("hello")
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        _fsync_file(tmp)
        os.chmod(tmp, _mode_for(target))
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_dir(directory)


# ----------------------------------------------------------------------------------------------
# report folders
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Existing:
    """A previous report in the target. ``owned``: the files its marker lists (relative POSIX
    paths), or None for a report written before the marker existed."""

    owned: frozenset[str] | None


def check_publish_target(
    target: str | os.PathLike[str],
    *,
    kind: str,
    force: bool = False,
    legacy_formats: Mapping[str, str] | None = None,
    protect: Iterable[str | os.PathLike[str]] = (),
) -> None:
    """Raise the :class:`~fusionlab.errors.ConfigError` that :func:`publish_directory` would
    raise for ``target`` before it writes anything (call it before a long run)."""
    target = Path(target)
    protect = list(protect)
    _check_not_input(target, protect)
    existing = _inspect(target, kind=kind, force=force, legacy_formats=legacy_formats)
    _check_protected(target, existing, frozenset(), protect)


@contextlib.contextmanager
def publish_directory(
    target: str | os.PathLike[str],
    *,
    kind: str,
    force: bool = False,
    legacy_formats: Mapping[str, str] | None = None,
    protect: Iterable[str | os.PathLike[str]] = (),
) -> Iterator[Path]:
    """Yield an empty temporary directory beside ``target``; when the block ends, publish it.

    The rule: fusionlab never deletes or overwrites anything it did not write.

    - ``target`` does not exist: the temporary directory (built beside it, so on the same file
      system) is renamed to ``target`` and given the mode of a plain ``mkdir`` (``0o777`` less
      the umask, not ``mkdtemp``'s ``0o700``).
    - ``target`` exists and is not a directory (a file, a link to nothing, ...): refused.
    - ``target`` is a directory but not a previous report of this tool: refused. A previous
      report is recognised by its marker :data:`REPORT_MARKER` (written into every folder this
      function publishes: ``{"format": "fusionlab-report", "version": 1, "kind": kind,
      "files": [every file fusionlab wrote, relative]}``), never by file names. A folder
      written before the marker existed (the committed ``reports/benchmark``,
      ``reports/unseen-stomach``, ``reports/sweeps/*``) counts as a previous report when it has
      a ``results.json`` whose ``format`` field is a key of ``legacy_formats`` (format name ->
      kind, e.g. ``{"fusionlab-comparison": "comparison", "fusionlab-sweep": "sweep"}``); in
      such a folder the files the new report writes are taken as fusionlab's, and every other
      file is left alone.
    - A previous report of another ``kind`` (a sweep where a comparison goes): refused.
    - A previous report of this kind: refused unless ``force``. With ``force`` it is refreshed
      file by file, never removed as a whole: fusionlab's old files (those of the marker) are
      moved out, the new ones moved in, and any other file in the folder stays byte-identical.
      A new file whose place holds a file fusionlab did not write is refused.
      Which folders a command refreshes without ``--force`` is the caller's choice: the
      ``fusionlab compare`` and ``fusionlab sweep`` commands pass ``force=True`` when ``--out``
      is omitted (their default folders ``reports/...`` are the tool's own reference reports,
      which the README's quick start regenerates), and ``--force`` otherwise.
    - ``protect``: input files (the dataset) that must never be touched: refused when one is
      ``target`` itself or a file that would be replaced or removed.

    On an exception in the block (``KeyboardInterrupt`` included) or while checking, the
    temporary directory is removed and ``target`` is left as it was; the swap itself is renames
    only and is rolled back if one fails. Refusals are a :class:`~fusionlab.errors.ConfigError`
    of one line that names ``target`` as the caller gave it.
    """
    target = Path(target)
    protect = list(protect)
    check_publish_target(target, kind=kind, force=force, legacy_formats=legacy_formats,
                         protect=protect)
    real = Path(os.path.realpath(target))
    parent = real.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"cannot create the folder of '{target}' ({e.strerror or e})"
                          ) from None
    tmp = Path(tempfile.mkdtemp(prefix=f".{real.name}.tmp-", dir=parent))
    try:
        yield tmp
        files = _files_below(tmp)
        files.discard(REPORT_MARKER)
        marker = {"format": MARKER_FORMAT, "version": MARKER_VERSION, "kind": kind,
                  "files": sorted(files)}
        (tmp / REPORT_MARKER).write_text(json.dumps(marker, indent=1) + "\n")
        # the target may have changed while the report was built: look again
        existing = _inspect(target, kind=kind, force=force, legacy_formats=legacy_formats)
        _check_protected(target, existing, frozenset(files), protect)
        if existing is None:
            os.chmod(tmp, 0o777 & ~_umask())
            os.replace(tmp, real)
        else:
            _refresh(target, real, tmp, files, existing, kind)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(tmp, ignore_errors=True)  # after a refresh: the emptied directories
    _fsync_dir(parent)


def _inspect(target: Path, *, kind: str, force: bool,
             legacy_formats: Mapping[str, str] | None) -> _Existing | None:
    """None if ``target`` does not exist; the previous report there; else ConfigError."""
    if not os.path.lexists(target):
        return None
    if not target.is_dir():
        raise ConfigError(f"'{target}' exists and is not a folder; choose another --out "
                          "(fusionlab never overwrites a file it did not write)")
    found_kind, owned = _read_marker(target, legacy_formats or {})
    if found_kind is None:
        raise ConfigError(f"'{target}' already exists and is not a fusionlab report folder; "
                          "choose another --out, or remove it yourself")
    if found_kind != kind:
        raise ConfigError(f"'{target}' holds a fusionlab {found_kind} report, not a {kind} "
                          "report; choose another --out, or remove it yourself")
    if not force:
        raise ConfigError(f"'{target}' already holds a fusionlab {kind} report; pass --force to "
                          "refresh it (only the files fusionlab wrote are replaced), or choose "
                          "another --out")
    return _Existing(owned)


def _read_marker(folder: Path, legacy_formats: Mapping[str, str]
                 ) -> tuple[str | None, frozenset[str] | None]:
    """(kind, files fusionlab wrote) of a report folder; (None, None) if it is not one."""
    marker = folder / REPORT_MARKER
    if os.path.lexists(marker):
        d = _load_json(marker)
        if (isinstance(d, dict) and d.get("format") == MARKER_FORMAT
                and isinstance(d.get("kind"), str) and isinstance(d.get("files"), list)
                and all(isinstance(f, str) and _is_plain_relative(f) for f in d["files"])):
            return d["kind"], frozenset(d["files"])
        return None, None
    d = _load_json(folder / "results.json")
    if isinstance(d, dict) and isinstance(d.get("format"), str) and d["format"] in legacy_formats:
        return legacy_formats[d["format"]], None
    return None, None


def _load_json(path: Path) -> object:
    try:
        if path.is_symlink() or not path.is_file():
            return None
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None


def _is_plain_relative(rel: str) -> bool:
    parts = rel.split("/")
    return bool(rel) and not rel.startswith("/") and all(p not in ("", ".", "..") for p in parts)


def _files_below(root: Path) -> set[str]:
    """Every non-directory below ``root``, as relative POSIX paths."""
    out = set()
    for d, dirs, names in os.walk(root):
        rel = Path(d).relative_to(root)
        out.update((rel / n).as_posix() for n in names)
        # links to directories are listed in ``dirs`` and not followed: they are entries too
        out.update((rel / n).as_posix() for n in dirs if (Path(d) / n).is_symlink())
    return out


def _ancestors(rel: str) -> list[str]:
    parts = rel.split("/")
    return ["/".join(parts[:i]) for i in range(1, len(parts))]


def _check_not_input(target: Path, protect: Iterable[str | os.PathLike[str]]) -> None:
    real = Path(os.path.realpath(target))
    for p in protect:
        if Path(os.path.realpath(p)) == real:
            raise ConfigError(f"'{target}' is the input '{p}'; choose another --out")


def _check_protected(target: Path, existing: _Existing | None, new: frozenset[str],
                     protect: Iterable[str | os.PathLike[str]]) -> None:
    """Refuse if an input file is a file that publishing would replace or remove."""
    if existing is None:  # nothing there yet: nothing of the user's can be touched
        return
    real = Path(os.path.realpath(target))
    touched = new | (existing.owned or frozenset()) | {REPORT_MARKER}
    for p in protect:
        rp = Path(os.path.realpath(p))
        if real in rp.parents and rp.relative_to(real).as_posix() in touched:
            raise ConfigError(f"the input '{p}' lies in the report folder '{target}' and would "
                              "be replaced; choose another --out")


def _is_entry(p: Path) -> bool:
    """A file or a link (anything but a real directory) is at ``p``."""
    return p.is_symlink() or (os.path.lexists(p) and not p.is_dir())


def _refresh(target: Path, real: Path, tmp: Path, new: set[str], existing: _Existing,
             kind: str) -> None:
    """Swap fusionlab's files in the existing report ``real`` for those built in ``tmp``.

    Old files of fusionlab's go to a backup sibling, the new ones are moved in, the marker last;
    a failure moves everything back. Meanwhile the marker lists old and new files, so a folder
    left by a crash is still recognised and only fusionlab's files in it are ever touched.
    """
    owned = existing.owned if existing.owned is not None else frozenset(new)
    for rel in sorted(new):
        for a in _ancestors(rel):
            if _is_entry(real / a):
                raise ConfigError(f"cannot refresh the report '{target}': '{a}' in it is not a "
                                  "folder; move it away, or choose another --out")
        p = real / rel
        if os.path.lexists(p) and (rel not in owned or not _is_entry(p)):
            raise ConfigError(f"cannot refresh the report '{target}': '{rel}' in it was not "
                              "written by fusionlab; move it away, or choose another --out")
    marker = real / REPORT_MARKER
    if os.path.lexists(marker) and not _is_entry(marker):
        raise ConfigError(f"cannot refresh the report '{target}': '{REPORT_MARKER}' in it is a "
                          "folder; move it away, or choose another --out")
    old_marker = marker.read_bytes() if os.path.lexists(marker) else None
    # fusionlab's old files: those the new report replaces and the stale ones
    old = sorted(rel for rel in owned if rel != REPORT_MARKER and _is_entry(real / rel))
    backup = Path(tempfile.mkdtemp(prefix=f".{real.name}.old-", dir=real.parent))
    moved_out: list[str] = []
    moved_in: list[str] = []
    made: list[Path] = []
    try:
        union = {"format": MARKER_FORMAT, "version": MARKER_VERSION, "kind": kind,
                 "files": sorted(set(owned) | new)}
        with atomic_write(marker) as m:
            m.write_text(json.dumps(union, indent=1) + "\n")
        for rel in old:
            (backup / rel).parent.mkdir(parents=True, exist_ok=True)
            os.replace(real / rel, backup / rel)
            moved_out.append(rel)
        for rel in sorted(new):
            made += _make_parents(real, rel)
            os.replace(tmp / rel, real / rel)
            moved_in.append(rel)
        os.replace(tmp / REPORT_MARKER, marker)  # the marker last: it vouches for the rest
    except BaseException:
        for rel in reversed(moved_in):
            with contextlib.suppress(OSError):
                os.replace(real / rel, tmp / rel)
        for d in reversed(made):
            with contextlib.suppress(OSError):
                d.rmdir()
        for rel in reversed(moved_out):
            with contextlib.suppress(OSError):
                os.replace(backup / rel, real / rel)
        with contextlib.suppress(OSError):
            if old_marker is None:
                marker.unlink(missing_ok=True)
            else:
                with atomic_write(marker) as m:
                    m.write_bytes(old_marker)
        if not _files_below(backup):
            shutil.rmtree(backup, ignore_errors=True)
        raise
    # the folders that held only stale files of fusionlab's: removed when now empty
    stale_dirs = {a for rel in old if rel not in new for a in _ancestors(rel)}
    for a in sorted(stale_dirs, key=lambda s: -s.count("/")):
        with contextlib.suppress(OSError):
            (real / a).rmdir()
    shutil.rmtree(backup, ignore_errors=True)


def _make_parents(root: Path, rel: str) -> list[Path]:
    made = []
    for a in _ancestors(rel):
        p = root / a
        if not os.path.lexists(p):
            p.mkdir()
            made.append(p)
    return made


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(directory: Path) -> None:
    """Make the rename durable; not every platform can open a directory, so best effort."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        os.close(fd)


def _mode_for(target: Path) -> int:
    """The permission bits the output gets: those of the file it replaces, else 0o666 & ~umask."""
    try:
        return stat.S_IMODE(target.stat().st_mode)
    except OSError:
        return 0o666 & ~_umask()


def _umask() -> int:
    # Reading the umask without setting it (os.umask swaps it, racing other threads) is possible
    # on Linux through /proc; elsewhere fall back to the common default.
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    return 0o022
