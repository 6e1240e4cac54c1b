"""A sweep's folder: write it atomically; read its ``results.json`` back (claim C4's input)."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fusionlab.errors import ConfigError, one_line

from .factors import SweepKind
from .markdown import render_markdown
from .model import SWEEP_FORMAT, SWEEP_VERSION, SweepResult
from .plots import plot_sweep

if TYPE_CHECKING:
    from ..claims import OffsetSweep

__all__ = ["write_sweep", "read_sweep", "read_offset_sweep", "stale_deep_methods"]


def write_sweep(result: SweepResult, out_dir: str | os.PathLike[str], *,
                figure: bool = True, force: bool = False,
                protect: Sequence[str | os.PathLike[str]] = ()) -> SweepResult:
    """Write ``results.json``, ``rmse_vs_<kind>.png`` and ``report.md`` into ``out_dir``.

    The folder is built beside ``out_dir`` and moved into place (an interrupted run leaves the
    previous one). ``out_dir`` must not exist, or be a previous sweep report and ``force`` be
    true; then only fusionlab's files in it are replaced (see
    :func:`evaluation.report.atomic_directory`); ``protect``: input files that must not be
    touched. Otherwise a :class:`~fusionlab.errors.ConfigError`. Returns ``result`` with
    ``files`` set.
    """
    from ..report import atomic_directory

    out = Path(out_dir)
    png = f"rmse_vs_{result.kind.value}.png"
    files = {"json": str(out / "results.json"), "report": str(out / "report.md")}
    if figure:
        files["figure"] = str(out / png)
    result = replace(result, files=files)
    with atomic_directory(out, kind="sweep", force=force, protect=protect) as tmp:
        text = json.dumps(result.to_dict(), indent=1, allow_nan=False)
        (tmp / "results.json").write_text(text + "\n")
        if figure:
            plot_sweep(result, tmp / png)
        (tmp / "report.md").write_text(render_markdown(result, png if figure else None))
    return result


def read_sweep(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A sweep's ``results.json`` (or the folder holding it), checked for format and version."""
    p = Path(path)
    if p.is_dir():
        p = p / "results.json"
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError("no sweep results here", file=str(p)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"not a readable sweep results file ({one_line(e)})",
                          file=str(p)) from None
    if not isinstance(d, dict) or d.get("format") != SWEEP_FORMAT:
        raise ConfigError(f"not a fusionlab sweep file (format {SWEEP_FORMAT!r} expected)",
                          file=str(p))
    if d.get("version") != SWEEP_VERSION:
        raise ConfigError(f"sweep file version {d.get('version')} (this code reads "
                          f"{SWEEP_VERSION})", file=str(p))
    return d


def read_offset_sweep(path: str | os.PathLike[str]) -> OffsetSweep:
    """The :class:`~evaluation.claims.OffsetSweep` of an offset sweep's results (claim C4)."""
    from ..claims import OffsetSweep

    d = read_sweep(path)
    if d.get("kind") != SweepKind.OFFSET.value or "offset_sweep" not in d:
        raise ConfigError(f"a {d.get('kind')} sweep, not a clock-offset sweep", file=str(path))
    sweep = OffsetSweep.from_dict(d["offset_sweep"])
    stale = stale_deep_methods(d)
    if not stale:
        return sweep
    return OffsetSweep(sweep.offsets_s,
                       {k: v for k, v in sweep.translation_mm.items() if k not in stale},
                       {k: v for k, v in sweep.rotation_deg.items() if k not in stale},
                       tuple(stale))


def stale_deep_methods(d: Mapping[str, Any]) -> list[str]:
    """Deep methods of a sweep's results whose network is not the one their name means now: a
    shipped checkpoint other than the variant's (:mod:`deep.variants`), or a name no longer
    registered. Their rows must not enter a claim about the current network."""
    from deep.variants import VARIANTS

    out = []
    for name, info in ((d.get("protocol") or {}).get("deep_methods") or {}).items():
        v = VARIANTS.get(name)
        ck = (info or {}).get("checkpoint")
        shipped = (info or {}).get("source") == "shipped checkpoint"
        if v is None or (shipped and ck and Path(ck).name != v.shipped):
            out.append(name)
    return out

