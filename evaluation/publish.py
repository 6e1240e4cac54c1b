"""One way to publish a study-like report folder: ``results.json``, a figure, ``report.md``.

``fusionlab study``, ``regime``, ``scaling`` and ``tune`` each write the same three files into an
output folder that must be their own kind of report (:func:`fusionlab.io.atomic.publish_directory`:
built beside the target and published whole, an existing folder replaced only with ``force``
and only if it is a previous report of that kind; nothing of the user's is deleted).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["publish_report"]


def publish_report(out_dir: str | os.PathLike[str], results: Mapping[str, Any], *, kind: str,
                   render: Callable[[str | None], str],
                   plot: Callable[[Mapping[str, Any], Path], None] | None = None,
                   figure: str | None = None, force: bool = False,
                   clean: bool = False) -> Path:
    """Write ``results.json`` (``clean``: through :func:`evaluation.scoring.json_clean` first),
    the figure ``figure`` drawn by ``plot(results, path)`` when both are given, and
    ``report.md`` (``render(figure name or None)``), published atomically as a report of
    ``kind``. Returns the report's path."""
    from fusionlab.io.atomic import publish_directory

    from .scoring import json_clean

    out = Path(out_dir)
    payload = json_clean(dict(results)) if clean else results
    drawn = figure if (figure is not None and plot is not None) else None
    with publish_directory(out, kind=kind, force=force) as tmp:
        (tmp / "results.json").write_text(json.dumps(payload, indent=1, allow_nan=False) + "\n")
        if drawn is not None:
            assert plot is not None
            plot(results, tmp / drawn)
        (tmp / "report.md").write_text(render(drawn))
    return out / "report.md"
